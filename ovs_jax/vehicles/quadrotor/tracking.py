"""The quadrotor's trajectory-tracking controller (the paper's §IV set-up).

A velocity controller with position feedback around a flat reference, with a
geometric attitude controller underneath:

    v_cmd = v_r + k_p (p_r - p),        a_cmd = a_r + k_v (v_cmd - v),
    f = m (a_cmd - g),  T = f · R e_3,  R_d = R(f, γ_r)  (the flatness attitude map),
    τ = J (-k_R e_R - k_ω (ω - ω_r)) - Jω × ω,   e_R = ½ vee(R_dᵀ R - Rᵀ R_d),

so that ``ω̇ = -k_R e_R - k_ω (ω - ω_r)``.

With ``TrackingGains(max_tilt=θ)`` the thrust is limited as PX4's multicopter
position controller limits it (``MPC_TILTMAX_AIR``, ``MPC_THR_MIN``; horizontal and
vertical acceleration coupled, ``MPC_ACC_DECOUPLE`` off): the body z axis
``z_d = (a_x, a_y, max(a_z + |g|, ε)) / ‖·‖`` (``a = a_cmd``) tilted at most θ from the
vertical, the collective thrust ``T_d = m (a_z + |g|) / z_d·e_3``, at least
``min_thrust`` · m|g|, and ``f = T_d z_d`` in place of ``m (a_cmd - g)``. Within the
limits that is the same ``f``; beyond them a large tracking error never commands a
thrust pointing down (a flip).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from ...geometry.rotations import vee
from .flatness import flat_to_state_and_controls, rotation_from_flat

__all__ = ["TrackingGains", "tracking_control"]


@dataclasses.dataclass(frozen=True)
class TrackingGains:
    """Gains of the tracking controller [1/s, 1/s, 1/s², 1/s]; ``max_tilt`` [rad] (None:
    no limit) and ``min_thrust`` (a fraction of the hover thrust m|g|) limit the thrust
    as PX4's position controller does (module docstring)."""

    position: float = 2.0
    velocity: float = 4.0
    attitude: float = 150.0
    rate: float = 25.0
    max_tilt: float | None = None
    min_thrust: float = 0.0


def tracking_control(state, ref_flat, params, gains: TrackingGains):
    """Controls ``u = (τ, T)`` ``(4,)`` that track the flat reference ``ref_flat``
    ``(5, 4)`` (derivatives 0..4 of x, y, z, γ at the current time) from ``state``
    (see module doc). Pure and jittable."""
    ref_state, _, _ = flat_to_state_and_controls(ref_flat, params)
    p, v, r, w = state.position, state.velocity, state.rotation, state.angular_velocity
    v_cmd = ref_flat[1, :3] + gains.position * (ref_flat[0, :3] - p)
    a_cmd = ref_flat[2, :3] + gains.velocity * (v_cmd - v)
    f = params.mass * (a_cmd - params.gravity_vector)
    if gains.max_tilt is not None:
        f = _limited_thrust(a_cmd, params, gains)
    thrust = jnp.maximum(jnp.dot(f, r[:, 2]), 0.0)
    r_d = rotation_from_flat(f / params.mass, ref_flat[0, 3])
    e_r = 0.5 * vee(r_d.T @ r - r.T @ r_d)
    j = jnp.asarray(params.inertia)
    w_dot = -gains.attitude * e_r - gains.rate * (w - ref_state.angular_velocity)
    tau = j @ w_dot - jnp.cross(j @ w, w)
    return jnp.concatenate([tau, thrust[None]])


def _limited_thrust(a_cmd, params, gains: TrackingGains):
    """The thrust vector ``(3,)`` [N] of the command ``a_cmd`` under PX4's tilt and
    thrust limits (module docstring)."""
    g = jnp.linalg.norm(params.gravity_vector)
    horizontal = a_cmd[:2]
    h = jnp.sqrt(jnp.sum(horizontal**2) + 1e-30)
    vertical = jnp.maximum(a_cmd[2] + g, 1e-3 * g)
    tilt = jnp.minimum(jnp.arctan2(h, vertical), gains.max_tilt)
    z_d = jnp.concatenate([jnp.sin(tilt) * horizontal / h, jnp.cos(tilt)[None]])
    thrust = params.mass * (a_cmd[2] + g) / z_d[2]
    return jnp.maximum(thrust, gains.min_thrust * params.mass * g) * z_d
