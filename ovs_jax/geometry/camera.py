"""Pinhole camera rigidly mounted on the vehicle body (docs/design.md §1).

Frames: world W (z up), body B (x forward, y left, z up), camera C (OpenCV
optical: x right, y down, z forward). The camera sits at the body origin with

    R_BC(θ) = Ry(θ) @ [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]

where θ is the mount pitch (0 = looking forward, +π/2 = looking down). A world
point P seen from body pose (p, R_WB):

    P_C = R_BCᵀ R_WBᵀ (P - p),   u = fx X/Z + cx,   v = fy Y/Z + cy.

Pixel (u, v) = (column, row), pixel centres at integer coordinates as in OpenCV,
so the image covers u ∈ [-0.5, width - 0.5), v ∈ [-0.5, height - 0.5).
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..validation import (
    as_float_array,
    check_image_size,
    check_int,
    check_positive,
    check_rotation,
    is_host_value,
    register_checked_dataclass,
)
from .rotations import pitch_rotation

__all__ = [
    "DEFAULT_NEAR",
    "FRONT_CAMERA_ROTATION",
    "Camera",
    "Projection",
    "back_project",
    "body_to_camera_rotation",
    "camera_to_pixels",
    "in_view",
    "pixels_to_camera",
    "project_points",
    "project_points_smooth",
    "smooth_depth",
    "world_to_camera",
]

FRONT_CAMERA_ROTATION = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
"""``R_BC`` of a front-facing camera (columns = camera axes in the body frame)."""

DEFAULT_NEAR = 0.05
"""Default near-plane depth [m]: points with ``Z ≤ near`` count as not visible."""


@register_checked_dataclass
@dataclasses.dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics plus the mount pitch of a body-fixed camera.

    Fields ``fx, fy, cx, cy`` [px] and ``pitch`` [rad] are pytree leaves (they
    can be traced and differentiated); ``width`` and ``height`` [px] are static.
    Build one directly, with :meth:`from_matrix` (3×3 K) or :meth:`from_fov`.

    Raises ``ValueError`` for fx, fy ≤ 0, non-finite values, or a size outside
    ``1..MAX_IMAGE_SIDE`` (16384) px per side / above ``MAX_IMAGE_PIXELS`` (2²⁶) in all
    (:mod:`ovs_jax.validation`).
    """

    fx: float | jax.Array
    fy: float | jax.Array
    cx: float | jax.Array
    cy: float | jax.Array
    width: int = dataclasses.field(metadata=dict(static=True))
    height: int = dataclasses.field(metadata=dict(static=True))
    pitch: float | jax.Array = 0.0

    def __post_init__(self):
        # Skip checks for tracers / placeholder leaves created by JAX internals.
        leaves = (self.fx, self.fy, self.cx, self.cy, self.pitch)
        if not all(is_host_value(v) for v in leaves):
            return
        check_int(self.width, "Camera.width", minimum=1)
        check_int(self.height, "Camera.height", minimum=1)
        check_image_size(self.width, self.height, "the camera")
        check_positive(self.fx, "Camera.fx")
        check_positive(self.fy, "Camera.fy")
        for name in ("cx", "cy", "pitch"):
            if not np.all(np.isfinite(np.asarray(getattr(self, name)))):
                raise ValueError(f"Camera.{name} must be finite, got {getattr(self, name)}")

    @classmethod
    def from_matrix(cls, K, width: int, height: int, pitch: float = 0.0) -> Camera:
        """Camera from a 3×3 intrinsic matrix ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]``.

        Skew ``s`` must be zero.
        """
        K = np.asarray(as_float_array(K, "K", (3, 3)))
        if abs(K[0, 1]) > 1e-12 or np.any(np.abs(K[2] - [0, 0, 1]) > 1e-12) or abs(K[1, 0]) > 0:
            raise ValueError(f"K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}")
        return cls(
            float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), width, height, pitch
        )

    @classmethod
    def from_fov(cls, horizontal_fov: float, width: int, height: int, pitch: float = 0.0) -> Camera:
        """Square-pixel camera with the given horizontal field of view [rad],
        ``fx = fy = (width/2) / tan(fov/2)``, principal point at the image centre
        ``((width-1)/2, (height-1)/2)``."""
        if not (0.0 < horizontal_fov < math.pi):
            raise ValueError(f"horizontal_fov must be in (0, π) rad, got {horizontal_fov}")
        f = 0.5 * width / math.tan(0.5 * horizontal_fov)
        return cls(f, f, (width - 1) / 2.0, (height - 1) / 2.0, width, height, pitch)

    @classmethod
    def default(cls) -> Camera:
        """The default scenario's camera (docs/design.md §6): 640×480, 60° horizontal FOV,
        ``fx = fy ≈ 554.3`` px, front-facing."""
        return cls.from_fov(math.radians(60.0), 640, 480)

    @property
    def K(self) -> jax.Array:
        """3×3 intrinsic matrix."""
        z = jnp.zeros_like(jnp.asarray(self.fx))
        return jnp.array([[self.fx, z, self.cx], [z, self.fy, self.cy], [z, z, z + 1.0]])

    @property
    def fov_x(self):
        """Horizontal field of view [rad], ``2 atan(width / (2 fx))``."""
        return 2.0 * jnp.arctan(0.5 * self.width / self.fx)

    @property
    def fov_y(self):
        """Vertical field of view [rad], ``2 atan(height / (2 fy))``."""
        return 2.0 * jnp.arctan(0.5 * self.height / self.fy)

    @property
    def body_to_camera(self) -> jax.Array:
        """``R_BC`` (3, 3): columns are the camera axes expressed in the body frame."""
        return body_to_camera_rotation(self.pitch)

    def replace(self, **changes) -> Camera:
        """Copy with some fields changed."""
        return dataclasses.replace(self, **changes)


