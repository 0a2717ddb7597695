"""The per-sample residual and normal equations of the OVS cost (ovs_jax.planning.cost),
checked against finite differences of the whole residual."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from problems import GOAL, START, T_F, facade_features

import ovs_jax as ov
from ovs_jax.planning.discretization import discretize
from ovs_jax.planning.optimize import prepare


@pytest.fixture(scope="module")
def features():
    return facade_features(100)


def test_jacobian_matches_finite_differences(features, camera):
    """The structured normal equations (hand-written image block, forward mode over
    the flat entries the other rows depend on) against central differences of h,
    every weight non-zero and a turning goal, so that no block is left out."""
    pts, pix = features
    pts, pix = pts[:15], pix[:15]
    weights = ov.Weights(
        control_reference=np.array([0.01, -0.02, 0.0, 4.0]),
        position=np.array([1.0, 2.0, 3.0]),
        attitude=np.array([4.0, 5.0, 6.0]),
        image=0.05,
    )
    prepared = prepare(
        START,
        ov.HoverGoal(GOAL.position, 0.3),
        pts,
        pix,
        camera,
        T_F,
        weights=weights,
        num_control_points=12,
        num_segments=10,
        max_iterations=5,
    )
    prob = discretize(prepared.problem, prepared.config)
    s0 = prob.s_init + 0.1 * np.random.default_rng(0).normal(size=prob.s_init.shape)
    h = jax.jit(prob.residual_vector)
    # Central differences of the full residual h(ξ), all columns in one batched call.
    x0, eps = np.asarray(s0).ravel(), 1e-6
    e = np.eye(x0.size) * eps
    hv = jax.jit(jax.vmap(lambda x: h(x.reshape(s0.shape))))
    jac_fd = np.asarray((hv(x0 + e) - hv(x0 - e)) / (2 * eps)).T
    r = np.asarray(h(s0))
    # The solver's structured normal equations, from exact per-sample Jacobians.
    ks = jnp.arange(prob.offset.shape[0])
    _, grad_k, gram_k = jax.vmap(prob.normal)(prob.flats(s0), ks)
    basis = prob.basis
    g = grad_k.reshape(-1, 5, 4)
    grad = np.asarray(jnp.einsum("dkl,kdj->lj", basis, g)).ravel()
    gram = gram_k.reshape(-1, 5, 4, 5, 4)
    hess = np.asarray(jnp.einsum("dkl,kdjei,ekq->ljqi", basis, gram, basis)).reshape(grad.size, -1)
    np.testing.assert_allclose(grad, jac_fd.T @ r, rtol=1e-6, atol=1e-6 * np.abs(grad).max())
    np.testing.assert_allclose(hess, jac_fd.T @ jac_fd, rtol=1e-6, atol=1e-6 * np.abs(hess).max())
    # And the dense autodiff Jacobian of h equals the central differences.
    jac_ad = np.asarray(jax.jit(jax.jacfwd(lambda s: h(s.reshape(s0.shape))))(jnp.asarray(x0)))
    np.testing.assert_allclose(jac_ad, jac_fd, rtol=1e-6, atol=1e-6 * np.abs(jac_ad).max())
