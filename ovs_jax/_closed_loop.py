"""Closed-loop visual servoing in simulation: MPC with OVS or PBVS (paper §III).

Every ``replan_period`` (0.1 s) the controller senses, re-plans from the current
true state (attitude, velocity and rates known, as in the paper) with a warm
start, and the plan's controls are executed at 500 Hz (``control_period``) with a
force noise ``w ~ N(0, σ² I)`` (σ = 1 N) through the RK4 dynamics.

Two fidelities share the planning and execution code of this module:

* ``rendered`` (:func:`run_rendered_trial`): the camera view and depth are
  rendered (:mod:`ovs_jax._render`), the goal pose and the feature
  correspondences come from OpenCV features + the 4-DoF RANSAC PnP
  (:func:`ovs_jax.estimate_goal_pose`) — the paper's setup. A Python loop around
  jitted pieces.
* ``ideal`` (:func:`run_ideal_trials`): no images; the features are the
  ground-truth projections of the goal-image landmarks that are in the field of
  view, the goal pose is the true one. Fully jitted: a ``lax.scan`` over
  re-plans, ``vmap``-ped over trials (speeds × methods × seeds), optionally
  sharded over all JAX devices.

Planning frame. The goal pose and feature points estimated in the current body's
gravity-aligned frame G are moved into the world frame with the true current
position and heading before planning. The cost is invariant to a rotation about
gravity plus a translation, so this is the same plan as one made in G; it only
lets consecutive plans share a frame for warm starts.

Horizon. A re-plan at time t plans over ``max(t_f - t, min_horizon)`` seconds:
the original deadline while it lasts, then a receding floor (1 s) to settle.

Stopping and failure (DESIGN.md §6). A trial stops when the vehicle is within
``goal_tolerance`` of the goal and slower than ``speed_tolerance``, or at
``t_f + margin``. It fails when a re-plan has fewer than ``min_features``
features (RANSAC inliers when rendered; landmarks in view when ideal) or the
vehicle's altitude drops below ``ground_clearance``. A re-plan whose solve is
non-finite keeps flying the last good plan (counted in ``replan_failures``).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _bezier as bz
from ._camera import Camera, in_view, project_points
from ._cost import Weights
from ._quadrotor import QuadrotorParams, State, flat_to_state_and_controls, rk4_step
from ._rotations import yaw_rotation
from ._solver import SolverOptions, SolverStatus
from ._trajectory import FLAT_ORDER, HoverGoal, Trajectory, _core, _Static
from ._validation import as_float_array, check_int, check_positive


@dataclasses.dataclass(frozen=True)
class MPCOptions:
    """Configuration of the closed loop (static: hashable, a jit cache key).

    Attributes:
      replan_period: re-plan interval [s] (paper: 10 Hz).
      control_period: control/integration step [s] (paper: 500 Hz); must divide
        ``replan_period``.
      force_noise_std: σ of the external force noise [N] (paper: 1 N).
      margin: a trial runs at most ``t_f + margin`` [s].
      min_horizon: floor of the re-planning horizon [s].
      cold_iterations, warm_iterations: Gauss–Newton caps of the first plan and
        of warm-started re-plans.
      rtol: relative cost-decrease tolerance of the solver.
      goal_tolerance, speed_tolerance: convergence: ``|p - p_f| <`` [m] and
        ``|v| <`` [m/s].
      min_features: failure below this many features at a re-plan (DESIGN.md §6: 8).
      ground_clearance: failure when the altitude drops below this [m].
      max_features: features passed to the planner per re-plan (a random subset
        of the inliers when there are more; padded slots are masked).
      num_control_points, num_segments: n_k and N of the plans (paper: 20, 64).
    """

    replan_period: float = 0.1
    control_period: float = 0.002
    force_noise_std: float = 1.0
    margin: float = 1.0
    min_horizon: float = 1.0
    cold_iterations: int = 50
    warm_iterations: int = 10
    rtol: float = 1e-3
    goal_tolerance: float = 0.1
    speed_tolerance: float = 0.1
    min_features: int = 8
    ground_clearance: float = 0.05
    max_features: int = 100
    num_control_points: int = 20
    num_segments: int = 64

    def __post_init__(self):
        for name in (
            "replan_period",
            "control_period",
            "min_horizon",
            "goal_tolerance",
            "speed_tolerance",
        ):
            check_positive(getattr(self, name), f"MPCOptions.{name}")
        for name in ("force_noise_std", "margin"):
            check_positive(getattr(self, name), f"MPCOptions.{name}", allow_zero=True)
        ratio = self.replan_period / self.control_period
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError(
                f"MPCOptions.control_period ({self.control_period}) must divide "
                f"replan_period ({self.replan_period})"
            )
        check_int(self.min_features, "MPCOptions.min_features", minimum=1)
        check_int(self.max_features, "MPCOptions.max_features", minimum=1)
        check_int(self.cold_iterations, "MPCOptions.cold_iterations", minimum=1)
        check_int(self.warm_iterations, "MPCOptions.warm_iterations", minimum=1)

    @property
    def steps_per_replan(self) -> int:
        """Control steps between re-plans (50 at 10 Hz / 500 Hz)."""
        return round(self.replan_period / self.control_period)

    def num_replans(self, t_f: float) -> int:
        """Re-plans of a trial that runs its full ``t_f + margin``."""
        return math.ceil((float(t_f) + self.margin) / self.replan_period - 1e-9) + 1

    def static(self, warm: bool) -> _Static:
        """The solver's static configuration for a cold or warm-started plan."""
        opts = SolverOptions(
            max_iterations=self.warm_iterations if warm else self.cold_iterations, rtol=self.rtol
        )
        spec = bz.BezierSpec(self.num_control_points, 3, 4)
        return _Static(spec, self.num_segments, opts, warm, True, 1e-3)


