"""The quadrotor's control and state rows of the cost
(ovs_jax.vehicles.quadrotor.cost_rows)."""

import jax.numpy as jnp
import numpy as np

import ovs_jax as ov
from ovs_jax.geometry.rotations import rotation_error
from ovs_jax.vehicles import quadrotor as qr
from ovs_jax.vehicles.quadrotor.cost_rows import control_state_residual


def test_control_state_rows_match_the_flat_map(quadrotor):
    """The component-form rows of the cost against the same terms built from the
    flatness map and ``rotation_error``, every weight non-zero (the defaults leave
    position and attitude at 0)."""
    rng = np.random.default_rng(3)
    flat = rng.normal(size=(6, 5, 4)) * np.array([1.0, 2.0, 3.0, 5.0, 10.0])[:, None]
    w = ov.Weights(
        control=np.array([3e4, 2e4, 1e4, 0.8]),
        control_reference=np.array([0.01, -0.02, 0.0, 4.9]),  # a reference may be < 0
        position=np.array([1.0, 2.0, 3.0]),
        attitude=np.array([4.0, 5.0, 6.0]),
        thrust_bounds=np.array([4.0, 6.0]),
    )
    goal_p, goal_r = np.array([8.0, 2.0, 2.0]), ov.geometry.yaw_rotation(0.7)
    got = control_state_residual(jnp.asarray(flat), w, quadrotor, goal_p, goal_r)
    st, thrust, torque = qr.flat_to_state_and_controls(flat, quadrotor)
    u = jnp.concatenate([torque, thrust[:, None]], -1)
    expected = jnp.concatenate(
        [
            jnp.sqrt(w.control) * (u - w.control_reference),
            jnp.sqrt(w.position) * (st.position - goal_p),
            jnp.sqrt(w.attitude) * rotation_error(st.rotation, goal_r),
            jnp.sqrt(w.velocity) * st.velocity,
            jnp.sqrt(w.angular_velocity) * st.angular_velocity,
            jnp.sqrt(w.thrust_bound_weight)
            * jnp.stack([jnp.maximum(4.0 - thrust, 0.0), jnp.maximum(thrust - 6.0, 0.0)], -1),
        ],
        -1,
    )
    np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-9)
    assert float(jnp.abs(expected[:, 7:10]).min()) > 0  # the attitude rows are exercised
    assert float(jnp.abs(expected[:, 16:]).max()) > 0  # and a thrust bound
