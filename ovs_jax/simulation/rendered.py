"""The rendered fidelity of the closed loop: the paper's set-up, from images.

Every re-plan: render the true view + depth (:mod:`ovs_jax.world.render`), estimate
the goal pose from OpenCV features and the 4-DoF RANSAC PnP against the goal image
(:func:`~ovs_jax.simulation.measurement.measure_image`, roll and pitch from the true
attitude, as from an IMU), move the goal and the inlier points into the world with
the true pose, and run the closed loop's one step (:mod:`.loop`, compiled): the stop
and failure rules, then the controller (:mod:`.controllers`) acts for one period.
OVS and PBVS in a static scene are flown by a :class:`~ovs_jax.simulation.servo.Servo`:
each rendered image is one of its ticks (measure, re-plan warm, keep the plan or
not), and the step flies the servo's plan (:class:`~.controllers.ServoFlight`), so the
sweeps run the code a vehicle runs. IBVS, plan-once-and-track and a moving target
(:mod:`.moving_rendered`) measure the same way and act in the step. A Python loop
over frames: sensing on the host, the step compiled.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from ..compilation import jit
from ..geometry.camera import Camera
from ..perception.features import ImageFeatures, describe_image
from ..perception.goal_pose import GoalPose, GoalPoseStatus
from ..perception.landmarks import Landmarks
from ..planning.moving_goal import rigid_motion
from ..validation import check_positive
from ..vehicles.state import HoverGoal, State
from ..world.render import Render, Renderer
from .controllers import CONTROLLERS, ServoFlight, controller_for
from .ideal_loop import scene_at
from .loop import STOP_REASONS, TrialScene, loop_step, start_loop, trial_record
from .measurement import FrontEnd, measure_image, pack_frame
from .mpc import cast_leaves, landmark_view_jit
from .sensing import SensorErrors, planner_camera
from .servo import Servo, ServoTick
from .types import MPCOptions, ReplanEvent, Scenario, TrialRecord, check_trial_inputs

__all__ = [
    "RenderedSensor",
    "fly_rendered",
    "run_rendered_trial",
    "sense_rendered",
]


def _finite_pose(position, rotation) -> bool:
    """The pose is finite (not a diverged flight)."""
    return bool(np.all(np.isfinite(position)) and np.all(np.isfinite(rotation)))


def _blank(camera: Camera) -> Render:
    """The view of a diverged flight: black, no depth, no face."""
    h, w = camera.height, camera.width
    return Render(
        np.zeros((h, w, 3), np.uint8),
        np.zeros((h, w), np.uint8),
        np.full((h, w), np.inf),
        np.full((h, w), -1, np.int32),
    )


def sense_rendered(
    renderer: Renderer,
    position,
    rotation,
    goal_image,
    camera: Camera,
    *,
    front_end: FrontEnd,
    min_inliers: int,
    seed: int,
    body_pose=None,
):
    """Render the true view of the pose (``position`` ``(3,)``, ``rotation`` ``(3, 3)``)
    and estimate the goal pose from it (roll and pitch from the true attitude, as from
    an IMU) with ``camera`` (the one the controller believes in) and the
    ``front_end`` (:class:`~ovs_jax.simulation.measurement.FrontEnd`). Its ``errors``:
    the pixel noise goes to the matched pixels
    (:func:`~ovs_jax.perception.estimate_goal_pose`), the relative depth noise
    multiplies every pixel of the depth map (calibration errors are in ``camera``).
    Returns ``(view, pose, error)`` with
    ``error`` the authors' image error: the mean pixel distance of the inlier pairs
    (NaN without inliers). A non-finite pose (a diverged flight) gives a blank view and
    a NONFINITE :class:`~ovs_jax.perception.GoalPose`. ``body_pose``: where the
    renderer's rigid body (a moving target) is drawn, ``(R (3, 3), t (3,))``
    (:class:`~ovs_jax.world.Renderer`)."""
    r, position = np.asarray(rotation), np.asarray(position)
    if not _finite_pose(position, r):  # a diverged flight
        return _blank(camera), GoalPose.failure(GoalPoseStatus.NONFINITE), float("nan")
    view = renderer(position, r) if body_pose is None else renderer(position, r, body_pose)
    pose, error = measure_image(
        view.bgr, view.depth, r, goal_image, camera, front_end=front_end,
        min_inliers=min_inliers, seed=seed,
    )  # fmt: skip
    return view, pose, error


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


@functools.partial(jit, static_argnames=("options",))
def _fly(loop, frame, t_f, key, fixed, camera, *, options):
    """:func:`~ovs_jax.simulation.loop.loop_step` flying a servo's plan (compiled)."""
    return loop_step(loop, frame, ServoFlight(options), t_f, key, fixed, camera, options)


