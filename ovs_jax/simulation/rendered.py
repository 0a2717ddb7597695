"""The rendered fidelity of the closed loop: the paper's set-up, from images.

Every re-plan: render the true view + depth (:mod:`ovs_jax.world.render`), estimate
the goal pose from OpenCV features and the 4-DoF RANSAC PnP against the goal image
(:func:`ovs_jax.perception.estimate_goal_pose`, roll and pitch from the true
attitude, as from an IMU), move the goal and the inlier points into the world with
the true pose, and run the closed loop's one step (:mod:`.loop`, compiled): the stop
and failure rules, then the controller (:mod:`.controllers`) re-plans (warm) and flies
one period. A Python loop over frames: sensing on the host, the step compiled.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..compilation import jit
from ..geometry.camera import Camera
from ..geometry.rotations import yaw_rotation
from ..perception.features import ImageFeatures, describe_image
from ..perception.goal_pose import GoalPose, GoalPoseStatus, estimate_goal_pose, host_rotations
from ..perception.landmarks import Landmarks
from ..planning.moving_goal import rigid_motion
from ..planning.problem import Features
from ..validation import check_positive
from ..vehicles.state import HoverGoal, State
from ..world.render import Render, Renderer
from .controllers import CONTROLLERS, controller_for
from .ideal_loop import scene_at
from .loop import STOP_REASONS, Frame, TrialScene, loop_step, start_loop, trial_record
from .mpc import cast_leaves, landmark_view_jit
from .sensing import SensorErrors, planner_camera
from .types import MPCOptions, ReplanEvent, Scenario, TrialRecord, check_trial_inputs

__all__ = [
    "FrontEnd",
    "RenderedSensor",
    "fly_rendered",
    "measure_image",
    "pack_frame",
    "pose_in_world",
    "run_rendered_trial",
    "sense_rendered",
    "yaw_roll_pitch",
]


_yaw_rotation = jax.jit(yaw_rotation)  # host calls: one dispatch, the eager bits


def yaw_roll_pitch(r: np.ndarray):
    """Heading, roll and pitch of ``R_WB = Rz(ψ) Ry(θ) Rx(φ)`` ``(3, 3)`` (host floats)."""
    yaw = math.atan2(r[1, 0], r[0, 0])
    r_gb = np.asarray(_yaw_rotation(-yaw)) @ r
    pitch = math.asin(float(np.clip(-r_gb[2, 0], -1.0, 1.0)))
    roll = math.atan2(r_gb[2, 1], r_gb[2, 2])
    return yaw, roll, pitch


def sense_rendered(
    renderer: Renderer,
    position,
    rotation,
    goal_image,
    camera: Camera,
    *,
    detector,
    max_features,
    min_inliers: int,
    seed: int,
    errors: SensorErrors | None = None,
    body_pose=None,
):
    """Render the true view of the pose (``position`` ``(3,)``, ``rotation`` ``(3, 3)``)
    and estimate the goal pose from it (roll and pitch from the true attitude, as from
    an IMU) with ``camera`` (the one the controller believes in). ``errors``: the
    pixel noise goes to the matched pixels
    (:func:`~ovs_jax.perception.estimate_goal_pose`), the relative depth noise
    multiplies every pixel of the depth map (calibration errors are in ``camera``).
    Returns ``(view, pose, error)`` with
    ``error`` the authors' image error: the mean pixel distance of the inlier pairs
    (NaN without inliers). A non-finite pose (a diverged flight) gives a blank view and
    a NONFINITE :class:`~ovs_jax.perception.GoalPose`. ``body_pose``: where the
    renderer's rigid body (a moving target) is drawn, ``(R (3, 3), t (3,))``
    (:class:`~ovs_jax.world.Renderer`)."""
    r, position = np.asarray(rotation), np.asarray(position)
    if not (np.all(np.isfinite(position)) and np.all(np.isfinite(r))):  # a diverged flight
        h, w = camera.height, camera.width
        blank = Render(
            np.zeros((h, w, 3), np.uint8),
            np.zeros((h, w), np.uint8),
            np.full((h, w), np.inf),
            np.full((h, w), -1, np.int32),
        )
        return blank, GoalPose.failure(GoalPoseStatus.NONFINITE), float("nan")
    view = renderer(position, r) if body_pose is None else renderer(position, r, body_pose)
    pose, error = measure_image(
        view.bgr,
        view.depth,
        r,
        goal_image,
        camera,
        detector=detector,
        max_features=max_features,
        min_inliers=min_inliers,
        seed=seed,
        errors=errors,
    )
    return view, pose, error


def measure_image(
    bgr,
    depth,
    rotation,
    goal_image,
    camera: Camera,
    *,
    detector,
    max_features,
    min_inliers: int,
    seed: int,
    errors: SensorErrors | None = None,
):
    """The goal pose measured from one camera image ``bgr (H, W, 3)`` and its metric
    ``depth (H, W)`` seen with the body attitude ``rotation (3, 3)`` (roll and pitch
    from it, as from an IMU) against ``goal_image`` (its
    :class:`~ovs_jax.perception.ImageFeatures`), with ``camera`` (the one the
    controller believes in; :func:`~ovs_jax.perception.estimate_goal_pose`).
    ``errors``: the pixel noise goes to the matched pixels, the relative depth noise
    multiplies every pixel of the depth map. Returns ``(pose, error)``, ``error`` the
    authors' image error, the mean pixel distance of the inlier pairs (NaN without
    inliers). The rendered loop and :class:`ovs_jax.robot.Servo` both measure with it."""
    _, roll, pitch = yaw_roll_pitch(np.asarray(rotation))
    errors = SensorErrors() if errors is None else errors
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
        detector=detector,
        max_features=max_features,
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


@functools.partial(jit, static_argnames=("controller", "options", "num_replans"))
def _start(t_f, frame, key, fixed, camera, weights, *, controller, options, num_replans):
    """The loop at frame 0 (compiled): the controller's first carry from ``frame``."""
    ctrl = controller_for(controller, weights, options, num_replans)
    return start_loop(ctrl.start(t_f, frame, fixed, camera, key), fixed)


