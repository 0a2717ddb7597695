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


class _CountedSolve:
    """``solve_structured`` on a problem's discretization with its per-sample normal
    equations and cost wrapped to count how often they are traced and how often they
    run (a ``jax.debug.callback`` in each: under the solver's ``vmap`` over the
    samples, once per evaluation of the whole problem)."""

    def __init__(self, disc):
        self.disc = disc
        self.traced = {"normal": 0, "cost": 0}
        self.ran = {"normal": 0, "cost": 0}

    def _counted(self, name, fn):
        import jax

        def wrapped(*a):
            self.traced[name] += 1
            jax.debug.callback(lambda: self.ran.__setitem__(name, self.ran[name] + 1))
            return fn(*a)

        return wrapped

    def solver(self, options):
        """A new function per options (``jax.make_jaxpr`` caches traces per function)."""
        from ovs_jax.planning.solver import solve_structured

        def solve(d):
            return solve_structured(
                d.residual,
                d.unit_basis,
                d.offset,
                d.s_init,
                options,
                self._counted("normal", d.normal),
                self._counted("cost", d.sample_cost),
                d.basis_scale,
            )

        return solve

    def run(self, options):
        """Solve, returning ``(S, info)`` and the evaluations of the normal equations and
        of the cost."""
        import jax

        self.ran.update(normal=0, cost=0)
        out = jax.block_until_ready(jax.jit(self.solver(options))(self.disc))
        return out, self.ran["normal"], self.ran["cost"]


def _disc(name):
    p = PROBLEMS[name]
    args = (p.start, p.goal, p.points_world, p.goal_pixels, p.camera, p.t_f)
    return ov.planning.least_squares_problem(*args, **SMALL, weights=p.weights).args


def test_real_time_iterations_run_exactly_k_branch_free_iterations():
    """The fixed-iteration mode: no data-dependent branch in the solver's program (no
    ``cond``, no ``while`` whose trip count depends on the data), k evaluations of the
    normal equations and one of the cost, costs that never rise, and with enough
    iterations the optimum of the convergence mode."""
    import jax

    from ovs_jax.planning.solver import SolverOptions

    p = PROBLEMS["turning_goal"]
    kw = dict(SMALL, weights=p.weights, fixed_iterations=True)
    args = (p.start, p.goal, p.points_world, p.goal_pixels, p.camera, p.t_f)
    counted = _CountedSolve(_disc("turning_goal"))
    for unroll in (0, 5):
        options = SolverOptions(max_iterations=5, fixed_iterations=True, unroll_limit=unroll)
        counted.traced.update(normal=0, cost=0)
        jaxpr = str(jax.make_jaxpr(counted.solver(options))(counted.disc))
        assert " cond[" not in jaxpr
        assert "while[" not in jaxpr or unroll == 0  # a fori_loop of static length
        # one copy of the normal equations and one of the cost in the program
        assert counted.traced == {"normal": 1, "cost": 1}
    # k = 5 iterations evaluate the normal equations 5 times (at the start and at 4
    # trial points) and the cost once (at the last trial point)
    assert counted.run(options)[1:] == (5, 1)
    t = ov.optimize_trajectory(*args, **kw)
    history = np.asarray(t.info.cost_history)
    assert history.shape == (SMALL["max_iterations"] + 1,)
    assert np.all(np.diff(history) <= 1e-9 * history[0])  # roundoff of two cost sums
    assert int(t.info.status) == ov.SolverStatus.CONVERGED
    converged = _solve("turning_goal", "exact")
    np.testing.assert_allclose(float(t.info.cost), float(converged.info.cost), rtol=1e-6)
