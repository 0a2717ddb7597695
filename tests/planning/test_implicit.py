"""Implicit gradients through the solver (ovs_jax.planning.implicit), on small problems."""

import jax
import jax.numpy as jnp
import pytest
from problems import SMALL_DIFFERENTIABLE, START, facade_features

import ovs_jax as ov

SMALL = SMALL_DIFFERENTIABLE


@pytest.fixture(scope="module")
def small_features():
    return facade_features(20)


@pytest.fixture(scope="module")
def loss_and_grad(small_features, camera):
    """The loss of a plan in (H, t_f, goal x) and its implicit gradient, with the default
    solver settings, jitted together: one compilation for the module (gradients under
    ``vmap`` are exercised by the batched tuning of ``test_research``). A differentiated
    solve is polished by exact-Newton steps, which converge it to machine precision, so
    the loss values are the reference for central differences too."""
    pts, pix = small_features

    def loss(h, t_f, goal_x):
        goal = ov.HoverGoal(jnp.stack([goal_x, 2.0, 2.0]), 0.0)
        t = ov.optimize_trajectory(
            START,
            goal,
            pts,
            pix,
            camera,
            t_f,
            weights=ov.Weights().replace(image=h),
            **SMALL,
        )
        return 1e-4 * jnp.mean(t.image_error**2) + jnp.mean(t.thrust**2)

    return jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2)))


H, GOAL_X = 0.01, 8.0
FINAL_TIMES = (3.0, 3.6)
STEPS = (1e-5, 1e-4, 1e-4)


def test_implicit_gradients_match_central_differences(loss_and_grad):
    """The gradients with default solver settings (the solve polished because it is
    differentiated) at two speeds, each against central differences of the polished
    solves: within 1e-4 relative."""
    slopes = []

    def loss(*x):
        return float(loss_and_grad(*map(jnp.asarray, x))[0])

    for t_f in FINAL_TIMES:
        x0 = (H, t_f, GOAL_X)
        grads = loss_and_grad(*map(jnp.asarray, x0))[1]
        slopes.append(float(grads[1]))
        for i, step in enumerate(STEPS):
            up, down = list(x0), list(x0)
            up[i] += step
            down[i] -= step
            fd = (loss(*up) - loss(*down)) / (2 * step)
            assert float(grads[i]) == pytest.approx(fd, rel=1e-4), (t_f, i)
    assert max(slopes) < 0  # more time, less thrust
