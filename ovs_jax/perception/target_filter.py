"""A moving target's planar motion from its measured poses: a constant-turn extended
Kalman filter, pure and jittable.

The target (a ground platform: a car and what it carries) moves in the plane with
state ``x = (p_x, p_y, ψ, v, ω)``: position [m], heading [rad], forward speed [m/s]
and yaw rate [rad/s], under white longitudinal and yaw accelerations (the
constant-turn-rate-and-velocity model). Its measurements are world poses
``z = (p_x, p_y, ψ)`` — e.g. the 4-DoF PnP's pose of the target relative to the
camera composed with the vehicle's own state (:func:`world_pose_of_target`). The
prediction :meth:`ConstantTurnFilter.predicted_motion` at a horizon ``t`` gives the
pose and velocity a planner needs for a moving goal. Everything is a pure function
of arrays: ``jax.jit``, ``jax.vmap`` (a batch of targets) and ``jax.grad`` (through
the prediction) apply, and the Jacobians of the motion are ``jax.jacfwd``'s.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..geometry.rotations import wrap_angle
from ..validation import as_float_array, check_positive, register_checked_dataclass

__all__ = [
    "STATE_NAMES",
    "ConstantTurnFilter",
    "TargetEstimate",
    "constant_turn_motion",
    "world_pose_of_target",
]

STATE_NAMES = ("x", "y", "yaw", "speed", "yaw_rate")
"""The entries of the filter's state, in order."""


class TargetEstimate(NamedTuple):
    """The filter's belief: ``mean (..., 5)`` (see :data:`STATE_NAMES`) and its
    covariance ``cov (..., 5, 5)``."""

    mean: jax.Array
    cov: jax.Array


def _sinc(u):
    """``sin(u)/u``, 1 at u = 0, with a finite derivative there."""
    return jnp.sinc(u / jnp.pi)


def constant_turn_motion(mean, dt):
    """The constant-turn motion of ``mean (5,)`` over ``dt`` [s]: ``(5,)``.

    With a = ω dt the exact solution of ṗ = v (cos ψ, sin ψ), ψ̇ = ω, v̇ = ω̇ = 0 is

        p_x' = p_x + v dt cos(ψ + a/2) sinc(a/2),
        p_y' = p_y + v dt sin(ψ + a/2) sinc(a/2),    ψ' = ψ + a,

    (sinc(u) = sin(u)/u), which is the straight line at ω = 0 with no division there
    (``(sin(ψ + a) − sin ψ)/ω = 2 cos(ψ + a/2) sin(a/2)/ω``)."""
    x, y, psi, v, w = (mean[..., i] for i in range(5))
    half = 0.5 * w * dt
    step = v * dt * _sinc(half)
    heading = psi + half
    return jnp.stack(
        [x + step * jnp.cos(heading), y + step * jnp.sin(heading), psi + w * dt, v, w], -1
    )


def world_pose_of_target(vehicle_position, vehicle_yaw, relative_position, relative_yaw):
    """The target's world pose ``(p_x, p_y, ψ)`` ``(3,)`` from the vehicle's position
    ``(3,)`` and yaw [rad] and the target's position ``(3,)`` and yaw [rad] in the
    vehicle's yaw-aligned frame (the frame of a 4-DoF pose, roll and pitch zero):
    ``p = p_V + R_z(γ_V) p_rel`` (its x, y), ``ψ = γ_V + ψ_rel``."""
    c, s = jnp.cos(vehicle_yaw), jnp.sin(vehicle_yaw)
    px = vehicle_position[0] + c * relative_position[0] - s * relative_position[1]
    py = vehicle_position[1] + s * relative_position[0] + c * relative_position[1]
    return jnp.stack([px, py, vehicle_yaw + relative_yaw])


def _check_estimate(estimate: TargetEstimate) -> TargetEstimate:
    if not isinstance(estimate, TargetEstimate):
        raise TypeError(f"estimate must be a TargetEstimate, got {type(estimate).__name__}")
    mean = as_float_array(estimate.mean, "estimate.mean", (5,), batch=True)
    cov = as_float_array(estimate.cov, "estimate.cov", (5, 5), batch=True)
    return TargetEstimate(mean, cov)