@dataclasses.dataclass(frozen=True)
class Scenario:
    """Where a trial flies: start state, goal pose, camera and vehicle.

    ``Scenario.default()`` is DESIGN.md §6: start (0, 0, 2) m at rest with yaw 0,
    goal (8, 2, 2) m with yaw 0, the 640×480 60° front camera, m = 0.5 kg.
    """

    start: State
    goal: HoverGoal
    camera: Camera
    params: QuadrotorParams

    @classmethod
    def default(cls) -> Scenario:
        """The default scenario of DESIGN.md §6."""
        return cls(
            State.at_rest([0.0, 0.0, 2.0], 0.0),
            HoverGoal(np.array([8.0, 2.0, 2.0]), 0.0),
            Camera.default(),
            QuadrotorParams(),
        )

    @property
    def distance(self) -> float:
        """Straight-line start–goal distance ``|Δp|`` [m] (``s_nom = |Δp| / t_f``)."""
        return float(np.linalg.norm(np.asarray(self.goal.position) - self.start.position))


class Landmarks(NamedTuple):
    """Goal-image landmarks: keypoints of the goal image with known 3D positions.

    Attributes:
      points: ``(M, 3)`` world positions [m].
      goal_pixels: ``(M, 2)`` their pixels in the goal image.
    """

    points: np.ndarray
    goal_pixels: np.ndarray


def goal_landmarks(
    goal_image, goal_depth, scenario: Scenario, *, max_landmarks: int = 100, detector="sift"
) -> Landmarks:
    """Landmarks from the goal view: the ``max_landmarks`` strongest keypoints of the
    goal image with a valid depth, back-projected into the world with the goal pose,
    ``P = p_f + R_f R_BC K⁻¹ (u, v, 1) Z``.

    Used for the ground-truth image error (both fidelities) and as the features of
    the ideal fidelity. Raises ``ValueError`` when fewer than 8 remain.
    """
    from ._vision import _detector, backproject_depth, to_gray_uint8

    check_int(max_landmarks, "max_landmarks", minimum=1)
    gray = to_gray_uint8(np.asarray(goal_image), "goal_image")
    det, _ = _detector(detector, None)
    kps = sorted(det.detect(gray, None), key=lambda k: -k.response)
    pix = np.array([k.pt for k in kps], dtype=np.float64).reshape(-1, 2)
    pts_c, valid = backproject_depth(scenario.camera, pix, np.asarray(goal_depth))
    pix, pts_c = pix[valid], pts_c[valid]
    # Keep distinct locations (SIFT reports several orientations at one point).
    _, first = np.unique(np.round(pix, 1), axis=0, return_index=True)
    keep = np.sort(first)[:max_landmarks]
    if keep.size < 8:
        raise ValueError(f"the goal image has only {keep.size} landmarks with valid depth (< 8)")
    r_wc = np.asarray(yaw_rotation(float(scenario.goal.yaw)) @ scenario.camera.body_to_camera)
    points = np.asarray(scenario.goal.position) + pts_c[keep] @ r_wc.T
    return Landmarks(points, pix[keep])


# ----------------------------------------------------------------------------- pure pieces


class Sensed(NamedTuple):
    """Ground-truth view of the landmarks from a pose (see :func:`landmark_view`)."""

    pixels: jax.Array  # (M, 2), NaN where behind
    visible: jax.Array  # (M,) bool
    count: jax.Array  # () int
    error: jax.Array  # () mean |pixel - goal pixel| over visible (NaN if none)


def landmark_view(camera: Camera, landmarks_points, goal_pixels, position, rotation) -> Sensed:
    """Project the landmarks into the true camera: in-view mask and the
    ground-truth image error ``mean_{i visible} |P(x, P_i) - p_i|``.
    ``(M, 3), (M, 2), (3,), (3, 3) -> Sensed``; jittable."""
    proj = project_points(camera, landmarks_points, position, rotation, near=0.1)
    pix = proj.pixels
    visible = in_view(camera, pix, proj.depth)
    count = jnp.sum(visible)
    dist = jnp.where(visible, jnp.linalg.norm(jnp.nan_to_num(pix) - goal_pixels, axis=-1), 0.0)
    error = jnp.where(count > 0, jnp.sum(dist) / jnp.maximum(count, 1), jnp.nan)
    return Sensed(pix, visible, count, error)