def body_to_camera_rotation(pitch=0.0) -> jax.Array:
    """``R_BC(θ) = Ry(θ) R_BC(0)``; θ = 0 front-facing, θ = +π/2 looking down.  ``() -> (3, 3)``."""
    r_y = pitch_rotation(pitch)
    return r_y @ jnp.asarray(FRONT_CAMERA_ROTATION, r_y.dtype)


class Projection(NamedTuple):
    """Result of :func:`project_points`.

    Attributes:
      pixels: ``(..., M, 2)`` pixel coordinates (u, v). **NaN where ``in_front``
        is False**: a point behind the camera has no image.
      depth: ``(..., M)`` depth Z along the optical axis [m] (negative behind).
      in_front: ``(..., M)`` bool, ``depth > near``.
    """

    pixels: jax.Array
    depth: jax.Array
    in_front: jax.Array


def world_to_camera(points_world, position, rotation, camera: Camera):
    """Points in the camera frame, ``P_C = R_BCᵀ R_WBᵀ (P - p)``.

    Args:
      points_world: ``(..., M, 3)`` world points.
      position: ``(..., 3)`` body position p in W.
      rotation: ``(..., 3, 3)`` body attitude R_WB.
      camera: the :class:`Camera` (its mount pitch is used).

    Returns:
      ``(..., M, 3)`` points in the optical frame. Leading dims broadcast.
    """
    r_wc = rotation @ camera.body_to_camera
    d = points_world - position[..., None, :]
    return jnp.einsum("...ji,...mj->...mi", r_wc, d)


def camera_to_pixels(points_camera, camera: Camera):
    """Raw pinhole projection ``(fx X/Z + cx, fy Y/Z + cy)`` of ``(..., 3)`` points
    with Z > 0 (no guard; see :func:`project_points`)."""
    x, y, z = points_camera[..., 0], points_camera[..., 1], points_camera[..., 2]
    return jnp.stack([camera.fx * x / z + camera.cx, camera.fy * y / z + camera.cy], -1)


