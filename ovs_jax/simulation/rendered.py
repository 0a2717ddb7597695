"""The rendered fidelity of the closed loop: the paper's set-up, from images.

Every re-plan: render the true view + depth (:mod:`ovs_jax.world.render`), estimate
the goal pose from OpenCV features and the 4-DoF RANSAC PnP against the goal image
(:func:`ovs_jax.perception.estimate_goal_pose`, roll and pitch from the true
attitude, as from an IMU), move the goal and the inlier points into the world with
the true pose, re-plan (warm) and fly one period (:mod:`.mpc`). A Python loop around
jitted pieces.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry.camera import Camera
from ..geometry.rotations import yaw_rotation
from ..perception.features import ImageFeatures, describe_image
from ..perception.goal_pose import GoalPose, GoalPoseStatus, estimate_goal_pose
from ..perception.landmarks import Landmarks
from ..perception.pnp import gravity_from_body
from ..servoing.ibvs import IBVSGains
from ..validation import check_positive
from ..vehicles.state import HoverGoal, State
from ..world.render import Render, Renderer
from .mpc import execute_plan_jit, landmark_view_jit, plan_ok, stop_flags
from .replanner import Replanner
from .sensing import SensorErrors, planner_camera
from .types import MPCOptions, ReplanEvent, Scenario, TrialRecord, check_trial_inputs
from .velocity import ibvs_step_jit

__all__ = ["pose_in_world", "run_rendered_trial", "sense_rendered", "yaw_roll_pitch"]


def yaw_roll_pitch(r: np.ndarray):
    """Heading, roll and pitch of ``R_WB = Rz(ψ) Ry(θ) Rx(φ)`` ``(3, 3)`` (host floats)."""
    yaw = math.atan2(r[1, 0], r[0, 0])
    r_gb = np.asarray(yaw_rotation(-yaw)) @ r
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
    a NONFINITE :class:`~ovs_jax.perception.GoalPose`."""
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
    view = renderer(position, r)
    _, roll, pitch = yaw_roll_pitch(r)
    errors = SensorErrors() if errors is None else errors
    depth = view.depth
    if float(errors.depth_noise) > 0:
        rng = np.random.default_rng([int(seed), 0xDE97])
        depth = depth * (1.0 + float(errors.depth_noise) * rng.standard_normal(depth.shape))
    pose = estimate_goal_pose(
        view.bgr,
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
    return view, pose, error


def pose_in_world(pose, state: State):
    """A :class:`~ovs_jax.perception.GoalPose` (frame G of ``state``) moved into the world
    with the state's position and heading: ``(goal position (3,), goal yaw, points
    (K, 3), goal pixels (K, 2))``."""
    p = np.asarray(state.position)
    yaw = yaw_roll_pitch(np.asarray(state.rotation))[0]
    rot_g = np.asarray(yaw_rotation(yaw))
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


def _ibvs_measurement(pose, camera: Camera, capacity: int, rng, rotation):
    """The inliers of ``pose`` as IBVS reads them, padded to ``capacity``: current
    pixels ``(M, 2)``, their depths along the optical axis ``(M,)`` (from the inlier
    points in G of the body attitude ``rotation``), goal pixels ``(M, 2)`` and the
    mask ``(M,)``."""
    pix, gpix, pts_g = _at_most(rng, capacity, pose.pixels, pose.goal_pixels, pose.points_world)
    n = pix.shape[0]
    if n and pose.ok:
        _, roll, pitch = yaw_roll_pitch(np.asarray(rotation))
        r_gb = np.asarray(gravity_from_body(roll, pitch))
        depth = (pts_g @ (r_gb @ np.asarray(camera.body_to_camera)))[:, 2]
    else:
        n, depth = 0, np.zeros(0)
        pix, gpix = np.zeros((0, 2)), np.zeros((0, 2))
    pad = capacity - n
    return (
        np.concatenate([pix, np.zeros((pad, 2))]),
        np.concatenate([depth, np.ones(pad)]),
        np.concatenate([gpix, np.zeros((pad, 2))]),
        np.concatenate([np.ones(n, bool), np.zeros(pad, bool)]),
    )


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
) -> TrialRecord:
    """One rendered-fidelity closed-loop trial (the paper's setup).

    Every re-plan: render the true view + depth, :func:`ovs_jax.estimate_goal_pose`
    against ``goal_image`` (roll/pitch from the true attitude, as from an IMU),
    move the goal and inlier points into the world with the true pose, re-plan
    (warm), fly one period. ``observer(ReplanEvent)`` is called at every re-plan
    (e.g. a Rerun logger); it sees host data only. ``goal_image`` may be its
    :class:`~ovs_jax.perception.ImageFeatures` (described once); ``detector`` and
    ``max_features`` (keypoints per image, default 1000 to bound the matching
    time) go to :func:`ovs_jax.estimate_goal_pose`. ``method="ibvs"`` flies the IBVS
    baseline on the same inliers instead of re-planning (``weights`` ignored;
    :mod:`ovs_jax.servoing.ibvs`). ``errors``
    (:class:`~ovs_jax.simulation.SensorErrors`): noise on the matched pixels and the
    depth map, and the camera the controller believes in (the renderer keeps the true
    one).

    Returns:
      :class:`TrialRecord` (a lost trial is recorded as failed, never raised).
    """
    options = MPCOptions() if options is None else options
    check_positive(t_f, "t_f")
    ibvs = method == "ibvs"
    lm_pts, lm_pix = check_trial_inputs(scenario, landmarks, [] if ibvs else weights)
    errors = SensorErrors() if errors is None else errors
    if not isinstance(errors, SensorErrors):
        raise TypeError(f"errors must be an ovs_jax.SensorErrors, got {type(errors).__name__}")
    if not isinstance(renderer, Renderer):
        raise TypeError(
            f"renderer must be an ovs_jax.world.Renderer, got {type(renderer).__name__}"
        )
    if not isinstance(goal_image, ImageFeatures):
        goal_image = describe_image(goal_image, detector=detector, max_features=max_features)
    true_camera, vehicle = scenario.camera, scenario.vehicle
    camera = planner_camera(true_camera, errors)
    dtype = jnp.result_type(float)
    state = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), scenario.start)
    goal_true = np.asarray(scenario.goal.position, float)
    key = jax.random.PRNGKey(int(seed))
    rng = np.random.default_rng(int(seed))
    m_max = options.max_features
    if ibvs:
        gains = IBVSGains()
        limits = gains.limits(float(t_f), scenario.distance, options.goal_tolerance)
        reference = jnp.zeros(3, dtype)
        replanner = None
    else:
        # The loop reads a plan's curves, status and positions; an observer may read
        # the rest (states, controls, image error along the plan).
        replanner = Replanner(
            vehicle, camera, weights, options, max_features=m_max, lean=observer is None
        )
    plan, age = None, 0.0
    rec = dict(t=[], err=[], gt=[], matches=[], inliers=[], visible=[], plans=[], rot=[])
    positions = [np.asarray(state.position)[None]]
    controls = []
    failed, failure_time, replan_failures = False, None, 0
    for i in range(options.num_replans(t_f)):
        t = i * options.replan_period
        view, pose, err = sense_rendered(
            renderer,
            state.position,
            state.rotation,
            goal_image,
            camera,
            detector=detector,
            max_features=max_features,
            min_inliers=options.min_features,
            seed=int(seed) * 100_003 + i,
            errors=errors,
        )
        seen = landmark_view_jit(true_camera, lm_pts, lm_pix, state.position, state.rotation)
        rec["t"].append(t)
        rec["rot"].append(np.asarray(state.rotation))
        rec["err"].append(err)
        rec["gt"].append(float(seen.error))
        rec["matches"].append(pose.num_matches)
        rec["inliers"].append(pose.num_inliers)
        rec["visible"].append(int(seen.count))
        near, timeout, crashed = (
            bool(f) for f in stop_flags(state, jnp.asarray(goal_true, dtype), t, t_f, options)
        )
        stopped = None
        if pose.num_inliers < options.min_features or crashed:
            failed, failure_time, stopped = True, t, "failed"
        elif near:
            stopped = "converged"
        elif timeout:
            stopped = "timeout"
        if ibvs:
            if stopped is None:
                if not pose.ok:
                    replan_failures += 1
                pix, depth, gpix, mask = _ibvs_measurement(pose, camera, m_max, rng, state.rotation)
                flight, reference = ibvs_step_jit(
                    camera,
                    pix,
                    depth,
                    gpix,
                    mask,
                    state,
                    reference,
                    limits,
                    t,
                    jax.random.fold_in(key, i),
                    vehicle,
                    options=options,
                    gains=gains,
                )
        elif stopped is None and pose.ok:
            goal_p, goal_yaw, pts, gpix = pose_in_world(pose, state)
            pts, gpix = _at_most(rng, m_max, pts, gpix)
            features = replanner.features(pts, gpix)
            horizon = max(t_f - t, options.min_horizon)
            goal = HoverGoal(goal_p, goal_yaw)
            if plan is None:
                new = replanner.plan(state, goal, features, horizon)
            else:
                new = replanner.replan(state, goal, features, horizon, plan, age)
            if bool(plan_ok(new)):
                plan, age = new, 0.0
            else:
                replan_failures += 1
        elif stopped is None:
            replan_failures += 1
        if stopped is None and plan is None and not ibvs:
            failed, failure_time, stopped = True, t, "failed"  # no plan to fly at all
        if observer is not None:
            observer(
                ReplanEvent(
                    i,
                    t,
                    state,
                    view.bgr,
                    pose,
                    None if stopped else plan,
                    float(seen.error),
                    stopped,
                )
            )
        if stopped is not None:
            break
        if not ibvs:
            rec["plans"].append(np.asarray(plan.position))
            flight = execute_plan_jit(
                state, plan, jnp.asarray(age, dtype), jax.random.fold_in(key, i), options=options
            )
        state = flight.state
        age += options.replan_period
        positions.append(np.asarray(flight.positions))
        controls.append(np.asarray(flight.controls))
    controls = np.concatenate(controls) if controls else np.zeros((0, vehicle.num_controls))
    return TrialRecord(
        method=method,
        fidelity="rendered",
        t_f=float(t_f),
        s_nom=scenario.distance / float(t_f),
        seed=int(seed),
        replan_times=np.asarray(rec["t"]),
        pixel_error=np.asarray(rec["err"]),
        gt_pixel_error=np.asarray(rec["gt"]),
        num_matches=np.asarray(rec["matches"], int),
        num_inliers=np.asarray(rec["inliers"], int),
        num_visible=np.asarray(rec["visible"], int),
        plan_positions=np.asarray(rec["plans"]).reshape(-1, options.num_segments + 1, 3),
        times=options.control_period * np.arange(controls.shape[0] + 1),
        positions=np.concatenate(positions),
        controls=controls,
        failed=failed,
        failure_time=failure_time,
        replan_failures=replan_failures,
        goal_position=goal_true,
        replan_rotations=np.asarray(rec["rot"]),
        effort=vehicle.effort_metrics(controls),
    )