def _start_rates(plan: Trajectory, age):
    """Thrust T and the control-dependent start derivatives (Ṫ, γ̈, γ⃛) of a plan at
    time ``age`` (zero rates past its t_f, where it hovers)."""
    flat = bz.evaluate_held(plan.control_points, jnp.asarray(age)[None], plan.t_f, 3)[:, 0]
    f = plan.params.mass * (flat[2, :3] - plan.params.gravity_vector)
    thrust = jnp.linalg.norm(f)
    rates = jnp.stack([plan.params.mass * jnp.dot(f, flat[3, :3]) / thrust, flat[2, 3], flat[3, 3]])
    return thrust, rates


def plan_step(
    state: State,
    goal_position,
    goal_yaw,
    points,
    goal_pixels,
    mask,
    camera: Camera,
    horizon,
    weights: Weights,
    params: QuadrotorParams,
    previous: Trajectory | None,
    age,
    options: MPCOptions,
) -> Trajectory:
    """One (re-)plan from ``state`` (pure, jittable): cold when ``previous`` is None,
    else warm-started from ``previous`` shifted by ``age`` [s], with the start thrust
    and the control-dependent derivatives (Ṫ, γ̈, γ⃛) continuous with what
    ``previous`` commands at ``age``."""
    dtype = state.position.dtype
    if previous is None:
        thrust = params.mass * params.gravity / state.rotation[2, 2]
        rate = jnp.zeros((3,), dtype)
        init = (
            jnp.zeros((options.num_control_points, 4), dtype),
            jnp.ones((), dtype),
            jnp.zeros((), dtype),
        )
    else:
        thrust, rate = _start_rates(previous, age)
        init = (previous.control_points, previous.t_f, age)
    args = (
        state.position,
        state.velocity,
        state.rotation,
        state.angular_velocity,
        jnp.asarray(thrust, dtype),
        jnp.asarray(rate, dtype),
        goal_position,
        goal_yaw,
        points,
        goal_pixels,
        mask,
        camera,
        horizon,
        weights,
        params,
        *init,
    )
    plan = _core(*args, config=options.static(previous is not None))
    # Same pytree shapes for cold and warm plans (the MPC loop carries either):
    # cost_history padded with its final value to cold_iterations + 1 entries.
    hist = plan.info.cost_history
    pad = max(options.cold_iterations, options.warm_iterations) + 1 - hist.shape[0]
    hist = jnp.concatenate([hist, jnp.repeat(hist[-1:], pad)])
    return dataclasses.replace(plan, info=dataclasses.replace(plan.info, cost_history=hist))


class Flight(NamedTuple):
    """One re-plan interval flown (see :func:`execute_plan`)."""

    state: State  # the state at the end
    positions: jax.Array  # (S, 3) positions after each control step
    thrust: jax.Array  # (S,) applied thrust
    torque: jax.Array  # (S, 3) applied torques


def execute_plan(state: State, plan: Trajectory, age, key, options: MPCOptions) -> Flight:
    """Fly ``plan`` from its time ``age`` for one re-plan period: S = steps_per_replan
    RK4 steps of ``control_period`` with the plan's controls at the stage times
    (t, t + dt/2, t + dt) and a force ``w_k ~ N(0, σ² I)`` held over each step."""
    s, dt = options.steps_per_replan, options.control_period
    dtype = state.position.dtype
    t = age + dt * jnp.arange(2 * s + 1, dtype=dtype) / 2.0
    flat = jnp.moveaxis(bz.evaluate_held(plan.control_points, t, plan.t_f, FLAT_ORDER), 0, 1)
    # flat: (2S+1, 5, 4)
    _, thrust, torque = flat_to_state_and_controls(flat, plan.params)
    u = jnp.concatenate([torque, thrust[:, None]], -1)  # (2S+1, 4)
    stages = jnp.stack([u[0:-1:2], u[1::2], u[2::2]], 1)  # (S, 3, 4)
    forces = options.force_noise_std * jax.random.normal(key, (s, 3), dtype)

    def step(x, inputs):
        uk, fk = inputs
        x1 = rk4_step(x, uk, dt, plan.params, fk)
        return x1, x1.position

    final, positions = jax.lax.scan(step, state, (stages, forces))
    return Flight(final, positions, stages[:, 0, 3], stages[:, 0, :3])


def _tree_where(cond, a, b):
    return jax.tree_util.tree_map(lambda x, y: jnp.where(cond, x, y), a, b)


def _plan_ok(plan: Trajectory):
    return (plan.info.status != SolverStatus.NONFINITE) & jnp.all(jnp.isfinite(plan.control_points))


def _stop_flags(state: State, goal_position, t, t_f, options: MPCOptions):
    """(converged, timed out, crashed) at a re-plan instant."""
    near = (jnp.linalg.norm(state.position - goal_position) < options.goal_tolerance) & (
        jnp.linalg.norm(state.velocity) < options.speed_tolerance
    )
    timeout = t >= t_f + options.margin - 1e-9
    crashed = state.position[2] < options.ground_clearance
    return near, timeout, crashed


# ----------------------------------------------------------------------------- ideal


class IdealTrace(NamedTuple):
    """Per-trial arrays of the jitted ideal loop (leading dims: trials, re-plans)."""

    time: jax.Array  # (R,) re-plan times
    active: jax.Array  # (R,) the vehicle was flying the interval after this re-plan
    error: jax.Array  # (R,) ground-truth image error at the re-plan (NaN if none)
    count: jax.Array  # (R,) landmarks in view
    positions: jax.Array  # (R, S, 3) flown positions
    thrust: jax.Array  # (R, S)
    torque: jax.Array  # (R, S, 3)
    plan_positions: jax.Array  # (R, N+1, 3) each re-plan's planned path
    replan_ok: jax.Array  # (R,)
    rotation: jax.Array  # (R, 3, 3) attitude at each re-plan
    failed: jax.Array  # ()
    failure_time: jax.Array  # () (NaN when not failed)
    final_position: jax.Array  # (3,)
    start_position: jax.Array  # (3,)


def _ideal_trial(t_f, weights, key, fixed, *, options: MPCOptions, num_replans: int):
    """One ideal-fidelity trial (no batch dims). ``fixed``: (start, goal position, goal
    yaw, landmark points, goal pixels, camera, params)."""
    start, goal_p, goal_yaw, pts, gpix, camera, params = fixed

    def replan(state, visible, horizon, previous, age):
        mask = visible.astype(pts.dtype)
        return plan_step(
            state,
            goal_p,
            goal_yaw,
            pts,
            gpix,
            mask,
            camera,
            horizon,
            weights,
            params,
            previous,
            age,
            options,
        )

    sensed0 = landmark_view(camera, pts, gpix, start.position, start.rotation)
    plan0 = replan(start, sensed0.visible, t_f, None, 0.0)
    nan = jnp.full((), jnp.nan, pts.dtype)

    def body(carry, i):
        state, plan, age, active, failed, fail_t = carry
        t = i * options.replan_period
        seen = landmark_view(camera, pts, gpix, state.position, state.rotation)
        near, timeout, crashed = _stop_flags(state, goal_p, t, t_f, options)
        fail_now = active & ((seen.count < options.min_features) | crashed)
        flying = active & ~(fail_now | near | timeout)
        horizon = jnp.maximum(t_f - t, options.min_horizon)
        new = replan(state, seen.visible, horizon, plan, age)
        ok = _plan_ok(new)
        plan = _tree_where(ok, new, plan)
        age = jnp.where(ok, 0.0, age)
        flight = execute_plan(state, plan, age, jax.random.fold_in(key, i), options)
        out = (
            t,
            flying,
            jnp.where(active, seen.error, nan),
            seen.count,
            flight.positions,
            flight.thrust,
            flight.torque,
            plan.position,
            ok,
            state.rotation,
        )
        state = _tree_where(flying, flight.state, state)
        carry = (
            state,
            plan,
            age + options.replan_period,
            flying,
            failed | fail_now,
            jnp.where(fail_now, t, fail_t),
        )
        return carry, out

    init = (start, plan0, jnp.zeros((), pts.dtype), jnp.asarray(True), jnp.asarray(False), nan)
    (state, *_, failed, fail_t), outs = jax.lax.scan(
        body, init, jnp.arange(num_replans, dtype=pts.dtype)
    )
    return IdealTrace(*outs, failed, fail_t, state.position, start.position)


def _ideal_fn(options: MPCOptions, num_replans: int, num_devices: int):
    fn = jax.vmap(
        functools.partial(_ideal_trial, options=options, num_replans=num_replans),
        in_axes=(0, 0, 0, None),
    )
    if num_devices > 1:
        from jax.sharding import Mesh, PartitionSpec

        mesh = Mesh(np.array(jax.devices()[:num_devices]), ("trials",))
        spec = PartitionSpec("trials")
        fn = jax.shard_map(
            fn,
            mesh=mesh,
            in_specs=(spec, spec, spec, PartitionSpec()),
            out_specs=spec,
            check_vma=False,  # the solver's lax.cond branches mix per-shard and replicated values
        )
    return jax.jit(fn)