@functools.partial(jit, static_argnames=("controller", "options", "num_replans"))
def _step(loop, frame, t_f, key, fixed, camera, weights, *, controller, options, num_replans):
    """:func:`~ovs_jax.simulation.loop.loop_step` of the rendered loop (compiled)."""
    ctrl = controller_for(controller, weights, options, num_replans)
    return loop_step(loop, frame, ctrl, t_f, key, fixed, camera, options)


def run_rendered_trial(
    scenario: Scenario,
    renderer: Renderer,
    goal_image,
    landmarks: Landmarks,
    t_f: float,
    weights,
    seed: int,
    *,
    method: str = "ovs",
    options: MPCOptions | None = None,
    detector: str = "sift",
    max_features: int | None = 1000,
    observer=None,
    errors: SensorErrors | None = None,
    controller: str | None = None,
) -> TrialRecord:
    """One rendered-fidelity closed-loop trial (the paper's setup): every frame (10 Hz)
    senses on the host (:class:`RenderedSensor`), then runs the loop's compiled step
    (:func:`ovs_jax.simulation.loop.loop_step`). ``controller``: ``"mpc"`` (OVS or PBVS
    by the ``weights``; the default), ``"ibvs"`` (the default for ``method="ibvs"``) or
    ``"track"`` (plan once, paper §IV). ``observer(ReplanEvent)`` is called every frame
    (e.g. a Rerun logger) with host data; ``options`` default to the rendered loop's
    (:meth:`MPCOptions.for_fidelity`). Returns the :class:`TrialRecord` (a lost trial is
    recorded as failed, never raised)."""
    options = MPCOptions.for_fidelity("rendered") if options is None else options
    controller = controller or ("ibvs" if method == "ibvs" else "mpc")
    sensor = RenderedSensor.prepare(
        scenario,
        renderer,
        goal_image,
        landmarks,
        t_f,
        weights,
        seed,
        controller=controller,
        options=options,
        front_end=FrontEnd(detector, max_features, errors),
    )
    rows, loop = fly_rendered(sensor, controller, weights, options, t_f, seed, observer)
    return sensor.record(rows, loop, scenario, options, method=method, t_f=t_f)


