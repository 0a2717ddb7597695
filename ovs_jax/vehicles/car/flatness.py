"""The kinematic car's flat maps (docs/design.md §10): flat outputs (x, y) ↔ state and
inputs, in closed form, including the samples where the car stands still.

Model (rear-axle bicycle, wheelbase L): ``ẋ = v cos θ``, ``ẏ = v sin θ``,
``θ̇ = v tan φ / L`` with inputs speed v ≥ 0 and steering angle φ. With p = (x, y):

    v = ‖ṗ‖,   θ = atan2(ẏ, ẋ),   κ = (ẋ ÿ - ẏ ẍ) / v³,   φ = atan(L κ),   θ̇ = v κ.

Where the car stands still (v = 0, the start and the goal) the heading is the
direction of the first non-zero derivative of the motion. The rest boundary
conditions (:func:`rest_boundary`) make it the jerk: ``ṗ = 0``, ``p̈ = ±a₀ h``,
``p⃛ = j₀ h`` with ``h = (cos θ, sin θ)`` (+ leaving, - arriving), so that

* near the start ``ṗ(t) ≈ a₀ h t``: the car leaves along h;
* near the goal ``ṗ(T - τ) ≈ a₀ h τ``: it arrives along h, forward;
* p⃛ ∥ p̈ keeps the curvature finite as v → 0 (with ``p⃛`` off the heading the
  curvature grows as 1/t and the steering jumps to ±90°);
* at v = 0 the heading is ``atan2(p⃛)`` at both ends (j₀ > 0), and the steering angle,
  which then has no effect on the motion (θ̇ = v tan φ / L = 0), is reported as 0.

A flat sample is ``(4, 2)``: rows p, ṗ, p̈, p⃛ (flat order d = 3; the heading at rest
needs p⃛). All maps are jittable and differentiable (the rest branch is selected with
a ``where`` whose unused branch gets safe inputs, so gradients stay finite).
"""

from __future__ import annotations

import jax.numpy as jnp

__all__ = [
    "REST_SPEED",
    "flat_components",
    "heading_from_rotation",
    "rest_boundary",
    "rotation_from_heading",
]

REST_SPEED = 1e-6
"""Below this speed [m/s] a flat sample counts as standing still."""


def _safe(vec, ok):
    """``vec (..., 2)`` where ``ok``, else (1, 0) (a direction that is never NaN)."""
    unit = jnp.stack([jnp.ones_like(vec[..., 0]), jnp.zeros_like(vec[..., 1])], -1)
    return jnp.where(ok[..., None], vec, unit)


def flat_components(flat, wheelbase):
    """The car's state and inputs from flat samples ``(..., 4, 2)``.

    Returns:
      ``(speed v, heading θ, curvature κ, steering φ, heading rate θ̇)``, each
      ``(...)``; at rest v = κ = φ = θ̇ = 0 and θ = atan2(p⃛).
    """
    d1, d2, d3 = flat[..., 1, :], flat[..., 2, :], flat[..., 3, :]
    speed_sq = jnp.sum(d1 * d1, -1)
    moving = speed_sq > REST_SPEED**2
    d1s = _safe(d1, moving)
    d3s = _safe(d3, jnp.sum(d3 * d3, -1) > 0.0)
    speed_safe = jnp.sqrt(jnp.sum(d1s * d1s, -1))
    heading = jnp.where(
        moving, jnp.arctan2(d1s[..., 1], d1s[..., 0]), jnp.arctan2(d3s[..., 1], d3s[..., 0])
    )
    cross = d1s[..., 0] * d2[..., 1] - d1s[..., 1] * d2[..., 0]
    curvature = jnp.where(moving, cross / speed_safe**3, 0.0)
    speed = jnp.where(moving, speed_safe, 0.0)
    steering = jnp.arctan(wheelbase * curvature)
    return speed, heading, curvature, steering, speed * curvature


def heading_from_rotation(rotation):
    """θ = atan2(R₂₁, R₁₁) of R_WB ``(..., 3, 3)``: ``(...)``."""
    return jnp.arctan2(rotation[..., 1, 0], rotation[..., 0, 0])


def rotation_from_heading(heading):
    """R_WB = Rz(θ) for headings ``(...)``: ``(..., 3, 3)``."""
    c, s = jnp.cos(heading), jnp.sin(heading)
    z, o = jnp.zeros_like(c), jnp.ones_like(c)
    return jnp.stack(
        [jnp.stack([c, -s, z], -1), jnp.stack([s, c, z], -1), jnp.stack([z, z, o], -1)], -2
    )


def rest_boundary(position, heading, sign, acceleration, jerk, boundary_order: int):
    """Flat derivatives 0..b ``(b+1, 2)`` of the car standing at ``position (2,)`` with
    heading θ: ``(p, 0, sign·a₀ h, j₀ h)`` (sign +1 leaving, -1 arriving; see the
    module doc), truncated to ``boundary_order`` b."""
    h = jnp.stack([jnp.cos(heading), jnp.sin(heading)])
    rows = [position, jnp.zeros_like(h), sign * acceleration * h, jerk * h]
    return jnp.stack(rows[: boundary_order + 1])