def check_trial_inputs(scenario, landmarks, weights):
    """Type and shape checks shared by the trial runners (clear errors at the boundary).
    Returns the landmark points ``(M, 3)`` and goal pixels ``(M, 2)`` in JAX's default
    float."""
    if not isinstance(scenario, Scenario):
        raise TypeError(f"scenario must be an ovs_jax.Scenario, got {type(scenario).__name__}")
    if not isinstance(landmarks, Landmarks):
        raise TypeError(f"landmarks must be ovs_jax.Landmarks, got {type(landmarks).__name__}")
    pts = as_float_array(landmarks.points, "landmarks.points", (None, 3))
    gpix = as_float_array(landmarks.goal_pixels, "landmarks.goal_pixels", (pts.shape[0], 2))
    if pts.shape[0] == 0:
        raise ValueError("landmarks is empty")
    for w in weights if isinstance(weights, list | tuple) else [weights]:
        if not isinstance(w, Weights):
            raise TypeError(f"weights must be ovs_jax.Weights, got {type(w).__name__}")
    return jnp.asarray(pts), jnp.asarray(gpix)


def _stack_weights(weights: list[Weights]) -> Weights:
    leaves = [jax.tree_util.tree_leaves(w) for w in weights]
    treedef = jax.tree_util.tree_structure(weights[0])
    stacked = [jnp.stack([jnp.asarray(x[i]) for x in leaves]) for i in range(len(leaves[0]))]
    return jax.tree_util.tree_unflatten(treedef, stacked)


def run_ideal_trials(
    scenario: Scenario,
    landmarks: Landmarks,
    t_f,
    weights: list[Weights],
    seeds,
    *,
    options: MPCOptions | None = None,
    devices: int | str = 1,
    num_replans: int | None = None,
) -> IdealTrace:
    """Run B ideal-fidelity trials in one jitted, vmapped call.

    Args:
      scenario: :class:`Scenario`.
      landmarks: :class:`Landmarks` (the features; ground-truth projections).
      t_f: ``(B,)`` final times [s] (> 0).
      weights: B :class:`Weights` (OVS or ``Weights.pbvs()`` per trial).
      seeds: ``(B,)`` ints, the force-noise seeds.
      options: :class:`MPCOptions`.
      devices: 1, a device count, or ``"all"``: shard the trials over that many
        JAX devices (``jax.shard_map``; the batch is padded to a multiple).
      num_replans: scan length (default: enough for the largest t_f + margin);
        fixing it across calls avoids recompiles.

    Returns:
      :class:`IdealTrace` with leading dim B (NumPy arrays).
    """
    executable, args, b = _ideal_call(
        scenario, landmarks, t_f, weights, seeds, options, devices, num_replans
    )
    out = executable(*args)
    return jax.tree_util.tree_map(lambda a: np.asarray(a)[:b], out)


def _ideal_call(scenario, landmarks, t_f, weights, seeds, options, devices, num_replans):
    """Validate and lay out the arguments of :func:`run_ideal_trials`; returns the
    compiled executable, its arguments and the number of real (unpadded) trials."""
    options = MPCOptions() if options is None else options
    pts, gpix = check_trial_inputs(scenario, landmarks, list(weights))
    t_f = as_float_array(t_f, "t_f", (None,))
    b = t_f.shape[0]
    if b == 0:
        raise ValueError("no trials: t_f is empty")
    check_positive(t_f, "t_f")
    if len(weights) != b or len(seeds) != b:
        raise ValueError(
            f"t_f, weights and seeds must have the same length, got {b}, "
            f"{len(weights)}, {len(seeds)}"
        )
    n_dev = jax.device_count() if devices == "all" else check_int(devices, "devices", minimum=1)
    if n_dev > jax.device_count():
        raise ValueError(f"devices={n_dev} but JAX sees {jax.device_count()} device(s)")
    if num_replans is None:
        num_replans = options.num_replans(float(np.max(np.asarray(t_f))))
    pad = (-b) % n_dev
    idx = np.concatenate([np.arange(b), np.zeros(pad, int)])
    keys = jnp.stack([jax.random.PRNGKey(int(seeds[i])) for i in idx])
    w = _stack_weights([weights[i] for i in idx])
    fixed = (
        jax.tree_util.tree_map(jnp.asarray, scenario.start),
        jnp.asarray(scenario.goal.position, pts.dtype),
        jnp.asarray(scenario.goal.yaw, pts.dtype),
        pts,
        gpix,
        scenario.camera,
        scenario.params,
    )
    args = (t_f[idx], w, keys, fixed)
    return _ideal_executable(options, int(num_replans), n_dev, args), args, b


_EXECUTABLES: dict = {}


def _ideal_executable(options: MPCOptions, num_replans: int, n_dev: int, args):
    """The compiled ideal sweep for this configuration and these argument shapes
    (ahead-of-time compiled once and cached, so that compilation can be timed apart)."""
    leaves, tree = jax.tree_util.tree_flatten(args)
    avals = tuple((np.shape(a), str(getattr(a, "dtype", type(a)))) for a in leaves)
    key = (options, num_replans, n_dev, tree, avals)
    if key not in _EXECUTABLES:
        _EXECUTABLES[key] = _ideal_fn(options, num_replans, n_dev).lower(*args).compile()
    return _EXECUTABLES[key]


