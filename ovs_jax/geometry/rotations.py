"""Small SO(3) helpers (pure JAX, batched over leading dimensions)."""

from __future__ import annotations

import jax.numpy as jnp

__all__ = [
    "hat",
    "orthonormalize",
    "pitch_rotation",
    "roll_rotation",
    "rotation_error",
    "rotation_from_rpy",
    "vee",
    "wrap_angle",
    "yaw_rotation",
]


def hat(w):
    """Skew matrix ``ŵ`` with ``ŵ x = w × x``.  ``(..., 3) -> (..., 3, 3)``."""
    w = jnp.asarray(w)
    z = jnp.zeros_like(w[..., 0])
    return jnp.stack(
        [
            jnp.stack([z, -w[..., 2], w[..., 1]], -1),
            jnp.stack([w[..., 2], z, -w[..., 0]], -1),
            jnp.stack([-w[..., 1], w[..., 0], z], -1),
        ],
        -2,
    )


def vee(m):
    """Inverse of :func:`hat` on the skew part: ``(..., 3, 3) -> (..., 3)``.

    Uses ``(M - Mᵀ)/2`` so a slightly non-skew input is projected first.
    """
    m = jnp.asarray(m)
    return 0.5 * jnp.stack(
        [m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]],
        -1,
    )


def yaw_rotation(yaw):
    """Rotation about world z by ``yaw``: ``Rz(γ)``.  ``(...,) -> (..., 3, 3)``."""
    yaw = jnp.asarray(yaw)
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    z, o = jnp.zeros_like(c), jnp.ones_like(c)
    return jnp.stack(
        [jnp.stack([c, -s, z], -1), jnp.stack([s, c, z], -1), jnp.stack([z, z, o], -1)], -2
    )


def pitch_rotation(pitch):
    """Rotation about y by ``pitch``: ``Ry(θ)`` maps x to ``(cos θ, 0, -sin θ)``."""
    pitch = jnp.asarray(pitch)
    c, s = jnp.cos(pitch), jnp.sin(pitch)
    z, o = jnp.zeros_like(c), jnp.ones_like(c)
    return jnp.stack(
        [jnp.stack([c, z, s], -1), jnp.stack([z, o, z], -1), jnp.stack([-s, z, c], -1)], -2
    )


def roll_rotation(roll):
    """Rotation about x by ``roll``: ``Rx(φ)``."""
    roll = jnp.asarray(roll)
    c, s = jnp.cos(roll), jnp.sin(roll)
    z, o = jnp.zeros_like(c), jnp.ones_like(c)
    return jnp.stack(
        [jnp.stack([o, z, z], -1), jnp.stack([z, c, -s], -1), jnp.stack([z, s, c], -1)], -2
    )


def rotation_from_rpy(roll, pitch, yaw):
    """Z-Y-X Euler angles: ``R = Rz(yaw) Ry(pitch) Rx(roll)``."""
    return yaw_rotation(yaw) @ pitch_rotation(pitch) @ roll_rotation(roll)


def orthonormalize(r):
    """Project a near-rotation back onto SO(3) with one Newton step of the polar
    decomposition, ``R ← (R + R⁻ᵀ)/2``.  Quadratically convergent: one step
    removes the O(ε) drift of an RK4 step to O(ε²).  ``(..., 3, 3)``."""
    return 0.5 * (r + jnp.swapaxes(jnp.linalg.inv(r), -1, -2))


def rotation_error(r, r_goal):
    """Smooth attitude error ``vee(R_gᵀR - RᵀR_g)/2`` (≈ axis·sin(angle), zero at R = R_g)."""
    e = jnp.swapaxes(r_goal, -1, -2) @ r
    return vee(e)


def wrap_angle(a):
    """Angle ``a`` wrapped into ``[-π, π)``: ``(a + π) mod 2π - π``. Shape-preserving."""
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi
