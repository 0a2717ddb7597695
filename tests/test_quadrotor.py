import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ovs_jax as ov
from ovs_jax import _bezier as bz
from ovs_jax._rotations import vee

DT = 0.002  # 500 Hz


def _random_flat_curve(seed, num_points=7):
    rng = np.random.default_rng(seed)
    k = rng.normal(size=(num_points, 4)) * np.array([1.0, 1.0, 0.3, 0.5])
    k[:, 2] += 2.0
    return jnp.asarray(k)


@pytest.fixture(scope="module")
def integrate_jit(params):
    return jax.jit(lambda s0, u: ov.integrate(s0, u, DT, params))


@pytest.mark.parametrize("seed", [0, 1])
def test_round_trip_flat_controls_through_dynamics(seed, params, integrate_jit):
    k = _random_flat_curve(seed)
    t_f, steps = 2.5, 1250  # 2.5 s at 500 Hz
    t = jnp.arange(steps) * DT
    stage_t = jnp.stack([t, t + DT / 2, t + DT], 1).reshape(-1)
    flat = jnp.moveaxis(bz.evaluate(k, stage_t, t_f, 4), 0, 1)
    _, thrust, torque = ov.flat_to_state_and_controls(flat, params)
    u = jnp.concatenate([torque, thrust[:, None]], -1).reshape(steps, 3, 4)
    ref = ov.flat_to_state(
        jnp.moveaxis(bz.evaluate(k, jnp.arange(steps + 1) * DT, t_f, 4), 0, 1), params
    )
    s0 = jax.tree_util.tree_map(lambda a: a[0], ref)
    traj = integrate_jit(s0, u)
    assert float(jnp.abs(traj.position - ref.position).max()) <= 1e-6
    assert float(jnp.abs(traj.velocity - ref.velocity).max()) <= 1e-6
    assert float(jnp.abs(traj.rotation - ref.rotation).max()) <= 1e-6
    assert float(jnp.abs(traj.angular_velocity - ref.angular_velocity).max()) <= 1e-5
    assert float(thrust.min()) > 1.0  # a real flight, not free fall
    tilt = jnp.degrees(jnp.arccos(ref.rotation[:, 2, 2]))
    assert float(tilt.max()) > 10.0  # and an agile one


def test_hover_gives_yaw_rotation_and_weight(params):
    yaws = jnp.linspace(-3.0, 3.0, 7)
    flat = jnp.zeros((7, 5, 4)).at[:, 0, 3].set(yaws).at[:, 0, :3].set(jnp.array([1.0, 2, 3]))
    st, thrust, torque = jax.jit(jax.vmap(lambda f: ov.flat_to_state_and_controls(f, params)))(flat)
    np.testing.assert_allclose(st.rotation, jax.vmap(ov.yaw_rotation)(yaws), atol=1e-12)
    np.testing.assert_allclose(thrust, params.mass * 9.81, rtol=1e-12)
    np.testing.assert_allclose(torque, 0.0, atol=1e-12)
    np.testing.assert_allclose(st.angular_velocity, 0.0, atol=1e-12)
    np.testing.assert_allclose(st.position, np.broadcast_to([1.0, 2, 3], (7, 3)))


def _rates_by_autodiff(flat, params):
    """ω = vee(RᵀṘ) with Ṙ a jvp of R(a, γ) along (y⃛_t, γ̇), and ω̇ a second jvp along
    (y⃛_t, γ̇, y⁗_t, γ̈): the route DESIGN.md §3 calls simplest, independent of the
    closed forms the package implements."""
    g = params.gravity_vector

    def omega(acc, yaw, jerk, yaw_rate):
        r, r_dot = jax.jvp(ov.rotation_from_flat, (acc, yaw), (jerk, yaw_rate))
        return vee(r.T @ r_dot)

    def one(f):
        primals = (f[2, :3] - g, f[0, 3], f[3, :3], f[1, 3])
        return jax.jvp(omega, primals, (f[3, :3], f[1, 3], f[4, :3], f[2, 3]))

    return jax.vmap(one)(flat)