def compile_ideal_trials(
    scenario: Scenario,
    landmarks: Landmarks,
    num_trials: int,
    *,
    options: MPCOptions | None = None,
    devices: int | str = 1,
    num_replans: int,
) -> None:
    """Compile :func:`run_ideal_trials` for ``num_trials`` trials ahead of time (for
    timing compilation separately); later calls with these shapes reuse it."""
    n = check_int(num_trials, "num_trials", minimum=1)
    _ideal_call(
        scenario, landmarks, [1.0] * n, [Weights()] * n, [0] * n, options, devices, num_replans
    )


# ----------------------------------------------------------------------------- records


@dataclasses.dataclass
class TrialRecord:
    """What one closed-loop trial did (NumPy; both fidelities).

    Per re-plan (R entries, 10 Hz): ``replan_times``, ``pixel_error`` (the authors'
    image error: mean pixel distance of the matched pairs used for the pose, i.e.
    the RANSAC inliers; ideal: of the landmarks in view), ``gt_pixel_error``
    (goal-image landmarks projected into the true camera, mean over those in view),
    ``num_matches`` (ratio-test matches; ideal: landmarks in view),
    ``num_inliers`` (RANSAC inliers; ideal: landmarks in view), ``num_visible``
    (landmarks in view), ``plan_positions`` ``(R, N+1, 3)`` (the plan flown after
    that re-plan). Per control step (K = 500 Hz samples): ``times``,
    ``positions`` ``(K + 1, 3)`` (from the start), ``thrust`` ``(K,)``, ``torque``
    ``(K, 3)``; ``replan_rotations`` ``(R, 3, 3)``: the attitude at each re-plan.
    """

    method: str
    fidelity: str
    t_f: float
    s_nom: float
    seed: int
    replan_times: np.ndarray
    pixel_error: np.ndarray
    gt_pixel_error: np.ndarray
    num_matches: np.ndarray
    num_inliers: np.ndarray
    num_visible: np.ndarray
    plan_positions: np.ndarray
    times: np.ndarray
    positions: np.ndarray
    thrust: np.ndarray
    torque: np.ndarray
    failed: bool
    failure_time: float | None
    replan_failures: int
    goal_position: np.ndarray
    replan_rotations: np.ndarray

    def metrics(self) -> dict:
        """The ``results.json`` fields of this trial (None where a value does not exist)."""

        def stat(fn, a):
            a = np.asarray(a, float)
            a = a[np.isfinite(a)]
            return float(fn(a)) if a.size else None

        k = self.thrust.size
        return {
            "method": self.method,
            "t_f": float(self.t_f),
            "s_nom": float(self.s_nom),
            "seed": int(self.seed),
            "fidelity": self.fidelity,
            "failed": bool(self.failed),
            "failure_time": None if self.failure_time is None else float(self.failure_time),
            "avg_pixel_error": stat(np.mean, self.pixel_error),
            "max_pixel_error": stat(np.max, self.pixel_error),
            "avg_gt_pixel_error": stat(np.mean, self.gt_pixel_error),
            "max_gt_pixel_error": stat(np.max, self.gt_pixel_error),
            "rms_thrust": float(np.sqrt(np.mean(self.thrust**2))) if k else None,
            "rms_torque": float(np.sqrt(np.mean(np.sum(self.torque**2, -1)))) if k else None,
            "final_position_error": float(np.linalg.norm(self.positions[-1] - self.goal_position)),
            "duration": float(self.times[-1]),
            "replan_failures": int(self.replan_failures),
        }


def records_from_ideal(
    trace: IdealTrace, methods, t_f, seeds, scenario: Scenario, options: MPCOptions
) -> list[TrialRecord]:
    """Split a batched :class:`IdealTrace` into per-trial :class:`TrialRecord` s (the
    intervals after the trial stopped are dropped)."""
    out = []
    s = options.steps_per_replan
    for b in range(len(methods)):
        active = np.asarray(trace.active[b], bool)
        n_fly = int(active.sum())  # flying intervals are a prefix
        # re-plans that happened: the flying ones plus the one at which it stopped
        n_rep = min(n_fly + 1, active.size)
        err = np.asarray(trace.error[b][:n_rep], float)
        count = np.asarray(trace.count[b][:n_rep], int)
        pos = np.concatenate(
            [trace.start_position[b][None], trace.positions[b][:n_fly].reshape(-1, 3)]
        )
        failed = bool(trace.failed[b])
        out.append(
            TrialRecord(
                method=methods[b],
                fidelity="ideal",
                t_f=float(t_f[b]),
                s_nom=scenario.distance / float(t_f[b]),
                seed=int(seeds[b]),
                replan_times=np.asarray(trace.time[b][:n_rep], float),
                pixel_error=err,
                gt_pixel_error=err.copy(),
                num_matches=count,
                num_inliers=count.copy(),
                num_visible=count.copy(),
                plan_positions=np.asarray(trace.plan_positions[b][:n_fly]),
                times=options.control_period * np.arange(n_fly * s + 1),
                positions=pos,
                thrust=np.asarray(trace.thrust[b][:n_fly]).reshape(-1),
                torque=np.asarray(trace.torque[b][:n_fly]).reshape(-1, 3),
                failed=failed,
                failure_time=float(trace.failure_time[b]) if failed else None,
                replan_failures=int((~np.asarray(trace.replan_ok[b][:n_fly], bool)).sum()),
                goal_position=np.asarray(scenario.goal.position, float),
                replan_rotations=np.asarray(trace.rotation[b][:n_rep]),
            )
        )
    return out


