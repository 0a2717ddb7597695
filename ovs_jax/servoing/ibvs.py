"""Image-based visual servoing (IBVS) for an underactuated vehicle: the baseline.

The law is the rotation-compensated ("virtual camera") IBVS of the aerial-servoing
literature (Le Bras, Hamel, Mahony, Barat, Thadasack, IROS 2009; Mahony, Corke,
Chaumette, IROS 2008; the classic law of Chaumette & Hutchinson, IEEE RAM 2006): the
measured features are re-expressed in a *virtual camera* V that has the real
camera's mount and the body's heading but not its roll and pitch, so that the
attitude the vehicle takes to accelerate does not enter the image error; a velocity
command in (v, ψ̇) — the degrees of freedom an upright vehicle controls — then comes
from the interaction matrix with the measured depths. The derivation is in
docs/design.md §11.

Frames: ``R_WV = Rz(ψ) R_BC``, so a measured camera-frame point ``P_C`` is
``P_V = R_BCᵀ R_GB R_BC P_C`` (``R_GB = Rz(ψ)ᵀ R_WB``, the IMU's roll and pitch) and
its features are ``s = (X_V/Z_V, Y_V/Z_V)``. With the velocity ``v_G = Rz(ψ)ᵀ ṗ`` of
the body in its gravity-aligned frame G and the yaw rate r, V moves with linear
velocity ``R_BCᵀ v_G`` and angular velocity ``r a``, ``a = R_BCᵀ e_z``, both in V, and

    ṡ = L(s, Z) (v_G, r),   L = [ L_v R_BCᵀ ,  L_ω a ]   (2 × 4 per point),
    L_v = [[-1/Z, 0, x/Z], [0, -1/Z, y/Z]],
    L_ω = [[x y, -(1 + x²), y], [1 + y², -x y, -x]].

The command is ``(v_G, r) = -λ (Σ L_iᵀL_i + εI)⁻¹ Σ L_iᵀ (s_i - s*_i)`` over the
features in view, ``s*`` the goal image's features (the goal camera is upright, so it
is its own virtual camera), scaled down as a whole so that ``‖v_G‖`` stays within the
speed envelope and ``|r| ≤ r_max``. The vehicle follows it through a rate limiter
(``‖v̇_ref‖ ≤ a_max``; :mod:`ovs_jax.simulation.velocity`) and its tracking
controller (:mod:`ovs_jax.vehicles.quadrotor.tracking`: velocity loop, geometric
attitude control underneath).

Matching the sweep's nominal speeds (docs/design.md §11): IBVS has no final time, so
a trial of final time t_f and distance d = ‖Δp‖ gets the envelope of a rest-to-rest
septic (minimum-snap) profile of the same duration — its speed on the way up to its
peak ``v_max = 2.1875 d/t_f``, then that peak, and ``a_max = 7.513 d/t_f²`` — and the
exponential rate ``λ = ln(d / goal tolerance) / t_f``, at which the unsaturated law
would close the distance to the goal tolerance at t_f.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..geometry.camera import Camera, pixels_to_camera
from ..geometry.rotations import yaw_rotation
from ..validation import check_positive, register_checked_dataclass

__all__ = [
    "IBVSGains",
    "IBVSLimits",
    "ibvs_command",
    "interaction_matrix",
    "floored_norm",
    "normalized_goal_features",
    "speed_envelope",
    "virtual_features",
]

SEPTIC_PEAK_SPEED = 2.1875
"""Peak of ṡ for the rest-to-rest septic s(τ) = 35τ⁴ - 84τ⁵ + 70τ⁶ - 20τ⁷ (times d/t_f)."""
SEPTIC_PEAK_ACCELERATION = 7.513188
"""Peak of |s̈| of the same profile (times d/t_f²)."""


@register_checked_dataclass
@dataclasses.dataclass(frozen=True)
class IBVSGains:
    """The IBVS law's constants (hashable, and a pytree of four scalar leaves: a trial's
    gains may be traced, e.g. differentiated by
    :func:`~ovs_jax.simulation.differentiable.closed_loop_objective` or batched one per
    trial by :func:`~ovs_jax.simulation.run_ideal_trials`).

    Attributes:
      speed_ratio: v_max = speed_ratio · d / t_f (default: the septic profile's peak).
      acceleration_ratio: a_max = acceleration_ratio · d / t_f² (same).
      max_yaw_rate: r_max [rad/s].
      damping: ε of the least-squares solve, relative to the trace of ΣLᵀL.
      gain_ratio: λ = gain_ratio · ln(max(d / tol, e)) / t_f (default 1: the error
        decays to the goal tolerance over t_f).
    """

    speed_ratio: float = SEPTIC_PEAK_SPEED
    acceleration_ratio: float = SEPTIC_PEAK_ACCELERATION
    max_yaw_rate: float = 1.0
    damping: float = 1e-6
    gain_ratio: float = 1.0

    def __post_init__(self):
        for name in ("speed_ratio", "acceleration_ratio", "max_yaw_rate", "gain_ratio"):
            check_positive(getattr(self, name), f"IBVSGains.{name}")
        check_positive(self.damping, "IBVSGains.damping", allow_zero=True)

    def limits(self, t_f, distance, goal_tolerance: float) -> IBVSLimits:
        """The per-trial :class:`IBVSLimits` of final time ``t_f`` (may be traced) over
        ``distance`` [m] (may be traced) to within ``goal_tolerance`` [m] (module doc)."""
        t_f = jnp.asarray(t_f)
        rate = jnp.log(jnp.maximum(distance / goal_tolerance, math.e))
        return IBVSLimits(
            gain=self.gain_ratio * rate / t_f,
            max_speed=self.speed_ratio * distance / t_f,
            max_acceleration=self.acceleration_ratio * distance / t_f**2,
            max_yaw_rate=jnp.full_like(t_f, self.max_yaw_rate),
            final_time=t_f,
        )


class IBVSLimits(NamedTuple):
    """The law's per-trial values: gain λ [1/s], v_max [m/s], a_max [m/s²], r_max
    [rad/s] and the final time t_f [s] of the speed envelope (:func:`speed_envelope`)."""

    gain: jax.Array
    max_speed: jax.Array
    max_acceleration: jax.Array
    max_yaw_rate: jax.Array
    final_time: jax.Array


def speed_envelope(limits: IBVSLimits, t):
    """The speed limit at time t [s]: the septic profile's speed on its way up, then its
    peak, ``v_max · min(1, 64 τ³ (1 - τ)³ for τ = t/t_f < ½)``: the command starts from
    rest as gently as a planned trajectory does."""
    tau = jnp.clip(t / limits.final_time, 0.0, 0.5)
    return limits.max_speed * 64.0 * tau**3 * (1.0 - tau) ** 3


def virtual_features(camera: Camera, pixels, depth, rotation):
    """Features ``s (M, 2)`` and depths ``Z_V (M,)`` in the virtual camera of
    measured ``pixels (M, 2)`` with ``depth (M,)`` (along the real optical axis), seen
    by a body of attitude ``rotation (3, 3)``: ``P_V = R_BCᵀ R_GB R_BC Z K⁻¹ (u, 1)``,
    ``s = (X_V, Y_V) / Z_V``."""
    r_bc = camera.body_to_camera
    yaw = jnp.arctan2(rotation[1, 0], rotation[0, 0])
    r_gb = yaw_rotation(yaw).T @ rotation
    r_vc = r_bc.T @ r_gb @ r_bc
    p_v = pixels_to_camera(camera, pixels, depth) @ r_vc.T
    z = p_v[:, 2]
    z_safe = jnp.where(jnp.abs(z) > 1e-9, z, 1e-9)
    return p_v[:, :2] / z_safe[:, None], z


def normalized_goal_features(camera: Camera, goal_pixels):
    """Goal features ``s* = K⁻¹ (p*, 1)`` ``(M, 2)`` (the upright goal camera is its own
    virtual camera)."""
    return jnp.stack(
        [
            (goal_pixels[:, 0] - camera.cx) / camera.fx,
            (goal_pixels[:, 1] - camera.cy) / camera.fy,
        ],
        -1,
    )


def interaction_matrix(s, z, r_bc):
    """``L (M, 2, 4)`` with ``ṡ_i = L_i (v_G, r)`` for virtual-camera features
    ``s (M, 2)`` at depths ``z (M,)`` (module doc); ``r_bc (3, 3)`` the camera mount."""
    x, y = s[:, 0], s[:, 1]
    inv_z = 1.0 / z
    zero = jnp.zeros_like(x)
    l_v = jnp.stack(
        [jnp.stack([-inv_z, zero, x * inv_z], -1), jnp.stack([zero, -inv_z, y * inv_z], -1)], -2
    )  # (M, 2, 3)
    l_w = jnp.stack(
        [jnp.stack([x * y, -(1.0 + x * x), y], -1), jnp.stack([1.0 + y * y, -x * y, -x], -1)], -2
    )
    a = r_bc.T @ jnp.array([0.0, 0.0, 1.0], r_bc.dtype)
    return jnp.concatenate([l_v @ r_bc.T, (l_w @ a)[..., None]], -1)


def floored_norm(x, floor=1e-12):
    """``max(‖x‖, floor)`` for ``x (..., n)`` with a finite derivative everywhere: the
    root of ``max(‖x‖², floor²)`` (``jnp.linalg.norm``'s derivative at x = 0 is 0/0,
    NaN even under a ``maximum``: the IBVS command and its rate limiter start at 0)."""
    return jnp.sqrt(jnp.maximum(jnp.sum(x * x, -1), floor * floor))


def ibvs_command(s, z, s_goal, mask, r_bc, limits: IBVSLimits, gains: IBVSGains, t=None):
    """The IBVS velocity command (module doc): ``(v_G (3,), r ())`` from the features
    ``s (M, 2)``, depths ``z (M,)``, goal features ``s_goal (M, 2)`` and the in-view
    ``mask (M,)``, saturated to the limits (the speed to :func:`speed_envelope` at time
    ``t`` [s]; None: to v_max). Zero when nothing is in view. Pure and jittable."""
    w = mask.astype(s.dtype)
    z = jnp.where(mask, z, 1.0)
    lmat = interaction_matrix(s, z, r_bc) * w[:, None, None]
    e = jnp.where(mask[:, None], s - s_goal, 0.0)
    a = jnp.einsum("mki,mkj->ij", lmat, lmat)
    b = jnp.einsum("mki,mk->i", lmat, e)
    reg = gains.damping * (jnp.trace(a) + 1e-12) * jnp.eye(4, dtype=s.dtype)
    u = -limits.gain * jnp.linalg.solve(a + reg, b)
    max_speed = limits.max_speed if t is None else speed_envelope(limits, t)
    scale = jnp.minimum(
        1.0,
        jnp.minimum(
            max_speed / floored_norm(u[:3]),
            limits.max_yaw_rate / jnp.maximum(jnp.abs(u[3]), 1e-12),
        ),
    )
    u = jnp.where(jnp.sum(w) > 0, u * scale, 0.0)
    return u[:3], u[3]