def fly_rendered(sensor, controller, weights, options: MPCOptions, t_f: float, seed: int, observer):
    """The rendered loop's frames (a Python loop; the host senses, the step is
    compiled): frame ``i`` senses from the loop's state (``sensor(state, i)``), the
    first frame starts the controller (``controller``: a name of
    :data:`~ovs_jax.simulation.controllers.CONTROLLERS` or a hashable callable,
    :func:`~ovs_jax.simulation.controllers.controller_for`), every frame runs
    :func:`~ovs_jax.simulation.loop.loop_step`, until the trial stops or after
    ``options.num_replans(t_f)`` frames. ``observer(ReplanEvent)`` is called every
    frame. Returns ``(rows (host FrameRow per frame), the last LoopState)``."""
    fixed, camera = sensor.fixed, sensor.camera
    static = dict(controller=controller, options=options, num_replans=options.num_replans(t_f))
    weights = None if controller == "ibvs" else cast_leaves(weights, jnp.result_type(float))
    key, t_f_arr = jax.random.PRNGKey(int(seed)), np.asarray(t_f, jnp.result_type(float))
    rows, loop = [], None
    for i in range(options.num_replans(t_f)):
        state = fixed.start if loop is None else loop.state
        view, pose, frame = sensor(state, i)
        if loop is None:
            loop = _start(t_f_arr, frame, key, fixed, camera, weights, **static)
        loop, row = _step(loop, frame, t_f_arr, key, fixed, camera, weights, **static)
        rows.append(jax.tree_util.tree_map(np.asarray, row))
        if observer is not None:
            observer(sensor.event(i, state, view, pose, loop, rows[-1], options))
        if rows[-1].stop:
            break
    return rows, loop


class FrontEnd(NamedTuple):
    """The rendered fidelity's measurement chain: the OpenCV ``detector`` and its
    ``max_features`` keypoints per image (:func:`~ovs_jax.perception.describe_image`),
    and the front end's :class:`~ovs_jax.SensorErrors` (None: none)."""

    detector: str = "sift"
    max_features: int | None = 1000
    errors: SensorErrors | None = None