# ----------------------------------------------------------------------------- rendered


class ReplanEvent(NamedTuple):
    """Passed to the ``observer`` of :func:`run_rendered_trial` at every re-plan."""

    index: int
    time: float
    state: State
    image: np.ndarray  # (H, W, 3) BGR current view
    pose: object  # GoalPose
    plan: Trajectory | None  # the plan flown from here (None when the trial stops)
    gt_pixel_error: float
    stopped: str | None  # None, "converged", "timeout" or "failed"


_plan_jit = jax.jit(plan_step, static_argnames=("options",))
_execute_jit = jax.jit(execute_plan, static_argnames=("options",))
_landmark_view_jit = jax.jit(landmark_view)


def _yaw_roll_pitch(r: np.ndarray):
    """Heading, roll and pitch of ``R_WB = Rz(ψ) Ry(θ) Rx(φ)``."""
    yaw = math.atan2(r[1, 0], r[0, 0])
    r_gb = np.asarray(yaw_rotation(-yaw)) @ r
    pitch = math.asin(float(np.clip(-r_gb[2, 0], -1.0, 1.0)))
    roll = math.atan2(r_gb[2, 1], r_gb[2, 2])
    return yaw, roll, pitch


class Renderer:
    """Float32 renderer of a scene for the closed loop (``__call__(position, rotation)``
    → :class:`~ovs_jax._render.Render` as NumPy)."""

    def __init__(self, scene, camera: Camera):
        from ._render import render_jit, scene_arrays
        from ._scene import Scene

        if not isinstance(scene, Scene):
            raise TypeError(f"scene must be an ovs_jax.Scene, got {type(scene).__name__}")
        self._scene = scene_arrays(scene, jnp.float32)
        self._camera = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float32), camera)
        self._render = render_jit

    def __call__(self, position, rotation):
        out = self._render(
            self._scene,
            self._camera,
            jnp.asarray(position, jnp.float32),
            jnp.asarray(rotation, jnp.float32),
        )
        return jax.tree_util.tree_map(np.asarray, out)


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
):
    """Render the true view of the pose (``position`` ``(3,)``, ``rotation`` ``(3, 3)``)
    and estimate the goal pose from it (roll and pitch from the true attitude, as from
    an IMU). Returns ``(view, pose, error)`` with
    ``error`` the authors' image error: the mean pixel distance of the inlier pairs
    (NaN without inliers)."""
    from ._goal_pose import estimate_goal_pose

    r = np.asarray(rotation)
    view = renderer(np.asarray(position), r)
    _, roll, pitch = _yaw_roll_pitch(r)
    pose = estimate_goal_pose(
        view.bgr,
        view.depth,
        goal_image,
        camera,
        roll=roll,
        pitch=pitch,
        detector=detector,
        max_features=max_features,
        min_inliers=min_inliers,
        seed=seed,
    )
    error = (
        float(np.mean(np.linalg.norm(pose.pixels - pose.goal_pixels, axis=-1)))
        if pose.num_inliers > 0 and pose.pixels.shape[0] > 0
        else float("nan")
    )
    return view, pose, error


def pose_in_world(pose, state: State):
    """A :class:`~ovs_jax.GoalPose` (frame G of ``state``) moved into the world with the
    state's position and heading: ``(goal position (3,), goal yaw, points (K, 3),
    goal pixels (K, 2))``."""
    p = np.asarray(state.position)
    yaw = _yaw_roll_pitch(np.asarray(state.rotation))[0]
    rot_g = np.asarray(yaw_rotation(yaw))
    return (
        p + rot_g @ pose.position,
        yaw + pose.yaw,
        p + pose.points_world @ rot_g.T,
        pose.goal_pixels,
    )


def plan_from_host(
    state,
    goal_position,
    goal_yaw,
    points,
    goal_pixels,
    mask,
    camera,
    horizon,
    weights,
    params,
    previous,
    age,
    options: MPCOptions,
) -> Trajectory:
    """:func:`plan_step` (jitted) on host values, converted to JAX's default float."""
    dtype = jnp.result_type(float)
    f = functools.partial(jnp.asarray, dtype=dtype)
    return _plan_jit(
        state,
        f(goal_position),
        f(goal_yaw),
        f(points),
        f(goal_pixels),
        f(mask),
        camera,
        f(horizon),
        weights,
        params,
        previous,
        f(age),
        options=options,
    )