def test_rates_match_closed_forms_and_inverse_map(params):
    k = _random_flat_curve(5)
    t = jnp.linspace(0.1, 2.4, 9)
    flat = jnp.moveaxis(bz.evaluate(k, t, 2.5, 4), 0, 1)
    st, thrust, torque = ov.flat_to_state_and_controls(flat, params)
    # The closed forms against forward-mode autodiff of the attitude map.
    w_ad, w_dot_ad = _rates_by_autodiff(flat, params)
    np.testing.assert_allclose(st.angular_velocity, w_ad, atol=1e-12)
    j = params.inertia
    torque_ad = w_dot_ad @ j.T + jnp.cross(w_ad, w_ad @ j.T)
    np.testing.assert_allclose(torque, torque_ad, atol=1e-12, rtol=1e-10)
    assert float(jnp.abs(w_dot_ad).max()) > 0.1  # a sample with real angular acceleration
    r, jerk, m = st.rotation, flat[:, 3, :3], params.mass
    wx = -m * jnp.einsum("ki,ki->k", r[:, :, 1], jerk) / thrust
    wy = m * jnp.einsum("ki,ki->k", r[:, :, 0], jerk) / thrust
    np.testing.assert_allclose(w_ad[:, 0], wx, atol=1e-12)
    np.testing.assert_allclose(w_ad[:, 1], wy, atol=1e-12)
    # state_to_flat inverts ψ given T, Ṫ and the yaw derivatives.
    for i in range(0, 9, 4):
        si = jax.tree_util.tree_map(lambda a, i=i: a[i], st)
        tdot = m * jnp.dot(r[i, :, 2], flat[i, 3, :3])
        back = ov.state_to_flat(
            si,
            params,
            thrust=thrust[i],
            thrust_rate=tdot,
            yaw_acceleration=flat[i, 2, 3],
            yaw_jerk=flat[i, 3, 3],
        )
        np.testing.assert_allclose(back, flat[i, :4], atol=1e-10)


def test_force_noise_is_seeded_and_keeps_rotation_orthonormal(params):
    s0 = ov.State.at_rest([0.0, 0.0, 2.0])
    u = jnp.tile(jnp.array([1e-4, 0.0, 0.0, params.mass * 9.81]), (200, 1))
    run = jax.jit(lambda key: ov.integrate(s0, u, DT, params, key=key, force_noise_std=1.0))
    a, b = run(jax.random.key(0)), run(jax.random.key(0))
    c = run(jax.random.key(1))
    np.testing.assert_array_equal(a.position, b.position)
    assert float(jnp.abs(a.position - c.position).max()) > 1e-4
    rtr = jnp.einsum("kji,kjl->kil", a.rotation, a.rotation)
    np.testing.assert_allclose(rtr, np.broadcast_to(np.eye(3), rtr.shape), atol=1e-12)
    # Without noise and with hover thrust the vehicle stays put.
    still = ov.integrate(s0, u.at[:, 0].set(0.0), DT, params)
    np.testing.assert_allclose(still.position[-1], [0, 0, 2.0], atol=1e-12)


def test_bad_quadrotor_input(params):
    with pytest.raises(ValueError, match="mass"):
        ov.QuadrotorParams(mass=0.0)
    with pytest.raises(ValueError, match="inertia"):
        ov.QuadrotorParams(inertia=np.array([1e-3, -1e-3, 1e-3]))
    with pytest.raises(ValueError, match="inertia"):
        ov.QuadrotorParams(inertia=np.ones((2, 2)))
    with pytest.raises(ValueError, match="flat"):
        ov.flat_to_state_and_controls(np.zeros((5, 3)), params)
    with pytest.raises(ValueError, match="non-finite"):
        ov.flat_to_state_and_controls(np.full((5, 4), np.nan), params)
    with pytest.raises(ValueError, match="State.position"):
        ov.State(np.zeros(2), np.zeros(3), np.eye(3), np.zeros(3))
    s0 = ov.State.at_rest([0.0, 0.0, 1.0])
    with pytest.raises(ValueError, match="controls"):
        ov.integrate(s0, np.zeros((10, 3)), DT, params)
    with pytest.raises(ValueError, match="dt"):
        ov.integrate(s0, np.zeros((10, 4)), -DT, params)
    with pytest.raises(ValueError, match="key"):
        ov.integrate(s0, np.zeros((10, 4)), DT, params, force_noise_std=1.0)
    bad = s0.replace(rotation=2 * np.eye(3))
    with pytest.raises(ValueError, match="state0.rotation"):
        ov.integrate(bad, np.zeros((10, 4)), DT, params)
