"""Goal pose from a goal image (paper §II-A): features → depth → constrained PnP."""

from __future__ import annotations

import dataclasses
import enum

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry.camera import Camera, body_to_camera_rotation
from ..validation import check_int, check_positive
from .features import ImageFeatures, backproject_depth, match_features, to_gray_uint8
from .pnp import MIN_POINTS, PnPStatus, gravity_from_body, solve_pnp_4dof

__all__ = [
    "GoalPose",
    "GoalPoseStatus",
    "estimate_goal_pose",
    "gravity_camera_rotation",
    "host_rotations",
]


class GoalPoseStatus(enum.IntEnum):
    """Why :func:`estimate_goal_pose` did or did not produce a pose."""

    OK = 0
    NO_FEATURES = 1  # no keypoints in one of the images (e.g. blank)
    NO_MATCHES = 2  # keypoints, but none passed the ratio test
    TOO_FEW_CORRESPONDENCES = 3  # fewer than 2 matches with valid depth
    TOO_FEW_INLIERS = 4  # RANSAC consensus below min_inliers
    NONFINITE = 5  # the solve produced NaN/inf


@dataclasses.dataclass(frozen=True)
class GoalPose:
    """Result of :func:`estimate_goal_pose` (NumPy arrays; NaN pose unless ``ok``).

    Frames: G is the current body's gravity-aligned frame (origin at the current
    body, z up, x along the current heading): the planning frame of
    :func:`ovs_jax.optimize_trajectory` with start state position 0 and rotation
    ``R_GB = Ry(pitch) Rx(roll)``.

    Attributes:
      status: :class:`GoalPoseStatus`.
      position: ``(3,)`` goal body position in G [m].
      yaw: goal heading relative to the current heading [rad].
      T_cam_goal: ``(4, 4)`` pose of the goal camera in the current camera's optical
        frame, ``X_cur = T_cam_goal @ X_goal``.
      points_world: ``(K, 3)`` inlier 3D points in G (for ``optimize_trajectory``).
      goal_pixels: ``(K, 2)`` their pixels in the goal image.
      pixels: ``(K, 2)`` their pixels in the current image.
      num_matches: matches after the ratio test.
      num_valid_depth: matches with a valid depth.
      num_inliers: K.
      reprojection_rmse: RMS goal-image reprojection error of the inliers [px].
    """

    status: GoalPoseStatus
    position: np.ndarray
    yaw: float
    T_cam_goal: np.ndarray
    points_world: np.ndarray
    goal_pixels: np.ndarray
    pixels: np.ndarray
    num_matches: int
    num_valid_depth: int
    num_inliers: int
    reprojection_rmse: float

    @property
    def ok(self) -> bool:
        """``status == OK``."""
        return self.status == GoalPoseStatus.OK

    @classmethod
    def failure(cls, status, num_matches: int = 0, num_valid_depth: int = 0) -> GoalPose:
        """No pose: ``status`` (not OK), NaN position, yaw and ``T_cam_goal``, no inliers."""
        return cls(
            GoalPoseStatus(status),
            np.full(3, np.nan),
            float("nan"),
            np.full((4, 4), np.nan),
            np.zeros((0, 3)),
            np.zeros((0, 2)),
            np.zeros((0, 2)),
            num_matches,
            num_valid_depth,
            0,
            float("nan"),
        )


_gravity_from_body = jax.jit(gravity_from_body)
_body_to_camera = jax.jit(body_to_camera_rotation)


def host_rotations(roll, pitch, camera: Camera):
    """``(R_GB, R_BC)``, host ``(3, 3)`` arrays: the body attitude without its heading,
    ``Ry(pitch) Rx(roll)`` (:func:`~ovs_jax.perception.pnp.gravity_from_body`), and the
    camera mount ``R_BC`` (:func:`~ovs_jax.geometry.camera.body_to_camera_rotation`),
    each one compiled call (the same XLA kernels, so the same bits, as the eager
    functions, without their dozen op-by-op dispatches per call)."""
    return np.asarray(_gravity_from_body(roll, pitch)), np.asarray(_body_to_camera(camera.pitch))


def gravity_camera_rotation(roll, pitch, camera: Camera) -> np.ndarray:
    """``R_GC = R_GB R_BC`` ``(3, 3)`` host array (:func:`host_rotations`; the product
    as the eager ``@`` of JAX arrays computes it, so the bits of the goal pose's
    points stay those of earlier releases)."""
    r_gb, r_bc = host_rotations(roll, pitch, camera)
    return np.asarray(jnp.matmul(r_gb, r_bc))


