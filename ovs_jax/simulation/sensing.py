"""What the controller measures in ideal fidelity, with the errors real cameras have.

The goal-image landmarks (world points ``P_i``, goal pixels ``p*_i``) are seen by the
*true* camera ``K`` from the true pose (p, R_WB): pixels ``u_i = π_K(P_i; p, R)`` and
depths ``Z_i`` along the optical axis. The controller measures, for the landmarks in
view,

    ũ_i = u_i + σ_px n_i,                 n_i ~ N(0, I₂)    (pixel noise)
    Z̃_i = Z_i (1 + σ_Z m_i),              m_i ~ N(0, 1)     (relative depth noise)

and knows its camera as ``K̂``: ``f̂ = (1 + δ_f) f`` (both focal lengths) and
``ĉ = c + δ_c (1, 1)`` (the principal point moved diagonally). It back-projects with
``K̂``, ``P̃_C = Z̃ K̂⁻¹ (ũ, 1)``, moves the points into the current gravity-aligned
frame G with the IMU's roll and pitch (exact), ``P̃_G = R_GB R_BC P̃_C``, estimates the
upright goal pose (t, ψ) in G by Gauss–Newton on the goal-image reprojection error of
``P̃_G`` through ``K̂`` (:func:`ovs_jax.perception.pnp.gauss_newton_4dof`, from the true pose:
the correspondences are inliers, so RANSAC has nothing to do), and plans with ``K̂``
(the image term projects with the camera it believes in). Failure and the reported
ground-truth image error use the true camera and the true landmarks. With no errors
this is exactly the ideal loop's ground truth (to rounding).
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry.camera import Camera, pixels_to_camera
from ..geometry.rotations import yaw_rotation
from ..perception.pnp import gauss_newton_4dof
from ..planning.problem import Features
from ..validation import is_host_value, register_checked_dataclass
from ..vehicles.state import HoverGoal
from .mpc import Sensed, landmark_view

__all__ = [
    "Measurement",
    "SensorErrors",
    "image_error",
    "measure_landmarks",
    "measured_pixels",
    "planner_camera",
]

POSE_ITERATIONS = 5
"""Gauss–Newton iterations of the goal-pose estimate at every re-plan."""


@register_checked_dataclass
@dataclasses.dataclass(frozen=True)
class SensorErrors:
    """The measurement errors of a closed-loop trial (every field a pytree leaf, so a
    batch of trials may carry one value each).

    Attributes:
      pixel_noise: σ_px of the measured feature pixels [px] (≥ 0).
      depth_noise: σ_Z, relative depth noise (0.05 is 5 %) (≥ 0).
      focal_error: δ_f, relative error of the believed focal lengths (> -1: the
        believed ``f̂ = (1 + δ_f) f`` must stay positive).
      principal_error: δ_c, error of the believed principal point [px], added to cx
        and cy.

    Raises:
      ValueError: a negative or non-finite noise, or a focal error ≤ -1 (f̂ ≤ 0).
    """

    pixel_noise: float | jax.Array = 0.0
    depth_noise: float | jax.Array = 0.0
    focal_error: float | jax.Array = 0.0
    principal_error: float | jax.Array = 0.0

    def __post_init__(self):
        for name in ("pixel_noise", "depth_noise", "focal_error", "principal_error"):
            value = getattr(self, name)
            if not is_host_value(value):
                return
            if np.ndim(value) != 0 or not math.isfinite(float(value)):
                raise ValueError(f"SensorErrors.{name} must be a finite number, got {value!r}")
        for name in ("pixel_noise", "depth_noise"):
            if float(getattr(self, name)) < 0:
                raise ValueError(
                    f"SensorErrors.{name} must be >= 0, got {float(getattr(self, name))}"
                )
        if float(self.focal_error) <= -1.0:
            raise ValueError(
                f"SensorErrors.focal_error = {float(self.focal_error)} makes the believed "
                "focal length (1 + focal_error) f <= 0: the camera would be invalid"
            )

    def as_dict(self) -> dict:
        """The four values as host floats (for ``results.json``)."""
        return {f.name: float(getattr(self, f.name)) for f in dataclasses.fields(self)}


def planner_camera(camera: Camera, errors: SensorErrors) -> Camera:
    """The camera the controller believes in: ``f̂ = (1 + δ_f) f``, ``ĉ = c + δ_c``
    (jittable; ``width``, ``height`` and the mount pitch unchanged)."""
    scale = 1.0 + errors.focal_error
    return camera.replace(
        fx=camera.fx * scale,
        fy=camera.fy * scale,
        cx=camera.cx + errors.principal_error,
        cy=camera.cy + errors.principal_error,
    )


class Measurement(NamedTuple):
    """One re-plan's measurement (see :func:`measure_landmarks`)."""

    truth: Sensed  # the true view: in-view mask, count, ground-truth image error
    features: Features  # (M,) the measured points moved into W, goal pixels, mask
    goal: HoverGoal  # the estimated goal pose in W
    pixels: jax.Array  # (M, 2) the measured pixels ũ
    depth: jax.Array  # (M,) the measured depths Z̃