def run_rendered_trial(
    scenario: Scenario,
    renderer: Renderer,
    goal_image,
    landmarks: Landmarks,
    t_f: float,
    weights: Weights,
    seed: int,
    *,
    method: str = "ovs",
    options: MPCOptions | None = None,
    detector: str = "sift",
    max_features: int | None = 1000,
    observer=None,
) -> TrialRecord:
    """One rendered-fidelity closed-loop trial (the paper's setup).

    Every re-plan: render the true view + depth, :func:`ovs_jax.estimate_goal_pose`
    against ``goal_image`` (roll/pitch from the true attitude, as from an IMU),
    move the goal and inlier points into the world with the true pose, re-plan
    (warm), fly one period. ``observer(ReplanEvent)`` is called at every re-plan
    (e.g. a Rerun logger); it sees host data only. ``goal_image`` may be its
    :class:`~ovs_jax.ImageFeatures` (described once); ``detector`` and
    ``max_features`` (keypoints per image, default 1000 to bound the matching
    time) go to :func:`ovs_jax.estimate_goal_pose`.

    Returns:
      :class:`TrialRecord` (a lost trial is recorded as failed, never raised).
    """
    from ._vision import ImageFeatures, describe_image

    options = MPCOptions() if options is None else options
    check_positive(t_f, "t_f")
    lm_pts, lm_pix = check_trial_inputs(scenario, landmarks, weights)
    if not isinstance(renderer, Renderer):
        raise TypeError(f"renderer must be an ovs_jax.Renderer, got {type(renderer).__name__}")
    if not isinstance(goal_image, ImageFeatures):
        goal_image = describe_image(goal_image, detector=detector, max_features=max_features)
    camera, params = scenario.camera, scenario.params
    dtype = jnp.result_type(float)
    state = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), scenario.start)
    goal_true = np.asarray(scenario.goal.position, float)
    key = jax.random.PRNGKey(int(seed))
    rng = np.random.default_rng(int(seed))
    m_max = options.max_features
    plan, age = None, 0.0
    rec = dict(t=[], err=[], gt=[], matches=[], inliers=[], visible=[], plans=[], rot=[])
    positions = [np.asarray(state.position)[None]]
    thrusts, torques = [np.zeros(0)], [np.zeros((0, 3))]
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
        )
        seen = _landmark_view_jit(camera, lm_pts, lm_pix, state.position, state.rotation)
        rec["t"].append(t)
        rec["rot"].append(np.asarray(state.rotation))
        rec["err"].append(err)
        rec["gt"].append(float(seen.error))
        rec["matches"].append(pose.num_matches)
        rec["inliers"].append(pose.num_inliers)
        rec["visible"].append(int(seen.count))
        near, timeout, crashed = (
            bool(f) for f in _stop_flags(state, jnp.asarray(goal_true, dtype), t, t_f, options)
        )
        stopped = None
        if pose.num_inliers < options.min_features or crashed:
            failed, failure_time, stopped = True, t, "failed"
        elif near:
            stopped = "converged"
        elif timeout:
            stopped = "timeout"
        if stopped is None and pose.ok:
            goal_p, goal_yaw, pts, gpix = pose_in_world(pose, state)
            if pts.shape[0] > m_max:
                pick = np.sort(rng.choice(pts.shape[0], m_max, replace=False))
                pts, gpix = pts[pick], gpix[pick]
            mask = np.zeros(m_max)
            mask[: pts.shape[0]] = 1.0
            pts = np.concatenate([pts, np.zeros((m_max - pts.shape[0], 3))])
            gpix = np.concatenate([gpix, np.zeros((m_max - gpix.shape[0], 2))])
            horizon = max(t_f - t, options.min_horizon)
            new = plan_from_host(
                state,
                goal_p,
                goal_yaw,
                pts,
                gpix,
                mask,
                camera,
                horizon,
                weights,
                params,
                plan,
                age,
                options,
            )
            if bool(_plan_ok(new)):
                plan, age = new, 0.0
            else:
                replan_failures += 1
        elif stopped is None:
            replan_failures += 1
        if stopped is None and plan is None:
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
        rec["plans"].append(np.asarray(plan.position))
        flight = _execute_jit(
            state, plan, jnp.asarray(age, dtype), jax.random.fold_in(key, i), options=options
        )
        state = flight.state
        age += options.replan_period
        positions.append(np.asarray(flight.positions))
        thrusts.append(np.asarray(flight.thrust))
        torques.append(np.asarray(flight.torque))
    thrust = np.concatenate(thrusts)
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
        times=options.control_period * np.arange(thrust.size + 1),
        positions=np.concatenate(positions),
        thrust=thrust,
        torque=np.concatenate(torques),
        failed=failed,
        failure_time=failure_time,
        replan_failures=replan_failures,
        goal_position=goal_true,
        replan_rotations=np.asarray(rec["rot"]),
    )
