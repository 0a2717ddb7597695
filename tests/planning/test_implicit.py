"""Implicit gradients through the solver (ovs_jax.planning.implicit), on small problems."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from problems import SMALL_DIFFERENTIABLE, START, facade_features

import ovs_jax as ov

SMALL = SMALL_DIFFERENTIABLE


@pytest.fixture(scope="module")
def small_features():
    return facade_features(20)


@pytest.fixture(scope="module")
def loss_and_grad(small_features, camera):
    """The loss of a plan in (H, t_f, goal x) and its jitted gradient, compiled once for
    the module."""
    pts, pix = small_features

    def loss(h, t_f, goal_x):
        goal = ov.HoverGoal(jnp.stack([goal_x, 2.0, 2.0]), 0.0)
        t = ov.optimize_trajectory(
            START, goal, pts, pix, camera, t_f, weights=ov.Weights().replace(image=h), **SMALL
        )
        return 1e-4 * jnp.mean(t.image_error**2) + jnp.mean(t.thrust**2)

    return jax.jit(loss), jax.jit(jax.grad(loss, argnums=(0, 1, 2)))


X0 = (0.01, 3.0, 8.0)


def test_implicit_gradients_match_central_differences(loss_and_grad):
    loss, grad = loss_and_grad
    grads = grad(*map(jnp.asarray, X0))
    for i, step in enumerate((1e-5, 1e-4, 1e-4)):
        up, down = list(X0), list(X0)
        up[i] += step
        down[i] -= step
        fd = (loss(*map(jnp.asarray, up)) - loss(*map(jnp.asarray, down))) / (2 * step)
        assert float(grads[i]) == pytest.approx(float(fd), rel=1e-4), i


def test_gradient_under_vmap_over_speeds(loss_and_grad):
    _, grad = loss_and_grad
    h = jnp.full(2, X0[0])
    speeds = jnp.array([3.6, 3.0])
    goal_x = jnp.full(2, X0[2])
    vmapped = jax.jit(jax.vmap(grad))(h, speeds, goal_x)
    # The same implicit gradients as one speed at a time (which the test above checks
    # against finite differences).
    for i, tf in enumerate(speeds):
        single = grad(h[i], tf, goal_x[i])
        np.testing.assert_allclose([g[i] for g in vmapped], single, rtol=1e-8)
    assert bool(jnp.all(vmapped[1] < 0))  # more time, less thrust
