import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

import ovs_jax as ov
from ovs_jax.planning import bezier as bz

SPEC = ov.planning.bezier.BezierSpec(20, 3, 4)


@jax.jit
def _curve_from_weights(s_weights, y_start, y_end, t_f):
    k_r = bz.particular_solution(SPEC, bz.boundary_values(y_start, y_end, t_f))
    k = bz.control_points(SPEC, s_weights, k_r)
    ends = jnp.array([0.0, 1.0]) * t_f
    return bz.evaluate(k, ends, t_f, 3)  # (4, 2, 4)


@settings(max_examples=25, deadline=None, derandomize=True)
@given(
    arrays(np.float64, (SPEC.num_free, 4), elements=st.floats(-50, 50)),
    st.floats(0.5, 8.0),
)
def test_boundary_conditions_hold_for_any_nullspace_weights(s_weights, t_f):
    rng = np.random.default_rng(0)
    y_start, y_end = rng.normal(size=(4, 4)), rng.normal(size=(4, 4))
    d = np.asarray(_curve_from_weights(s_weights, y_start, y_end, t_f))
    scale = 1.0 + np.abs(s_weights).max()
    np.testing.assert_allclose(d[:, 0, :], y_start, atol=1e-9 * scale)
    np.testing.assert_allclose(d[:, 1, :], y_end, atol=1e-9 * scale)


def test_nullspace_is_orthonormal_and_annihilated():
    b, n = SPEC.boundary_matrix, SPEC.nullspace
    assert b.shape == (8, 20) and n.shape == (20, 12)
    np.testing.assert_allclose(b @ n, 0.0, atol=1e-10)
    np.testing.assert_allclose(n.T @ n, np.eye(12), atol=1e-12)


def test_derivatives_match_finite_differences():
    rng = np.random.default_rng(3)
    k = rng.normal(size=(20, 4))
    t_f, eps = 2.5, 1e-6
    t = np.linspace(0.1, 2.4, 7)
    d = bz.evaluate(k, t, t_f, 4)
    for order in range(1, 5):
        plus = bz.evaluate(k, t + eps, t_f, order - 1)[order - 1]
        minus = bz.evaluate(k, t - eps, t_f, order - 1)[order - 1]
        fd = (plus - minus) / (2 * eps)
        np.testing.assert_allclose(d[order], fd, rtol=1e-6, atol=1e-5 * np.abs(d[order]).max())


def test_derivative_factor_is_degree_not_num_control_points():
    # y'(0) = n (k_1 - k_0) / t_f with n = n_k - 1. The authors' C++ used n_k, which
    # would make this ratio n_k / (n_k - 1) = 20/19 ≈ 1.053, far outside the tolerance.
    k = np.zeros((20, 1))
    k[1, 0] = 1.0
    t_f = 2.0
    d1 = float(bz.evaluate(k, np.array([0.0]), t_f, 1)[1, 0, 0])
    assert d1 == pytest.approx(19 / t_f, rel=1e-12)
    assert abs(d1 / (20 / t_f) - 1.0) > 0.05
    # second derivative at 0: n(n-1)(k2 - 2k1 + k0)/t_f^2
    d2 = float(bz.evaluate(k, np.array([0.0]), t_f, 2)[2, 0, 0])
    assert d2 == pytest.approx(19 * 18 * (-2) / t_f**2, rel=1e-12)


def test_bernstein_partition_of_unity_and_vmap():
    s = jnp.linspace(0, 1, 11)
    basis = jax.vmap(lambda x: bz.bernstein(x, 19))(s)
    np.testing.assert_allclose(basis.sum(-1), 1.0, atol=1e-12)
    c = [math.comb(19, i) for i in range(20)]
    np.testing.assert_allclose(basis[5], np.array(c) * 0.5**19, rtol=1e-12)


def test_least_squares_init_recovers_curve_in_span():
    rng = np.random.default_rng(4)
    y0, y1 = np.zeros((4, 4)), np.zeros((4, 4))
    y1[0] = [8.0, 2.0, 0.0, 0.5]
    t_f = 3.0
    k_r = bz.particular_solution(SPEC, bz.boundary_values(y0, y1, t_f))
    s_true = rng.normal(size=(12, 4))
    k_true = bz.control_points(SPEC, s_true, k_r)
    s = jnp.linspace(0, 1, 65)
    y = bz.evaluate(k_true, s * t_f, t_f, 0)[0]
    s_fit = bz.fit_weights(SPEC, k_r, s, y, t_f, smooth_weight=0.0)
    np.testing.assert_allclose(s_fit, s_true, atol=1e-7)
    # With snap rows the fit is smoother (lower snap) than the data.
    s_smooth = bz.fit_weights(SPEC, k_r, s, y, t_f, smooth_weight=1e-2)
    snap = lambda w: jnp.abs(bz.evaluate(bz.control_points(SPEC, w, k_r), s * t_f, t_f, 4)[4])  # noqa: E731
    assert float(snap(s_smooth).max()) < float(snap(s_true).max())


def test_bad_bezier_parameters():
    with pytest.raises(ValueError, match="num_control_points"):
        ov.planning.bezier.BezierSpec(8, 3)
    with pytest.raises(TypeError, match="num_control_points"):
        ov.planning.bezier.BezierSpec(20.5, 3)
    with pytest.raises(ValueError, match="t_f"):
        bz.checked_final_time(0.0)
    with pytest.raises(ValueError, match="t_f"):
        bz.checked_final_time(float("nan"))
