"""Flying a velocity command: how the IBVS baseline moves the vehicle between frames.

Over one frame period (S control steps of dt) the reference velocity moves toward the
commanded ``v_cmd`` at a bounded rate (a rate limiter, ``‖v̇_ref‖ ≤ a_max``), the
reference heading turns at the commanded yaw rate r, and the vehicle's tracking
controller (``vehicle.tracking_control``; for the quadrotor the velocity loop with
geometric attitude control of :mod:`ovs_jax.vehicles.quadrotor.tracking`) follows the
flat reference

    x_ref = (p, ψ_k + r t),   ẋ_ref = (v_ref, r),   ẍ_ref = (v̇_ref, 0),   higher = 0,

with the position reference set to the current position (no position feedback: a
velocity command has none), under the same force noise as the MPC loop.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..geometry.camera import Camera
from ..geometry.rotations import yaw_rotation
from ..servoing.ibvs import (
    IBVSGains,
    IBVSLimits,
    floored_norm,
    ibvs_command,
    normalized_goal_features,
    virtual_features,
)
from ..vehicles.state import State
from .mpc import Flight
from .types import MPCOptions

__all__ = ["fly_velocity", "ibvs_step"]


def fly_velocity(
    state: State, v_ref, v_cmd, yaw_rate, max_acceleration, key, vehicle, options: MPCOptions
):
    """Fly ``(v_cmd (3,), yaw_rate ())`` for one frame period from ``state`` with the
    reference velocity ``v_ref (3,)`` carried over from the last period (module doc).
    Needs a vehicle whose flat outputs are (x, y, z, ψ) with ``flat_order ≥ 4`` (the
    quadrotor). Returns ``(Flight, v_ref at the end)``; pure and jittable."""
    s, dt = options.steps_per_replan, options.control_period
    dtype = state.position.dtype
    forces = options.force_noise_std * jax.random.normal(key, (s, 3), dtype)
    yaw0 = jnp.arctan2(state.rotation[1, 0], state.rotation[0, 0])
    times = dt * jnp.arange(s, dtype=dtype)
    order = vehicle.flat_order

    def step(carry, inputs):
        x, v = carry
        t, fk = inputs
        dv = v_cmd - v
        limit = max_acceleration * dt
        dv = dv * jnp.minimum(1.0, limit / floored_norm(dv))
        v1 = v + dv
        ref = jnp.zeros((order + 1, 4), dtype)
        ref = ref.at[0, :3].set(x.position).at[0, 3].set(yaw0 + yaw_rate * t)
        ref = ref.at[1, :3].set(v1).at[1, 3].set(yaw_rate)
        ref = ref.at[2, :3].set(dv / dt)
        u = vehicle.tracking_control(x, ref, None)
        x1 = vehicle.step(x, jnp.stack([u, u, u]), dt, fk)
        return (x1, v1), (x1.position, u)

    (final, v_end), (positions, controls) = jax.lax.scan(step, (state, v_ref), (times, forces))
    return Flight(final, positions, controls), v_end


def ibvs_step(
    camera: Camera,
    pixels,
    depth,
    goal_pixels,
    mask,
    state: State,
    v_ref,
    limits: IBVSLimits,
    t,
    key,
    vehicle,
    options: MPCOptions,
    gains: IBVSGains,
):
    """One IBVS frame: the command of :func:`ovs_jax.servoing.ibvs_command` from the
    measured ``pixels (M, 2)`` with ``depth (M,)`` and their ``goal_pixels (M, 2)``
    (``mask (M,)`` the valid ones; ``camera`` the one the controller believes in),
    at the frame's time ``t`` [s] (its speed limit: the envelope at the end of the
    frame period), rotated into the world by the heading, flown for one frame period
    (:func:`fly_velocity`). Returns ``(Flight, v_ref)``; pure and jittable."""
    s, z = virtual_features(camera, pixels, depth, state.rotation)
    s_goal = normalized_goal_features(camera, goal_pixels)
    v_g, rate = ibvs_command(
        s, z, s_goal, mask, camera.body_to_camera, limits, gains, t + options.replan_period
    )
    yaw = jnp.arctan2(state.rotation[1, 0], state.rotation[0, 0])
    return fly_velocity(
        state, v_ref, yaw_rotation(yaw) @ v_g, rate, limits.max_acceleration, key, vehicle, options
    )
