"""Frame conventions between this project and autopilots (pure functions, batched
over leading dimensions), in one place. NumPy arrays in, NumPy arrays out (no JAX
call: a host thread that streams setpoints never waits on the device's work); JAX
arrays or tracers in, JAX arrays out (jittable).

This project plans in an ENU-like world W (x east, y north, z up; gravity −z) with an
FLU body B (x forward, y left, z up) and ``R = R_WB`` (docs/design.md §1). PX4,
ArduPilot and MAVLink (``LOCAL_POSITION_NED``, ``ATTITUDE_QUATERNION``,
``SET_POSITION_TARGET_LOCAL_NED``) use NED (x north, y east, z down) with an FRD body
(x forward, y right, z down). With the constant, symmetric, self-inverse matrices

    T_NE = [[0, 1, 0], [1, 0, 0], [0, 0, -1]]   (ENU → NED)
    T_FB = diag(1, -1, -1)                      (FLU → FRD)

a world vector maps as ``v_NED = T_NE v_ENU``, a body vector (angular velocity, body
force) as ``ω_FRD = T_FB ω_FLU``, an attitude as ``R_NED←FRD = T_NE R_ENU←FLU T_FB``,
and a heading ψ (from east, counter-clockwise) as ``ψ_NED = π/2 − ψ`` (from north,
clockwise), wrapped to [−π, π). Quaternions are Hamilton ``(w, x, y, z)``, the
rotation from body to world, MAVLink's order.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ..geometry.rotations import wrap_angle
from ..validation import as_float_array

__all__ = [
    "ENU_TO_NED",
    "FLU_TO_FRD",
    "attitude_from_ned_frd",
    "attitude_to_ned_frd",
    "enu_to_ned",
    "flu_to_frd",
    "frd_to_flu",
    "ned_to_enu",
    "quaternion_from_rotation",
    "rotation_from_quaternion",
    "yaw_from_ned",
    "yaw_to_ned",
]

ENU_TO_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
"""``T_NE``: ``v_NED = T_NE v_ENU`` (its own inverse)."""
FLU_TO_FRD = np.diag([1.0, -1.0, -1.0])
"""``T_FB``: ``v_FRD = T_FB v_FLU`` (its own inverse)."""


def _vectors(v, name):
    return as_float_array(v, name, (3,), batch=True)


def _xp(a):
    """The array module of a checked array: NumPy for a NumPy array, else JAX."""
    return np if isinstance(a, np.ndarray) else jnp


def enu_to_ned(v):
    """A world vector (position, velocity, acceleration) ENU → NED:
    ``(y, x, −z)``. ``(..., 3) -> (..., 3)``."""
    v = _vectors(v, "v")
    return _xp(v).stack([v[..., 1], v[..., 0], -v[..., 2]], -1)


def ned_to_enu(v):
    """A world vector NED → ENU (the same swap and sign: :func:`enu_to_ned` is its own
    inverse). ``(..., 3) -> (..., 3)``."""
    return enu_to_ned(v)


def flu_to_frd(v):
    """A body vector (angular velocity, body force) FLU → FRD: ``(x, −y, −z)``.
    ``(..., 3) -> (..., 3)``."""
    v = _vectors(v, "v")
    return _xp(v).stack([v[..., 0], -v[..., 1], -v[..., 2]], -1)


def frd_to_flu(v):
    """A body vector FRD → FLU (:func:`flu_to_frd` is its own inverse).
    ``(..., 3) -> (..., 3)``."""
    return flu_to_frd(v)


def attitude_to_ned_frd(rotation):
    """``R_ENU←FLU`` (this project's ``R_WB``) → ``R_NED←FRD = T_NE R T_FB``.
    ``(..., 3, 3) -> (..., 3, 3)``."""
    r = as_float_array(rotation, "rotation", (3, 3), batch=True)
    xp = _xp(r)
    return xp.asarray(ENU_TO_NED, r.dtype) @ r @ xp.asarray(FLU_TO_FRD, r.dtype)


def attitude_from_ned_frd(rotation):
    """``R_NED←FRD`` → ``R_ENU←FLU`` (the same products: both matrices are their own
    inverses). ``(..., 3, 3) -> (..., 3, 3)``."""
    return attitude_to_ned_frd(rotation)


def yaw_to_ned(yaw):
    """A heading from east, counter-clockwise (this project's γ) → from north,
    clockwise (NED's yaw): ``π/2 − ψ``, wrapped to [−π, π). ``(...) -> (...)``."""
    yaw = as_float_array(yaw, "yaw", (), batch=True)
    if isinstance(yaw, np.ndarray):  # wrap_angle's (a + π) mod 2π − π on the host
        return (np.pi / 2 - yaw + np.pi) % (2 * np.pi) - np.pi
    return wrap_angle(jnp.pi / 2 - yaw)


def yaw_from_ned(yaw):
    """NED's yaw → this project's heading (``π/2 − ψ`` again, wrapped).
    ``(...) -> (...)``."""
    return yaw_to_ned(yaw)


def quaternion_from_rotation(rotation):
    """The unit quaternion ``(w, x, y, z)`` of a rotation matrix (Shepperd's method:
    the largest of ``1 + tr R``, ``1 + 2R_ii − tr R`` picks the stable branch),
    ``w ≥ 0``. ``(..., 3, 3) -> (..., 4)``."""
    r = as_float_array(rotation, "rotation", (3, 3), batch=True)
    xp = _xp(r)
    tr = r[..., 0, 0] + r[..., 1, 1] + r[..., 2, 2]
    cands = xp.stack(
        [
            xp.stack(
                [1 + tr, r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0],
                 r[..., 1, 0] - r[..., 0, 1]], -1),
            xp.stack(
                [r[..., 2, 1] - r[..., 1, 2], 1 + 2 * r[..., 0, 0] - tr,
                 r[..., 0, 1] + r[..., 1, 0], r[..., 0, 2] + r[..., 2, 0]], -1),
            xp.stack(
                [r[..., 0, 2] - r[..., 2, 0], r[..., 0, 1] + r[..., 1, 0],
                 1 + 2 * r[..., 1, 1] - tr, r[..., 1, 2] + r[..., 2, 1]], -1),
            xp.stack(
                [r[..., 1, 0] - r[..., 0, 1], r[..., 0, 2] + r[..., 2, 0],
                 r[..., 1, 2] + r[..., 2, 1], 1 + 2 * r[..., 2, 2] - tr], -1),
        ],
        -2,
    )  # fmt: skip
    diag = xp.stack(
        [1 + tr, 1 + 2 * r[..., 0, 0] - tr, 1 + 2 * r[..., 1, 1] - tr, 1 + 2 * r[..., 2, 2] - tr],
        -1,
    )
    best = xp.argmax(diag, -1)
    q = xp.take_along_axis(cands, best[..., None, None], -2)[..., 0, :]
    q = q / xp.linalg.norm(q, axis=-1, keepdims=True)
    return xp.where(q[..., :1] < 0, -q, q)


def rotation_from_quaternion(quaternion):
    """The rotation matrix of a quaternion ``(w, x, y, z)`` (normalized first).
    ``(..., 4) -> (..., 3, 3)``.

    Raises:
      ValueError: a zero quaternion (it is no rotation), or a shape other than
        ``(..., 4)``.
    """
    q = as_float_array(quaternion, "quaternion", (4,), batch=True)
    if isinstance(q, np.ndarray) and np.any(np.linalg.norm(q, axis=-1) < 1e-12):
        raise ValueError("quaternion: a zero quaternion is no rotation")
    xp = _xp(q)
    q = q / xp.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = (q[..., i] for i in range(4))
    return xp.stack(
        [
            xp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            xp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            xp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )
