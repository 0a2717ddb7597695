"""The structured Gauss–Newton solver (ovs_jax.planning.solver) on the shared problems,
with the exact Jacobian and with the paper's forward differences."""

import numpy as np
import pytest
from problems import example_problems

import ovs_jax as ov

PROBLEMS = {p.name: p for p in example_problems(num_features=20)}
SMALL = dict(num_control_points=12, num_segments=16, max_iterations=60, rtol=1e-10)
_SOLVED: dict = {}


SLOTS = max(len(p.points_world) for p in PROBLEMS.values())


def _solve(name: str, jacobian: str) -> ov.Trajectory:
    """The problem solved with its features padded to ``SLOTS`` masked slots, so that
    every problem shares one compiled solve per Jacobian."""
    if (name, jacobian) not in _SOLVED:
        p = PROBLEMS[name]
        m = len(p.points_world)
        pad = ((0, SLOTS - m), (0, 0))
        points = np.pad(p.points_world, pad) + np.pad(np.zeros((m, 3)), pad, constant_values=1.0)
        _SOLVED[name, jacobian] = ov.optimize_trajectory(
            p.start,
            p.goal,
            points,
            np.pad(p.goal_pixels, pad),
            p.camera,
            p.t_f,
            weights=p.weights,
            feature_mask=np.arange(SLOTS) < m,
            jacobian=jacobian,
            **SMALL,
        )
    return _SOLVED[name, jacobian]


@pytest.mark.parametrize("name", sorted(PROBLEMS))
@pytest.mark.parametrize("jacobian", ["exact", "forward_difference"])
def test_solver_converges_to_a_plan_that_meets_the_boundary_conditions(jacobian, name):
    p, t = PROBLEMS[name], _solve(name, jacobian)
    info = t.info
    assert int(info.status) == ov.SolverStatus.CONVERGED
    assert float(info.cost) < float(info.initial_cost)
    history = np.asarray(info.cost_history)[: int(info.num_iterations) + 1]
    assert np.all(np.diff(history) <= 1e-9 * history[0])  # accepted steps never raise J
    np.testing.assert_allclose(t.position[0], p.start.position, atol=1e-9)
    np.testing.assert_allclose(t.position[-1], p.goal.position, atol=1e-9)
    np.testing.assert_allclose(t.velocity[-1], 0.0, atol=1e-9)
    np.testing.assert_allclose(t.rotation[-1], ov.geometry.yaw_rotation(p.goal.yaw), atol=1e-9)


@pytest.mark.parametrize("name", sorted(PROBLEMS))
def test_exact_and_forward_difference_jacobians_reach_the_same_optimum(name):
    exact, fd = _solve(name, "exact"), _solve(name, "forward_difference")
    np.testing.assert_allclose(float(fd.info.cost), float(exact.info.cost), rtol=1e-5)
    np.testing.assert_allclose(fd.position, exact.position, atol=1e-3)
    assert int(exact.info.num_iterations) <= int(fd.info.num_iterations) + 5
