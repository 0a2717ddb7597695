"""The research API on the implicit gradients (ovs_jax.planning.research): free final
time, on a small problem (weight tuning: test_research_tuning.py; two files, so that
the two long compilations run on two test workers at once)."""

import numpy as np
import pytest
from problems import SMALL_DIFFERENTIABLE, START, facade_features

import ovs_jax as ov

SMALL = SMALL_DIFFERENTIABLE


@pytest.fixture(scope="module")
def small_features():
    return facade_features(20)


def test_free_final_time_lowers_the_combined_cost(small_features, camera):
    pts, pix = small_features
    goal = ov.HoverGoal(np.array([8.0, 2.0, 2.0]), 0.0)
    res = ov.planning.optimize_final_time(
        START,
        goal,
        pts,
        pix,
        camera,
        3.0,
        time_weight=5.0,
        steps=4,
        num_control_points=12,
        num_segments=16,
    )
    assert res.objective < res.history[0][1]
    assert res.t_f != pytest.approx(3.0)
    assert float(res.trajectory.t_f) == pytest.approx(res.t_f)
    with pytest.raises(ValueError, match="time_weight"):
        ov.planning.optimize_final_time(START, goal, pts, pix, camera, 3.0, time_weight=-1.0)