def measured_pixels(
    camera: Camera, errors: SensorErrors, points, goal_pixels, position, rotation, key
):
    """The true view of the landmarks (:func:`~ovs_jax.simulation.mpc.landmark_view`)
    and their measured pixels ``ũ_i = u_i + σ_px n_i`` ``(M, 2)`` (the principal point
    for those out of view), the noise drawn from the first half of ``split(key)``
    (:func:`measure_landmarks` draws the depth noise from the second). Pure, jittable."""
    truth = landmark_view(camera, points, goal_pixels, position, rotation)
    k_pix, _ = jax.random.split(key)
    pix = jnp.where(truth.visible[:, None], jnp.nan_to_num(truth.pixels), camera.cx)
    pix = pix + errors.pixel_noise * jax.random.normal(k_pix, pix.shape, points.dtype)
    return truth, pix


def image_error(pixels, goal_pixels, mask, empty=jnp.nan):
    """The image error ``mean_{i: mask_i} |u_i - p*_i|`` of pixels ``(M, 2)`` against
    their goal pixels ``(M, 2)`` over the ``(M,)`` mask: ``()``, ``empty`` (default
    NaN) when the mask is empty. Pure, jittable and differentiable: the pixels outside
    the mask (NaN behind the camera) are replaced before the norm, so that they give
    no NaN to the gradient."""
    count = jnp.sum(mask)
    gap = jnp.where(mask[:, None], jnp.nan_to_num(pixels) - goal_pixels, 1.0)
    dist = jnp.where(mask, jnp.sqrt(jnp.sum(gap * gap, -1)), 0.0)
    return jnp.where(count > 0, jnp.sum(dist) / jnp.maximum(count, 1), empty)


def measure_landmarks(
    camera: Camera,
    errors: SensorErrors,
    points,
    goal_pixels,
    true_goal: HoverGoal,
    position,
    rotation,
    key,
) -> Measurement:
    """Measure the landmarks from the true pose (module doc): noisy pixels and depths,
    back-projected with the believed camera, moved into the world with the true
    position and heading (as the rendered loop does), and the goal pose estimated from
    them. ``points (M, 3)``, ``goal_pixels (M, 2)``, ``position (3,)``,
    ``rotation (3, 3)``, ``key`` a PRNG key. Pure and jittable."""
    truth, pix = measured_pixels(camera, errors, points, goal_pixels, position, rotation, key)
    dtype = points.dtype
    _, k_depth = jax.random.split(key)
    r_wc = rotation @ camera.body_to_camera
    depth = (points - position) @ r_wc[:, 2]
    visible = truth.visible
    depth = jnp.where(visible, depth, 1.0)
    depth = depth * (1.0 + errors.depth_noise * jax.random.normal(k_depth, depth.shape, dtype))
    believed = planner_camera(camera, errors)
    points_c = pixels_to_camera(believed, pix, depth)
    yaw = jnp.arctan2(rotation[1, 0], rotation[0, 0])
    r_wg = yaw_rotation(yaw)
    r_gc = r_wg.T @ r_wc
    points_g = points_c @ r_gc.T
    start = jnp.concatenate([r_wg.T @ (true_goal.position - position), (true_goal.yaw - yaw)[None]])
    pose, _ = gauss_newton_4dof(
        start,
        jnp.zeros(points.shape[0], dtype),  # (the errors at the start are not needed)
        visible,
        points_g,
        goal_pixels,
        believed,
        camera.body_to_camera,
        POSE_ITERATIONS,
        unroll=False,  # one copy of the step in the trial program (same arithmetic)
    )
    goal = HoverGoal(position + r_wg @ pose[:3], yaw + pose[3])
    world = position + points_g @ r_wg.T
    features = Features(world, goal_pixels, visible.astype(dtype))
    return Measurement(truth, features, goal, pix, depth)
