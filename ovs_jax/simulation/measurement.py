"""One camera image as the closed loop's measurement: the goal pose measured from an
image and its depth (:func:`measure_image`: OpenCV features, the ratio test, depth
back-projection, the 4-DoF RANSAC PnP with the roll and pitch of the body attitude),
moved into the world with the vehicle's position and heading (:func:`pose_in_world`)
and packed as the loop's :class:`~ovs_jax.simulation.loop.Frame` (:func:`pack_frame`).
The rendered loop and :class:`~ovs_jax.simulation.servo.Servo` measure with them; host
code (NumPy and OpenCV) around small compiled calls.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry.camera import Camera
from ..geometry.rotations import yaw_rotation
from ..perception.goal_pose import estimate_goal_pose, host_rotations
from ..planning.problem import Features
from ..vehicles.state import HoverGoal, State
from .loop import Frame
from .sensing import SensorErrors

__all__ = ["FrontEnd", "measure_image", "pack_frame", "pose_in_world", "yaw_roll_pitch"]


class FrontEnd(NamedTuple):
    """The measurement chain of an image: the OpenCV ``detector`` and its
    ``max_features`` keypoints per image (:func:`~ovs_jax.perception.describe_image`),
    and simulated :class:`~ovs_jax.SensorErrors` (None: none)."""

    detector: str = "sift"
    max_features: int | None = 1000
    errors: SensorErrors | None = None


_yaw_rotation = jax.jit(yaw_rotation)  # host calls: one dispatch, the eager bits


def yaw_roll_pitch(r: np.ndarray):
    """Heading, roll and pitch of ``R_WB = Rz(ψ) Ry(θ) Rx(φ)`` ``(3, 3)`` (host floats)."""
    yaw = math.atan2(r[1, 0], r[0, 0])
    r_gb = np.asarray(_yaw_rotation(-yaw)) @ r
    pitch = math.asin(float(np.clip(-r_gb[2, 0], -1.0, 1.0)))
    roll = math.atan2(r_gb[2, 1], r_gb[2, 2])
    return yaw, roll, pitch


def measure_image(
    bgr,
    depth,
    rotation,
    goal_image,
    camera: Camera,
    *,
    front_end: FrontEnd,
    min_inliers: int,
    seed: int,
):
    """The goal pose measured from one camera image ``bgr (H, W, 3)`` and its metric
    ``depth (H, W)`` seen with the body attitude ``rotation (3, 3)`` (roll and pitch
    from it, as from an IMU) against ``goal_image`` (its
    :class:`~ovs_jax.perception.ImageFeatures`), with ``camera`` (the one the
    controller believes in; :func:`~ovs_jax.perception.estimate_goal_pose`) and the
    ``front_end``'s detector and keypoint cap. Its ``errors``: the pixel noise goes to
    the matched pixels, the relative depth noise multiplies every pixel of the depth
    map. Returns ``(pose, error)``, ``error`` the
    authors' image error, the mean pixel distance of the inlier pairs (NaN without
    inliers). :class:`~ovs_jax.simulation.servo.Servo` measures with it (so the
    rendered loop's OVS and PBVS do), and so does
    :func:`~ovs_jax.simulation.rendered.sense_rendered` (its other controllers)."""
    _, roll, pitch = yaw_roll_pitch(np.asarray(rotation))
    errors = SensorErrors() if front_end.errors is None else front_end.errors
    if float(errors.depth_noise) > 0:
        rng = np.random.default_rng([int(seed), 0xDE97])
        depth = depth * (1.0 + float(errors.depth_noise) * rng.standard_normal(depth.shape))
    pose = estimate_goal_pose(
        bgr,
        depth,
        goal_image,
        camera,
        roll=roll,
        pitch=pitch,
        detector=front_end.detector,
        max_features=front_end.max_features,
        min_inliers=min_inliers,
        seed=seed,
        pixel_noise=float(errors.pixel_noise),
    )
    error = (
        float(np.mean(np.linalg.norm(pose.pixels - pose.goal_pixels, axis=-1)))
        if pose.num_inliers > 0 and pose.pixels.shape[0] > 0
        else float("nan")
    )
    return pose, error


def pose_in_world(pose, state: State):
    """A :class:`~ovs_jax.perception.GoalPose` (frame G of ``state``) moved into the world
    with the state's position and heading: ``(goal position (3,), goal yaw, points
    (K, 3), goal pixels (K, 2))``."""
    p = np.asarray(state.position)
    yaw = yaw_roll_pitch(np.asarray(state.rotation))[0]
    rot_g = np.asarray(_yaw_rotation(yaw))
    return (
        p + rot_g @ pose.position,
        yaw + pose.yaw,
        p + pose.points_world @ rot_g.T,
        pose.goal_pixels,
    )


def _at_most(rng, capacity: int, *arrays):
    """The same random subset of ``capacity`` rows (in their order) of equally long
    ``arrays``, or the arrays themselves when they are no longer."""
    if arrays[0].shape[0] <= capacity:
        return arrays
    pick = np.sort(rng.choice(arrays[0].shape[0], capacity, replace=False))
    return tuple(a[pick] for a in arrays)


def _padded(a, capacity: int, fill=0.0):
    """``a (n, ...)`` padded with ``fill`` rows to ``capacity`` rows."""
    pad = np.full((capacity - a.shape[0], *a.shape[1:]), fill)
    return np.concatenate([np.asarray(a, float).reshape(-1, *a.shape[1:]), pad])


def pack_frame(pose, error, seen, state: State, camera: Camera, capacity: int, rng) -> Frame:
    """The loop's :class:`~ovs_jax.simulation.loop.Frame` of a rendered measurement
    (host arrays): the inliers of ``pose`` (a random subset of ``capacity`` when there
    are more, drawn from ``rng``), their points moved into W with the state's position
    and heading (the planner's features) and their depths along the optical axis of the
    body attitude (IBVS), padded to ``capacity`` masked slots; the failure rule counts
    the RANSAC inliers; ``error`` is the authors' image error, ``seen`` the landmarks'
    true view."""
    dtype = np.dtype(jnp.result_type(float))
    n = pose.num_inliers if pose.ok else 0
    if n:
        goal_p, goal_yaw, pts_w, _ = pose_in_world(pose, state)
        pix, gpix, pts_g, pts_w = _at_most(
            rng, capacity, pose.pixels, pose.goal_pixels, pose.points_world, pts_w
        )
        n = pix.shape[0]
        _, roll, pitch = yaw_roll_pitch(np.asarray(state.rotation))
        r_gb, r_bc = host_rotations(roll, pitch, camera)
        r_gc = r_gb @ r_bc
        depth = (pts_g @ r_gc)[:, 2]
    else:  # no goal pose: the controller keeps its plan (every slot masked)
        goal_p, goal_yaw = np.asarray(state.position, float), 0.0
        pix = gpix = np.zeros((0, 2))
        pts_w, depth = np.zeros((0, 3)), np.zeros(0)
    mask = np.arange(capacity) < n
    features = Features(_padded(pts_w, capacity), _padded(gpix, capacity), mask.astype(dtype))
    frame = Frame(
        goal=HoverGoal(np.asarray(goal_p, dtype), np.asarray(goal_yaw, dtype)),
        features=features,
        pixels=_padded(pix, capacity),
        depth=_padded(depth, capacity, 1.0),
        goal_pixels=_padded(gpix, capacity),
        mask=mask,
        pose_ok=np.asarray(bool(pose.ok)),
        count=np.asarray(pose.num_inliers, np.int32),
        error=np.asarray(error, dtype),
        matches=np.asarray(pose.num_matches, np.int32),
        truth=seen,
    )
    return jax.tree_util.tree_map(
        lambda a: a.astype(dtype) if isinstance(a, np.ndarray) and a.dtype.kind == "f" else a,
        frame,
    )