@dataclasses.dataclass
class RenderedSensor:
    """The host side of a rendered trial: at frame ``i`` from ``state``, render the
    true view + depth, estimate the goal pose (:func:`sense_rendered`: the front end's
    ``errors``, the believed ``camera``), project the landmarks into the true camera
    (ground truth) and pack it all as the loop's frame (:func:`pack_frame`, up to
    ``capacity`` inliers, a random subset drawn from ``rng`` when there are more).
    ``sensor(state, i) -> (view, pose, frame)``."""

    renderer: Renderer
    goal_image: ImageFeatures
    fixed: TrialScene
    camera: Camera
    front_end: FrontEnd  # its errors never None here
    min_inliers: int
    capacity: int
    seed: int
    rng: np.random.Generator
    plans: str
    period: float  # the re-plan period [s]: frame i is seen at t = i period

    def __call__(self, state: State, i: int):
        """The view, goal pose and :class:`~ovs_jax.simulation.loop.Frame` of frame ``i``
        (a moving target, ``fixed.target``, drawn and projected where it is at
        ``t = i period``: :func:`~ovs_jax.simulation.ideal_loop.scene_at`)."""
        fixed = self.fixed
        points, body_pose = fixed.points, None
        if fixed.target is not None:
            rotation, offset = rigid_motion(fixed.target, i * self.period)
            body_pose = (np.asarray(rotation), np.asarray(offset))
            points, _ = scene_at(fixed, i * self.period)
        view, pose, err = sense_rendered(
            self.renderer,
            state.position,
            state.rotation,
            self.goal_image,
            self.camera,
            detector=self.front_end.detector,
            max_features=self.front_end.max_features,
            min_inliers=self.min_inliers,
            seed=self.seed * 100_003 + i,
            errors=self.front_end.errors,
            body_pose=body_pose,
        )
        seen = landmark_view_jit(
            fixed.camera, points, fixed.goal_pixels, state.position, state.rotation
        )
        return view, pose, pack_frame(pose, err, seen, state, self.camera, self.capacity, self.rng)

    def event(self, i, state, view, pose, loop, row, options) -> ReplanEvent:
        """The :class:`~ovs_jax.simulation.ReplanEvent` of frame ``i`` (``row``: its
        :class:`~ovs_jax.simulation.loop.FrameRow`; ``loop``: the loop after it)."""
        stopped = STOP_REASONS[int(row.stop)]
        plan = None if stopped or self.plans == "none" else loop.control[0]
        gt = float(row.gt_error)
        return ReplanEvent(i, i * options.replan_period, state, view.bgr, pose, plan, gt, stopped)

    def record(self, rows, loop, scenario, options, *, method, t_f) -> TrialRecord:
        """The trial's :class:`TrialRecord` from its frames' rows (host arrays)."""
        return trial_record(
            jax.tree_util.tree_map(lambda *a: np.stack(a), *rows),
            bool(loop.failed),
            loop.failure_time,
            np.asarray(self.fixed.start.position),
            method=method,
            fidelity="rendered",
            t_f=t_f,
            seed=self.seed,
            scenario=scenario,
            options=options,
            plans=self.plans,
        )

    @classmethod
    def prepare(
        cls, scenario, renderer, goal_image, landmarks, t_f, weights, seed, *, controller, options,
        front_end: FrontEnd,
    ) -> RenderedSensor:  # fmt: skip
        """The checked inputs of :func:`run_rendered_trial` as its sensor (TypeError or
        ValueError naming a bad one). The MPC and IBVS read up to
        ``options.max_features`` inliers per frame, plan-once-and-track every inlier of
        the first frame (up to ``max_features`` keypoints, at least 1000 slots)."""
        detector, max_features = front_end.detector, front_end.max_features
        check_positive(t_f, "t_f")
        if controller not in CONTROLLERS:
            raise ValueError(f"controller must be one of {CONTROLLERS}, got {controller!r}")
        lm_pts, lm_pix = check_trial_inputs(
            scenario, landmarks, [] if controller == "ibvs" else weights
        )
        if not isinstance(goal_image, ImageFeatures):
            goal_image = describe_image(goal_image, detector=detector, max_features=max_features)
        dtype = jnp.result_type(float)
        fixed = TrialScene(
            jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), scenario.start),
            HoverGoal(
                jnp.asarray(scenario.goal.position, dtype), jnp.asarray(scenario.goal.yaw, dtype)
            ),
            lm_pts,
            lm_pix,
            scenario.camera,
            scenario.vehicle,
        )
        track = controller == "track"
        capacity = max(max_features or 0, 1000) if track else options.max_features
        return cls.build(
            renderer, goal_image, fixed, options, seed, controller, front_end, capacity
        )

    @classmethod
    def build(
        cls, renderer, goal_image, fixed: TrialScene, options: MPCOptions, seed: int, controller,
        front_end: FrontEnd, capacity: int,
    ) -> RenderedSensor:  # fmt: skip
        """The sensor of a trial of ``fixed`` flown by ``controller`` (a name or a spec,
        :func:`~.controllers.controller_for`) with ``options`` (the failure rule's
        ``min_features``, the re-plan period), the ``front_end`` (:class:`FrontEnd`; the
        planner's camera from its errors), up to ``capacity`` features a frame, RNG from
        ``seed``. TypeError for errors that are not a :class:`SensorErrors` or a
        ``renderer`` that is not a :class:`~ovs_jax.world.Renderer`."""
        errors = front_end.errors
        errors = SensorErrors() if errors is None else errors
        if not isinstance(errors, SensorErrors):
            raise TypeError(f"errors must be an ovs_jax.SensorErrors, got {type(errors).__name__}")
        if not isinstance(renderer, Renderer):
            raise TypeError(
                f"renderer must be an ovs_jax.world.Renderer, got {type(renderer).__name__}"
            )
        return cls(
            renderer=renderer,
            goal_image=goal_image,
            fixed=fixed,
            camera=planner_camera(fixed.camera, errors),
            front_end=front_end._replace(errors=errors),
            min_inliers=options.min_features,
            capacity=capacity,
            seed=int(seed),
            rng=np.random.default_rng(int(seed)),
            plans=controller_for(controller, None, options).records_plans,
            period=options.replan_period,
        )