def fly_rendered(sensor, controller, weights, options: MPCOptions, t_f: float, seed: int, observer):
    """The rendered loop's frames (a Python loop; the host senses, the step is
    compiled): frame ``i`` senses from the loop's state (``sensor(state, i)``), the
    first frame starts the controller (``controller``: a name of
    :data:`~ovs_jax.simulation.controllers.CONTROLLERS` or a hashable callable,
    :func:`~ovs_jax.simulation.controllers.controller_for`), every frame runs
    :func:`~ovs_jax.simulation.loop.loop_step`, until the trial stops or after
    ``options.num_replans(t_f)`` frames. The MPC of a static scene is a
    :class:`~ovs_jax.simulation.servo.Servo`'s instead (:func:`fly_servo`), unless
    the goal image has fewer features than ``options.min_features`` (no servo can
    be built from it; the trial fails at its first frame by the loop's rule).
    ``observer(ReplanEvent)`` is called every frame. Returns ``(rows (host FrameRow
    per frame), the last LoopState)``."""
    enough = sensor.goal_image.descriptors.shape[0] >= options.min_features
    if controller == "mpc" and sensor.fixed.target is None and enough:
        return fly_servo(sensor, sensor.servo(weights, options, t_f), t_f, seed, observer)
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


def fly_servo(sensor, servo: Servo, t_f: float, seed: int, observer):
    """The rendered loop of OVS or PBVS: frame ``i``'s rendered image is a tick of
    ``servo`` at ``t = i period`` (:meth:`RenderedSensor.servo_frame`), and the
    compiled step (:class:`~ovs_jax.simulation.controllers.ServoFlight`) applies the
    stop and failure rules and flies the tick's plan — from its start when the tick
    re-planned, else on from the age it has flown — or, before the first plan, the
    tick's ``decision``, which cannot fly (the trial fails). A diverged state is not
    ticked; the step fails the trial. Returns what :func:`fly_rendered` does."""
    fixed, camera, options = sensor.fixed, sensor.camera, servo.options
    dtype = jnp.result_type(float)
    key, t_f_arr = jax.random.PRNGKey(int(seed)), np.asarray(t_f, dtype)
    zero, rows, loop = np.zeros((), dtype), [], None
    for i in range(options.num_replans(t_f)):
        state = fixed.start if loop is None else loop.state
        view, tick, frame = sensor.servo_frame(servo, state, i)
        if tick is None:
            control = (*loop.control[:2], np.asarray(False), np.asarray(-1, np.int32))
        else:
            age = zero if loop is None or tick.replanned else loop.control[1]
            plan = tick.decision if tick.plan is None else tick.plan
            status = np.asarray(int(tick.status), np.int32)
            control = (plan, age, np.asarray(tick.replanned), status)
        loop = start_loop(control, fixed) if loop is None else loop._replace(control=control)
        loop, row = _fly(loop, frame, t_f_arr, key, fixed, camera, options=options)
        rows.append(jax.tree_util.tree_map(np.asarray, row))
        if observer is not None:
            pose = GoalPose.failure(GoalPoseStatus.NONFINITE) if tick is None else tick.pose
            observer(sensor.event(i, state, view, pose, loop, rows[-1], options))
        if rows[-1].stop:
            break
    return rows, loop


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
            front_end=self.front_end,
            min_inliers=self.min_inliers,
            seed=self.seed * 100_003 + i,
            body_pose=body_pose,
        )
        seen = landmark_view_jit(
            fixed.camera, points, fixed.goal_pixels, state.position, state.rotation
        )
        return view, pose, pack_frame(pose, err, seen, state, self.camera, self.capacity, self.rng)

    def servo(self, weights, options: MPCOptions, t_f: float) -> Servo:
        """The :class:`~ovs_jax.simulation.servo.Servo` that flies this trial's OVS or
        PBVS: the goal image's features, the believed camera, the scene's vehicle,
        ``weights`` and ``options``, the front end (its detector, keypoint cap and
        errors), the trial's seed (RANSAC and feature subsets, as :meth:`__call__`'s);
        never late (simulated time), compiled at its first tick."""
        return Servo(
            self.goal_image, self.camera, t_f=t_f, vehicle=self.fixed.vehicle, weights=weights,
            options=options, detector=self.front_end.detector,
            max_features=self.front_end.max_features, deadline=math.inf, seed=self.seed,
            warm_up=False, errors=self.front_end.errors,
        )  # fmt: skip

    def servo_frame(self, servo: Servo, state: State, i: int):
        """Frame ``i`` of a servo's trial: the true view of ``state``, ``servo``'s tick of
        it at ``t = i period`` and the tick's frame with the landmarks' true view
        (``(view, tick, frame)``); a diverged state is not ticked (tick None, a frame
        without a goal pose)."""
        fixed = self.fixed
        position, rotation = np.asarray(state.position), np.asarray(state.rotation)
        seen = landmark_view_jit(
            fixed.camera, fixed.points, fixed.goal_pixels, state.position, state.rotation
        )
        if not _finite_pose(position, rotation):
            failure = GoalPose.failure(GoalPoseStatus.NONFINITE)
            frame = pack_frame(failure, float("nan"), seen, state, self.camera, self.capacity, None)
            return _blank(self.camera), None, frame
        view = self.renderer(position, rotation)
        tick: ServoTick = servo.tick(view.bgr, view.depth, state, i * self.period)
        return view, tick, tick.frame._replace(truth=seen)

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
