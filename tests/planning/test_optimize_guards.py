"""What optimize_trajectory refuses or flags instead of returning garbage as success:
warm starts of another layout or vehicle, features behind the goal camera, and any
argument a fuzzer can build (ovs_jax.planning.optimize)."""

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from problems import GOAL, START, T_F, facade_features

import ovs_jax as ov

SIZE = dict(num_segments=8)


@pytest.fixture(scope="module")
def features():
    return facade_features(5)


@pytest.fixture(scope="module")
def cold(features, camera):
    """Cold solves with 12 and 10 control points."""
    pts, pix = features
    return {
        n: ov.optimize_trajectory(START, GOAL, pts, pix, camera, T_F, num_control_points=n, **SIZE)
        for n in (12, 10)
    }


def test_warm_start_of_another_layout_is_refitted(cold, features, camera):
    """A 20-point plan as init of a 12-point solve gave CONVERGED at cost 1e7 (cold:
    471): a lower degree cannot match all the derivatives of a higher one."""
    pts, pix = features
    warm = ov.optimize_trajectory(
        START, GOAL, pts, pix, camera, T_F, num_control_points=10, init=cold[12], **SIZE
    )
    assert warm.control_points.shape == (10, 4)
    assert int(warm.info.status) == ov.SolverStatus.CONVERGED
    # It starts no worse than the cold start does, and ends at the cold optimum's cost.
    assert float(warm.info.initial_cost) <= float(cold[10].info.initial_cost) * (1 + 1e-9)
    assert float(warm.info.cost) == pytest.approx(float(cold[10].info.cost), rel=1e-3)
    with pytest.raises(ValueError, match="another vehicle"):
        other = cold[10].control_points[:, :3]
        ov.optimize_trajectory(
            START,
            GOAL,
            pts,
            pix,
            camera,
            T_F,
            init=dataclasses.replace(cold[10], control_points=other),
        )


def test_features_behind_the_goal_camera_are_flagged(cold, features, camera):
    """All points behind the camera gave CONVERGED with a 14,000 px mean error."""
    pts, pix = features
    assert int(cold[10].info.status) == ov.SolverStatus.CONVERGED
    behind = pts * np.array([-1.0, 1.0, 1.0])  # mirrored behind the start and goal
    traj = ov.optimize_trajectory(
        START, GOAL, behind, pix, camera, T_F, num_control_points=10, **SIZE
    )
    assert int(traj.info.status) == ov.SolverStatus.FEATURES_BEHIND_CAMERA
    pbvs = ov.optimize_trajectory(
        START, GOAL, behind, pix, camera, T_F, weights=ov.Weights.pbvs(), num_control_points=10,
        **SIZE,
    )  # fmt: skip
    assert int(pbvs.info.status) == ov.SolverStatus.CONVERGED  # no image term, no flag


FLOATS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(-20.0, 20.0),
    st.sampled_from([0.0, -0.0, 1e-300, 1e300, -1e300, 1e8]),
)


@settings(max_examples=60, deadline=None, derandomize=True)
@given(
    t_f=FLOATS,
    goal=st.tuples(FLOATS, FLOATS, FLOATS),
    yaw=FLOATS,
    image=FLOATS,
    shift=FLOATS,
    mask=st.lists(FLOATS, min_size=5, max_size=5),
    wrong=st.sampled_from([None, "t_f", "goal", "points", "mask"]),
)
def test_fuzzed_arguments_raise_or_never_succeed_with_nan(
    cold, features, camera, t_f, goal, yaw, image, shift, mask, wrong
):
    """Any argument values (same shapes: one compiled solve) either raise ValueError /
    TypeError at the boundary or give a plan whose status is not CONVERGED unless
    every number in it is finite."""
    pts, pix = features
    args = dict(t_f=t_f, goal=ov.HoverGoal(np.array(goal), yaw), points=pts + shift, mask=mask)
    if wrong is not None:  # a value of the wrong type or shape
        args[wrong] = {"t_f": "3", "goal": (8.0, 2.0), "points": pts[:, :2], "mask": [1.0]}[wrong]
    try:
        traj = ov.optimize_trajectory(
            START,
            args["goal"],
            args["points"],
            pix,
            camera,
            args["t_f"],
            weights=ov.Weights().replace(image=image) if math.isfinite(image) else image,
            feature_mask=args["mask"],
            num_control_points=10,
            **SIZE,
        )
    except (ValueError, TypeError):
        return
    if int(traj.info.status) == ov.SolverStatus.CONVERGED:
        for name in ("position", "velocity", "rotation", "controls", "image_error"):
            assert np.all(np.isfinite(np.asarray(getattr(traj, name)))), name
        assert math.isfinite(float(traj.info.cost))
