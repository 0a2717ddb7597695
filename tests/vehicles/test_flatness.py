"""The quadrotor's flatness maps (ovs_jax.vehicles.quadrotor.flatness)."""

import jax
import jax.numpy as jnp
import numpy as np

import ovs_jax as ov
from ovs_jax.geometry.rotations import vee
from ovs_jax.planning import bezier as bz
from ovs_jax.vehicles import quadrotor as qr


def _random_flat_curve(seed, num_points=7):
    rng = np.random.default_rng(seed)
    k = rng.normal(size=(num_points, 4)) * np.array([1.0, 1.0, 0.3, 0.5])
    k[:, 2] += 2.0
    return jnp.asarray(k)


def test_hover_gives_yaw_rotation_and_weight(quadrotor):
    yaws = jnp.linspace(-3.0, 3.0, 7)
    flat = jnp.zeros((7, 5, 4)).at[:, 0, 3].set(yaws).at[:, 0, :3].set(jnp.array([1.0, 2, 3]))
    st, thrust, torque = jax.jit(jax.vmap(lambda f: qr.flat_to_state_and_controls(f, quadrotor)))(
        flat
    )
    np.testing.assert_allclose(st.rotation, jax.vmap(ov.geometry.yaw_rotation)(yaws), atol=1e-12)
    np.testing.assert_allclose(thrust, quadrotor.mass * 9.81, rtol=1e-12)
    np.testing.assert_allclose(torque, 0.0, atol=1e-12)
    np.testing.assert_allclose(st.angular_velocity, 0.0, atol=1e-12)
    np.testing.assert_allclose(st.position, np.broadcast_to([1.0, 2, 3], (7, 3)))


def _rates_by_autodiff(flat, quadrotor):
    """ω = vee(RᵀṘ) with Ṙ a jvp of R(a, γ) along (y⃛_t, γ̇), and ω̇ a second jvp along
    (y⃛_t, γ̇, y⁗_t, γ̈): the route docs/design.md §3 calls simplest, independent of the
    closed forms the package implements."""
    g = quadrotor.gravity_vector

    def omega(acc, yaw, jerk, yaw_rate):
        r, r_dot = jax.jvp(qr.rotation_from_flat, (acc, yaw), (jerk, yaw_rate))
        return vee(r.T @ r_dot)

    def one(f):
        primals = (f[2, :3] - g, f[0, 3], f[3, :3], f[1, 3])
        return jax.jvp(omega, primals, (f[3, :3], f[1, 3], f[4, :3], f[2, 3]))

    return jax.vmap(one)(flat)


def test_rates_match_closed_forms_and_inverse_map(quadrotor):
    k = _random_flat_curve(5)
    t = jnp.linspace(0.1, 2.4, 9)
    flat = jnp.moveaxis(bz.evaluate(k, t, 2.5, 4), 0, 1)
    st, thrust, torque = qr.flat_to_state_and_controls(flat, quadrotor)
    # The closed forms against forward-mode autodiff of the attitude map.
    w_ad, w_dot_ad = _rates_by_autodiff(flat, quadrotor)
    np.testing.assert_allclose(st.angular_velocity, w_ad, atol=1e-12)
    j = quadrotor.inertia
    torque_ad = w_dot_ad @ j.T + jnp.cross(w_ad, w_ad @ j.T)
    np.testing.assert_allclose(torque, torque_ad, atol=1e-12, rtol=1e-10)
    assert float(jnp.abs(w_dot_ad).max()) > 0.1  # a sample with real angular acceleration
    r, jerk, m = st.rotation, flat[:, 3, :3], quadrotor.mass
    wx = -m * jnp.einsum("ki,ki->k", r[:, :, 1], jerk) / thrust
    wy = m * jnp.einsum("ki,ki->k", r[:, :, 0], jerk) / thrust
    np.testing.assert_allclose(w_ad[:, 0], wx, atol=1e-12)
    np.testing.assert_allclose(w_ad[:, 1], wy, atol=1e-12)
    # state_to_flat inverts ψ given T, Ṫ and the yaw derivatives.
    for i in range(0, 9, 4):
        si = jax.tree_util.tree_map(lambda a, i=i: a[i], st)
        tdot = m * jnp.dot(r[i, :, 2], flat[i, 3, :3])
        back = qr.state_to_flat(
            si,
            quadrotor,
            thrust=thrust[i],
            thrust_rate=tdot,
            yaw_acceleration=flat[i, 2, 3],
            yaw_jerk=flat[i, 3, 3],
        )
        np.testing.assert_allclose(back, flat[i, :4], atol=1e-10)