def project_points(
    camera: Camera, points_world, position, rotation, *, near: float = DEFAULT_NEAR
) -> Projection:
    """Project world points into the camera of a body pose.

    Args:
      camera: :class:`Camera`.
      points_world: ``(M, 3)`` or ``(..., M, 3)`` world points.
      position: ``(3,)`` or ``(..., 3)`` body positions.
      rotation: ``(3, 3)`` or ``(..., 3, 3)`` body attitudes R_WB.
      near: near-plane depth [m].

    Returns:
      :class:`Projection` with pixels ``(..., M, 2)`` (NaN behind the camera),
      depth and in-front mask ``(..., M)``.
    """
    points_world = as_float_array(points_world, "points_world", (None, 3), batch=True)
    position = as_float_array(position, "position", (3,), batch=True)
    rotation = as_float_array(rotation, "rotation", (3, 3), batch=True)
    check_rotation(rotation, "rotation")
    pc = world_to_camera(points_world, position, rotation, camera)
    z = pc[..., 2]
    in_front = z > near
    z_safe = jnp.where(in_front, z, 1.0)
    pix = camera_to_pixels(pc.at[..., 2].set(z_safe), camera)
    pix = jnp.where(in_front[..., None], pix, jnp.nan)
    return Projection(pix, z, in_front)


def smooth_depth(z, near: float = DEFAULT_NEAR, softness: float = 0.05):
    """Smooth lower bound on depth used inside cost functions.

    ``z_eff = near + s · softplus((z - near) / s)`` with s = ``softness``: equals z
    to within ``s·e^{-(z-near)/s}`` for z ≫ near, decreases monotonically to
    ``near`` as z → -∞, and is C^∞. Dividing by it never produces inf/NaN, so a
    point behind the camera yields a large but finite pixel error with a
    gradient that pushes it back in front.
    """
    return near + softness * jax.nn.softplus((z - near) / softness)


def project_points_smooth(
    camera: Camera, points_world, position, rotation, near: float = DEFAULT_NEAR
):
    """Guarded projection for costs: :func:`camera_to_pixels` with depth replaced by
    :func:`smooth_depth`. ``(..., M, 3) -> (..., M, 2)``; always finite."""
    pc = world_to_camera(points_world, position, rotation, camera)
    return camera_to_pixels(pc.at[..., 2].set(smooth_depth(pc[..., 2], near)), camera)


def in_view(camera: Camera, pixels, depth, *, margin: float = 0.0, near: float = DEFAULT_NEAR):
    """True where a projected point is inside the image and in front of the camera.

    ``depth > near`` and ``-0.5 + margin ≤ u < width - 0.5 - margin`` and likewise
    for v with ``height``. NaN pixels are never in view.  ``(..., 2), (...) -> (...)``.
    """
    u, v = pixels[..., 0], pixels[..., 1]
    return (
        (depth > near)
        & (u >= -0.5 + margin)
        & (u < camera.width - 0.5 - margin)
        & (v >= -0.5 + margin)
        & (v < camera.height - 0.5 - margin)
    )


def pixels_to_camera(camera: Camera, pixels, depth):
    """Back-project pixels with metric depth (along the optical axis) into the
    camera frame: ``X = (u - cx) Z / fx``, ``Y = (v - cy) Z / fy``.
    ``(..., 2), (...) -> (..., 3)``."""
    u, v = pixels[..., 0], pixels[..., 1]
    return jnp.stack(
        [(u - camera.cx) * depth / camera.fx, (v - camera.cy) * depth / camera.fy, depth], -1
    )


def back_project(camera: Camera, pixels, depth, position, rotation):
    """Back-project pixels with depth into world points,
    ``P = p + R_WB R_BC P_C``.

    Args:
      camera: :class:`Camera`.
      pixels: ``(..., M, 2)`` pixel coordinates.
      depth: ``(..., M)`` depth along the optical axis [m], > 0.
      position: ``(..., 3)``; rotation: ``(..., 3, 3)`` body pose.

    Returns:
      ``(..., M, 3)`` world points.
    """
    pixels = as_float_array(pixels, "pixels", (None, 2), batch=True)
    depth = as_float_array(depth, "depth", (None,), batch=True)
    position = as_float_array(position, "position", (3,), batch=True)
    rotation = as_float_array(rotation, "rotation", (3, 3), batch=True)
    check_rotation(rotation, "rotation")
    if depth.shape[-1] != pixels.shape[-2]:
        raise ValueError(
            f"depth must have one value per pixel: depth {depth.shape} vs pixels {pixels.shape}"
        )
    check_positive(depth, "depth")
    pc = pixels_to_camera(camera, pixels, depth)
    r_wc = rotation @ camera.body_to_camera
    return jnp.einsum("...ij,...mj->...mi", r_wc, pc) + position[..., None, :]
