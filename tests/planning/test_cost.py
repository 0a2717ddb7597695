"""The per-sample residual and normal equations of the OVS cost (ovs_jax.planning.cost),
checked against finite differences of the whole residual."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from problems import GOAL, START, T_F, facade_features

import ovs_jax as ov
from ovs_jax.planning.bezier import BezierSpec
from ovs_jax.planning.cost import image_residual
from ovs_jax.planning.discretization import discretize
from ovs_jax.planning.optimize import plan_arguments, prepare


@pytest.fixture(scope="module")
def features():
    return facade_features(100)


@pytest.fixture(scope="module")
def discretized(features, camera):
    """A small problem with every weight non-zero and a turning goal, so that no block
    of the cost is left out, and a perturbed point S."""
    pts, pix = features
    pts, pix = pts[:15], pix[:15]
    weights = ov.Weights(
        control_reference=np.array([0.01, -0.02, 0.0, 4.0]),
        position=np.array([1.0, 2.0, 3.0]),
        attitude=np.array([4.0, 5.0, 6.0]),
        image=0.05,
    )
    prepared = prepare(
        *plan_arguments(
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
    )
    prob = discretize(prepared.problem, prepared.config)
    s0 = prob.s_init + 0.1 * np.random.default_rng(0).normal(size=prob.s_init.shape)
    return prob, s0


def _assembled(prob, s0, **kwargs):
    """The solver's gradient and Gram matrix at S from the per-sample normal equations."""
    ks = jnp.arange(prob.offset.shape[0])
    cost_k, grad_k, gram_k = jax.vmap(lambda f, k: prob.normal(f, k, **kwargs))(prob.flats(s0), ks)
    basis = prob.basis
    grad = np.asarray(jnp.einsum("dkl,kdj->lj", basis, grad_k.reshape(-1, 5, 4))).ravel()
    gram = gram_k.reshape(-1, 5, 4, 5, 4)
    hess = np.asarray(jnp.einsum("dkl,kdjei,ekq->ljqi", basis, gram, basis)).reshape(grad.size, -1)
    return float(jnp.sum(cost_k)), grad, hess


def test_jacobian_matches_finite_differences(discretized):
    """The structured normal equations (hand-written image block, forward mode over
    the flat entries the other rows depend on) against central differences of h."""
    prob, s0 = discretized
    h = jax.jit(prob.residual_vector)
    # Central differences of the full residual h(ξ), all columns in one batched call.
    x0, eps = np.asarray(s0).ravel(), 1e-6
    e = np.eye(x0.size) * eps
    hv = jax.jit(jax.vmap(lambda x: h(x.reshape(s0.shape))))
    jac_fd = np.asarray((hv(x0 + e) - hv(x0 - e)) / (2 * eps)).T
    r = np.asarray(h(s0))
    # The solver's structured normal equations, from exact per-sample Jacobians.
    _, grad, hess = _assembled(prob, s0)
    np.testing.assert_allclose(grad, jac_fd.T @ r, rtol=1e-6, atol=1e-6 * np.abs(grad).max())
    np.testing.assert_allclose(hess, jac_fd.T @ jac_fd, rtol=1e-6, atol=1e-6 * np.abs(hess).max())
    # And the dense autodiff Jacobian of h equals the central differences.
    jac_ad = np.asarray(jax.jit(jax.jacfwd(lambda s: h(s.reshape(s0.shape))))(jnp.asarray(x0)))
    np.testing.assert_allclose(jac_ad, jac_fd, rtol=1e-6, atol=1e-6 * np.abs(jac_ad).max())


def test_image_sums_in_float32_stay_close_to_float64(discretized):
    """``gram_dtype=float32`` (``PlannerConfig.image_precision="float32"``): the image
    block's per-point work in float32, the rest in float64; the normal equations move
    by float32's resolution, not more, and the cost stays the float64 one's to ~1e-7."""
    prob, s0 = discretized
    c64, g64, h64 = _assembled(prob, s0)
    c32, g32, h32 = _assembled(prob, s0, gram_dtype=jnp.float32)
    assert g32.dtype == np.float64 and h32.dtype == np.float64
    assert not np.array_equal(h32, h64)  # the sums did run in float32
    np.testing.assert_allclose(c32, c64, rtol=1e-6)
    np.testing.assert_allclose(g32, g64, rtol=0, atol=1e-5 * np.abs(g64).max())
    np.testing.assert_allclose(h32, h64, rtol=0, atol=1e-5 * np.abs(h64).max())
    with pytest.raises(ValueError, match="image_precision"):
        ov.planning.PlannerConfig(
            BezierSpec(12, 3, 4), 10, ov.planning.SolverOptions(), image_precision="half"
        )
    with pytest.raises(ValueError, match="warm_image_precision"):
        ov.MPCOptions(warm_image_precision="float16")


def test_a_masked_feature_gives_the_image_weight_a_finite_gradient(features, camera):
    """A masked feature (weight 0) has √(H·0) = 0 in the image block; its derivative
    in H is 0, not ∞·0 = NaN (which made the closed loop's image-weight gradient NaN
    whenever a plan had padded feature slots)."""
    pts, pix = features
    pose = jnp.array([0.0, 0.0, 2.0, 0.0, 0.0, 0.0, 0.0])
    w = jnp.array([1.0] * 4 + [0.0] * 2)
    vehicle = ov.Quadrotor()

    def cost(h):
        r = image_residual(pose, vehicle, camera, jnp.asarray(pts[:6]), jnp.asarray(pix[:6]), w, h)
        return jnp.sum(r * r)

    g = jax.grad(cost)(0.05)
    assert np.isfinite(float(g))
    # J is linear in H: the gradient is J / H
    assert float(g) == pytest.approx(float(cost(0.05)) / 0.05, rel=1e-12)
