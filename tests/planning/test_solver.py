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


def test_real_time_iterations_run_exactly_k_branch_free_iterations():
    """The fixed-iteration mode: no data-dependent branch in the solver's program (no
    ``cond``, no ``while`` whose trip count depends on the data), costs that never
    rise, and with enough iterations the optimum of the convergence mode."""
    import jax

    from ovs_jax.planning.solver import SolverOptions, solve_structured

    p = PROBLEMS["turning_goal"]
    kw = dict(SMALL, weights=p.weights, fixed_iterations=True)
    args = (p.start, p.goal, p.points_world, p.goal_pixels, p.camera, p.t_f)
    disc = ov.planning.least_squares_problem(*args, **{**kw, "fixed_iterations": False}).args
    options = SolverOptions(max_iterations=5, fixed_iterations=True, unroll_limit=0)

    def solve(d):
        return solve_structured(
            d.residual,
            d.unit_basis,
            d.offset,
            d.s_init,
            options,
            d.normal,
            d.sample_cost,
            d.basis_scale,
        )

    for unroll in (0, 5):
        options = SolverOptions(max_iterations=5, fixed_iterations=True, unroll_limit=unroll)
        jaxpr = str(jax.make_jaxpr(solve)(disc))
        assert " cond[" not in jaxpr
        assert "while[" not in jaxpr or unroll == 0  # a fori_loop of static length
    t = ov.optimize_trajectory(*args, **kw)
    history = np.asarray(t.info.cost_history)
    assert history.shape == (SMALL["max_iterations"] + 1,)
    assert np.all(np.diff(history) <= 1e-9 * history[0])  # roundoff of two cost sums
    assert int(t.info.status) == ov.SolverStatus.CONVERGED
    converged = _solve("turning_goal", "exact")
    np.testing.assert_allclose(float(t.info.cost), float(converged.info.cost), rtol=1e-6)