def estimate_goal_pose(
    image,
    depth,
    goal_image,
    camera: Camera,
    *,
    roll: float = 0.0,
    pitch: float = 0.0,
    detector: str = "sift",
    ratio: float = 0.85,
    max_features: int | None = None,
    threshold: float = 10.0,
    iterations: int = 200,
    min_inliers: int = 8,
    seed: int = 0,
    pixel_noise: float = 0.0,
) -> GoalPose:
    """Estimate the upright goal pose from the current image + depth and a goal image.

    Steps (paper §II-A): keypoints and ratio-test matches
    (:func:`ovs_jax.perception.match_features`), back-projection of the current keypoints with
    the depth map (invalid depths skipped), then the 4-DoF PnP with RANSAC and
    Gauss–Newton (:func:`ovs_jax.perception.solve_pnp_4dof`).

    Args:
      image: current image, ``(height, width)`` gray or ``(height, width, 3)`` BGR.
      depth: ``(height, width)`` metric depth along the optical axis [m].
      goal_image: goal image, same size, or its :class:`~ovs_jax.perception.ImageFeatures`
        from :func:`ovs_jax.perception.describe_image` (a fixed goal described once).
      camera: :class:`Camera` of both images.
      roll: current body roll (IMU) [rad].
      pitch: current body pitch (IMU) [rad].
      detector: ``"sift"`` or ``"orb"`` (:func:`ovs_jax.perception.match_features`).
      ratio: Lowe's ratio-test threshold (the authors' 0.85).
      max_features: keypoints kept per image (None: all).
      threshold: RANSAC inlier threshold [px].
      iterations: RANSAC samples.
      min_inliers: consensus needed for status OK (docs/design.md §6 failure rule: 8;
        at least 3).
      seed: RANSAC seed (and of the pixel noise).
      pixel_noise: σ [px] of Gaussian noise added to the matched current-image pixels
        before back-projection and PnP (a study of detector noise; default 0).

    Returns:
      :class:`GoalPose` whose ``status`` says why when there is no pose.

    Raises:
      TypeError / ValueError: an image or depth map of the wrong type or size.
    """
    if not isinstance(camera, Camera):
        raise TypeError(f"camera must be an ovs_jax.Camera, got {type(camera).__name__}")
    min_inliers = check_int(min_inliers, "min_inliers", minimum=MIN_POINTS)
    check_positive(pixel_noise, "pixel_noise", allow_zero=True)
    expect = (camera.height, camera.width)
    for name, img in (("image", image), ("goal_image", goal_image)):
        shape = img.shape if isinstance(img, ImageFeatures) else to_gray_uint8(img, name).shape
        if tuple(shape) != expect:
            raise ValueError(
                f"{name} has size {tuple(shape)[::-1]} (W, H) but the camera is {expect[::-1]}"
            )
    depth = np.asarray(depth)
    if depth.shape != expect:
        raise ValueError(f"depth must have shape {expect}, got {depth.shape}")
    matches = match_features(
        image, goal_image, detector=detector, ratio=ratio, max_features=max_features
    )
    if matches.num_keypoints == 0 or matches.num_goal_keypoints == 0:
        return GoalPose.failure(GoalPoseStatus.NO_FEATURES)
    m = len(matches.pixels)
    if m == 0:
        return GoalPose.failure(GoalPoseStatus.NO_MATCHES)
    measured = matches.pixels
    if pixel_noise > 0:
        rng = np.random.default_rng([int(seed), 0x5EED])
        measured = measured + pixel_noise * rng.standard_normal(measured.shape)
    pts_c, valid = backproject_depth(camera, measured, depth)
    nv = int(valid.sum())
    if nv < MIN_POINTS:
        return GoalPose.failure(GoalPoseStatus.TOO_FEW_CORRESPONDENCES, m, nv)
    pts_c, pix, gpix = pts_c[valid], measured[valid], matches.goal_pixels[valid]
    res = solve_pnp_4dof(
        pts_c,
        gpix,
        camera,
        roll=roll,
        pitch=pitch,
        threshold=threshold,
        iterations=iterations,
        min_inliers=min_inliers,  # static: one program whatever nv (nv < it: TOO_FEW_INLIERS)
        seed=seed,
    )
    status = int(res.status)
    inl = np.asarray(res.inliers)
    k = int(inl.sum())
    if status == PnPStatus.NONFINITE:
        return GoalPose.failure(GoalPoseStatus.NONFINITE, m, nv)
    if status != PnPStatus.OK or k < min_inliers:
        out = GoalPose.failure(GoalPoseStatus.TOO_FEW_INLIERS, m, nv)
        return dataclasses.replace(out, num_inliers=k)
    r_g_c = gravity_camera_rotation(roll, pitch, camera)
    pts_g = pts_c[inl] @ r_g_c.T
    return GoalPose(
        GoalPoseStatus.OK,
        np.asarray(res.position),
        float(res.yaw),
        np.asarray(res.T_cam_goal),
        pts_g,
        gpix[inl],
        pix[inl],
        m,
        nv,
        k,
        float(res.rmse),
    )
