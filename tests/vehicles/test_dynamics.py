"""The quadrotor's dynamics and RK4 integration (ovs_jax.vehicles.quadrotor.dynamics)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ovs_jax as ov
from ovs_jax.planning import bezier as bz
from ovs_jax.vehicles import quadrotor as qr

DT = 0.002  # 500 Hz


def _random_flat_curve(seed, num_points=7):
    rng = np.random.default_rng(seed)
    k = rng.normal(size=(num_points, 4)) * np.array([1.0, 1.0, 0.3, 0.5])
    k[:, 2] += 2.0
    return jnp.asarray(k)


@pytest.fixture(scope="module")
def integrate_jit(quadrotor):
    return jax.jit(lambda s0, u: qr.integrate(s0, u, DT, quadrotor))


@pytest.mark.parametrize("seed", [0, 1])
def test_round_trip_flat_controls_through_dynamics(seed, quadrotor, integrate_jit):
    k = _random_flat_curve(seed)
    t_f, steps = 2.5, 1250  # 2.5 s at 500 Hz
    t = jnp.arange(steps) * DT
    stage_t = jnp.stack([t, t + DT / 2, t + DT], 1).reshape(-1)
    flat = jnp.moveaxis(bz.evaluate(k, stage_t, t_f, 4), 0, 1)
    _, thrust, torque = qr.flat_to_state_and_controls(flat, quadrotor)
    u = jnp.concatenate([torque, thrust[:, None]], -1).reshape(steps, 3, 4)
    ref = qr.flat_to_state(
        jnp.moveaxis(bz.evaluate(k, jnp.arange(steps + 1) * DT, t_f, 4), 0, 1), quadrotor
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


def test_force_noise_is_seeded_and_keeps_rotation_orthonormal(quadrotor):
    s0 = ov.State.at_rest([0.0, 0.0, 2.0])
    u = jnp.tile(jnp.array([1e-4, 0.0, 0.0, quadrotor.mass * 9.81]), (200, 1))
    run = jax.jit(lambda key: qr.integrate(s0, u, DT, quadrotor, key=key, force_noise_std=1.0))
    a, b = run(jax.random.key(0)), run(jax.random.key(0))
    c = run(jax.random.key(1))
    np.testing.assert_array_equal(a.position, b.position)
    assert float(jnp.abs(a.position - c.position).max()) > 1e-4
    rtr = jnp.einsum("kji,kjl->kil", a.rotation, a.rotation)
    np.testing.assert_allclose(rtr, np.broadcast_to(np.eye(3), rtr.shape), atol=1e-12)
    # Without noise and with hover thrust the vehicle stays put.
    still = qr.integrate(s0, u.at[:, 0].set(0.0), DT, quadrotor)
    np.testing.assert_allclose(still.position[-1], [0, 0, 2.0], atol=1e-12)
