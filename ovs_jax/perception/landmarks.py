"""Goal-image landmarks: keypoints of the goal view with known 3D positions (for the
ground-truth image error and the ideal-fidelity features)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..geometry.camera import Camera
from ..geometry.rotations import yaw_rotation
from ..validation import check_int
from ..vehicles.state import HoverGoal
from .features import backproject_depth, make_detector, to_gray_uint8

__all__ = ["Landmarks", "goal_landmarks"]


class Landmarks(NamedTuple):
    """Goal-image landmarks: keypoints of the goal image with known 3D positions.

    Attributes:
      points: ``(M, 3)`` world positions [m].
      goal_pixels: ``(M, 2)`` their pixels in the goal image.
    """

    points: np.ndarray
    goal_pixels: np.ndarray


def goal_landmarks(
    goal_image,
    goal_depth,
    camera: Camera,
    goal: HoverGoal,
    *,
    max_landmarks: int = 100,
    detector: str = "sift",
) -> Landmarks:
    """Landmarks from the goal view: the ``max_landmarks`` strongest keypoints of the
    goal image with a valid depth, back-projected into the world with the goal pose,
    ``P = p_f + R_f R_BC K⁻¹ (u, v, 1) Z``, for the goal image ``(H, W, 3)`` or
    ``(H, W)`` and its depth map ``(H, W)`` [m] seen by ``camera`` at ``goal``
    (a :class:`~ovs_jax.HoverGoal`).

    Used for the ground-truth image error (both fidelities) and as the features of
    the ideal fidelity. Raises ``ValueError`` when fewer than 8 remain.
    """
    check_int(max_landmarks, "max_landmarks", minimum=1)
    gray = to_gray_uint8(np.asarray(goal_image), "goal_image")
    det, _ = make_detector(detector, None)
    kps = sorted(det.detect(gray, None), key=lambda k: -k.response)
    pix = np.array([k.pt for k in kps], dtype=np.float64).reshape(-1, 2)
    pts_c, valid = backproject_depth(camera, pix, np.asarray(goal_depth))
    pix, pts_c = pix[valid], pts_c[valid]
    # Keep distinct locations (SIFT reports several orientations at one point).
    _, first = np.unique(np.round(pix, 1), axis=0, return_index=True)
    keep = np.sort(first)[:max_landmarks]
    if keep.size < 8:
        raise ValueError(f"the goal image has only {keep.size} landmarks with valid depth (< 8)")
    r_wc = np.asarray(yaw_rotation(float(goal.yaw)) @ camera.body_to_camera)
    points = np.asarray(goal.position, float) + pts_c[keep] @ r_wc.T
    return Landmarks(points, pix[keep])