@register_checked_dataclass
@dataclasses.dataclass(frozen=True)
class ConstantTurnFilter:
    """An extended Kalman filter of the constant-turn model (module docstring).

    Process noise: white accelerations a (longitudinal, std ``acceleration_std``
    [m/s²]) and α (yaw, std ``yaw_acceleration_std`` [rad/s²]) held over each step,
    entering as ``G = ∂x'/∂(a, α)`` with ``p' += ½dt² (cos ψ, sin ψ) a``,
    ``ψ' += ½dt² α``, ``v' += dt a``, ``ω' += dt α``: ``Q = G diag(σ_a², σ_α²) Gᵀ``.
    Measurement noise: ``R = diag(σ_p², σ_p², σ_ψ²)`` (``position_std`` [m],
    ``yaw_std`` [rad]). The parameters are pytree leaves (they can be traced,
    batched, differentiated).
    """

    acceleration_std: float | jax.Array = 0.5
    yaw_acceleration_std: float | jax.Array = 0.3
    position_std: float | jax.Array = 0.05
    yaw_std: float | jax.Array = 0.03

    def __post_init__(self):
        for f in dataclasses.fields(self):
            check_positive(getattr(self, f.name), f"ConstantTurnFilter.{f.name}")

    def initial(self, measurement, speed_std=2.0, yaw_rate_std=0.5) -> TargetEstimate:
        """The belief after a first measured pose ``measurement (..., 3)``: the pose
        with the measurement's covariance, speed and yaw rate 0 with stds
        ``speed_std`` [m/s] and ``yaw_rate_std`` [rad/s]."""
        z = as_float_array(measurement, "measurement", (3,), batch=True)
        check_positive(speed_std, "speed_std")
        check_positive(yaw_rate_std, "yaw_rate_std")
        zeros = jnp.zeros(z.shape[:-1] + (2,), z.dtype)
        mean = jnp.concatenate([jnp.asarray(z), zeros], -1)
        var = jnp.stack(
            [
                self.position_std**2,
                self.position_std**2,
                self.yaw_std**2,
                speed_std**2,
                yaw_rate_std**2,
            ]
        ).astype(z.dtype)
        cov = jnp.broadcast_to(jnp.diag(var), z.shape[:-1] + (5, 5))
        return TargetEstimate(mean, cov)

    def predict(self, estimate: TargetEstimate, dt) -> TargetEstimate:
        """The belief ``dt`` [s] ≥ 0 later: ``mean' = f(mean)`` (:func:`constant_turn_motion`),
        ``cov' = F cov Fᵀ + Q`` with ``F = ∂f/∂x`` (``jax.jacfwd``). Batched over the
        leading dims of the estimate."""
        estimate = _check_estimate(estimate)
        check_positive(dt, "dt", allow_zero=True)
        return self._predict(estimate, dt)

    def _predict(self, estimate: TargetEstimate, dt) -> TargetEstimate:
        if estimate.mean.ndim > 1:
            return jax.vmap(lambda e: self._predict(e, dt))(estimate)
        mean, cov = estimate
        jac = jax.jacfwd(constant_turn_motion)(mean, dt)
        psi, h2 = mean[2], 0.5 * dt * dt
        zero = jnp.zeros((), mean.dtype)
        g = jnp.stack(
            [
                jnp.stack([h2 * jnp.cos(psi), zero]),
                jnp.stack([h2 * jnp.sin(psi), zero]),
                jnp.stack([zero, h2 + zero]),
                jnp.stack([dt + zero, zero]),
                jnp.stack([zero, dt + zero]),
            ]
        )
        q = jnp.stack([self.acceleration_std**2, self.yaw_acceleration_std**2]).astype(mean.dtype)
        new_cov = jac @ cov @ jac.T + (g * q) @ g.T
        return TargetEstimate(constant_turn_motion(mean, dt), 0.5 * (new_cov + new_cov.T))

    def update(self, estimate: TargetEstimate, measurement, valid=True) -> TargetEstimate:
        """The belief after a measured pose ``measurement (..., 3)`` (where ``valid``,
        a bool per estimate: a frame without a pose leaves the belief as it is):
        innovation ``y = z − H mean`` with its yaw wrapped to (−π, π], H = [I₃ 0],
        ``S = H cov Hᵀ + R``, ``K = cov Hᵀ S⁻¹``, ``mean' = mean + K y`` and the
        Joseph form ``cov' = (I − KH) cov (I − KH)ᵀ + K R Kᵀ`` (symmetric, positive
        semidefinite in floating point)."""
        estimate = _check_estimate(estimate)
        z = as_float_array(measurement, "measurement", estimate.mean.shape[:-1] + (3,))
        valid = jnp.broadcast_to(jnp.asarray(valid, bool), estimate.mean.shape[:-1])
        return self._update(estimate, jnp.asarray(z, estimate.mean.dtype), valid)

    def _update(self, estimate: TargetEstimate, z, valid) -> TargetEstimate:
        if estimate.mean.ndim > 1:
            return jax.vmap(self._update)(estimate, z, valid)
        mean, cov = estimate
        r = jnp.diag(
            jnp.stack([self.position_std**2, self.position_std**2, self.yaw_std**2])
        ).astype(mean.dtype)
        h = jnp.eye(3, 5, dtype=mean.dtype)
        innovation = z - mean[:3]
        innovation = innovation.at[2].set(wrap_angle(innovation[2]))
        s = h @ cov @ h.T + r
        gain = jnp.linalg.solve(s, h @ cov).T  # cov Hᵀ S⁻¹ (S, cov symmetric)
        i_kh = jnp.eye(5, dtype=mean.dtype) - gain @ h
        new_cov = i_kh @ cov @ i_kh.T + gain @ r @ gain.T
        new = TargetEstimate(mean + gain @ innovation, 0.5 * (new_cov + new_cov.T))
        return jax.tree_util.tree_map(lambda a, b: jnp.where(valid, a, b), new, estimate)

    @staticmethod
    def predicted_motion(estimate: TargetEstimate, t):
        """``(position (..., 2), yaw (...), velocity (..., 2), yaw_rate (...))`` of the
        target ``t`` [s] ahead under the mean's constant turn: what a planner's moving
        goal needs at its final time."""
        estimate = _check_estimate(estimate)
        check_positive(t, "t", allow_zero=True)
        ahead = constant_turn_motion(estimate.mean, t)
        psi, v = ahead[..., 2], ahead[..., 3]
        velocity = jnp.stack([v * jnp.cos(psi), v * jnp.sin(psi)], -1)
        return ahead[..., :2], psi, velocity, ahead[..., 4]
