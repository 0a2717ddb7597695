"""The public least-squares form of the planning problem (ovs_jax.planning.least_squares),
driven by this project's solver and by optimistix on the same residual."""

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from problems import facade_problem

import ovs_jax as ov
from ovs_jax.planning.least_squares import cost, residual

SMALL = dict(num_control_points=12, num_segments=16)


@pytest.fixture(scope="module")
def problem():
    p = facade_problem(20)
    return p, ov.planning.least_squares_problem(*p.arguments(), **SMALL)


def test_the_residual_is_the_solvers_objective(problem):
    p, ls = problem
    plan = ov.optimize_trajectory(*p.arguments(), max_iterations=100, rtol=1e-10, **SMALL)
    r = residual(ls.y0, ls.args)
    assert r.shape == ((SMALL["num_segments"] + 1) * (18 + 2 * 20),)
    np.testing.assert_allclose(0.5 * float(jnp.sum(r * r)), float(cost(ls.y0, ls.args)), rtol=1e-12)
    np.testing.assert_allclose(
        float(cost(ls.y0, ls.args)), float(plan.info.initial_cost), rtol=1e-12
    )
    # optimistix's Levenberg–Marquardt on the public residual reaches the same optimum
    solver = optx.LevenbergMarquardt(rtol=1e-10, atol=1e-10)
    sol = jax.jit(
        lambda y, a: optx.least_squares(residual, solver, y, a, max_steps=2000, throw=False).value
    )(ls.y0, ls.args)
    np.testing.assert_allclose(float(cost(sol, ls.args)), float(plan.info.cost), rtol=1e-6)


def test_least_squares_problem_takes_one_problem(problem):
    p, _ = problem
    start, goal, pts, pix, cam, _ = p.arguments()
    with pytest.raises(ValueError, match="one problem"):
        ov.planning.least_squares_problem(start, goal, pts, pix, cam, np.array([3.0, 3.5]))
