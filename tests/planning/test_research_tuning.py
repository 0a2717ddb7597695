"""The research API on the implicit gradients (ovs_jax.planning.research): optax
weight tuning, on a small problem (free final time: test_research.py)."""

import numpy as np
import pytest
from problems import SMALL_DIFFERENTIABLE, START, facade_features

import ovs_jax as ov

SMALL = SMALL_DIFFERENTIABLE


@pytest.fixture(scope="module")
def small_features():
    return facade_features(20)


@pytest.mark.slow
def test_tuning_reduces_the_objective(small_features, camera):
    pts, pix = small_features
    goal = ov.HoverGoal(np.array([8.0, 2.0, 2.0]), 0.0)
    res = ov.planning.tune_weights(
        START,
        goal,
        pts,
        pix,
        camera,
        [3.4, 2.8],
        thrust_budget=8.0,
        steps=3,
        learning_rate=0.5,
        num_control_points=12,
        num_segments=16,
    )
    objectives = [h["objective"] for h in res.history]
    assert min(objectives[1:]) < objectives[0]
    assert float(res.weights.image) != pytest.approx(0.01)
