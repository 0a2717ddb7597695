"""The streaming servo: "this image, this depth, this state estimate, now" in, what to
fly out — the closed loop of the simulator with the vehicle in place of the
simulated flight, and what the rendered loop itself calls at every frame.

:class:`Servo` is built once from the goal image, the camera and the vehicle, and
compiles its programs at construction (a synthetic first tick), so the first real
tick does not compile. Each :meth:`Servo.tick` measures the goal pose as the rendered
loop does (:func:`~ovs_jax.simulation.measurement.measure_image`: features, ratio test,
depth back-projection, the 4-DoF RANSAC PnP), packs the frame as the loop does
(:func:`~ovs_jax.simulation.measurement.pack_frame`), and decides which plan flies with
the loop's own MPC rule (:meth:`~ovs_jax.simulation.controllers.MPCController.decide`:
a warm re-plan over ``max(t_f - t, min_horizon)``, kept only when it is ok). The
rendered loop's OVS and PBVS trials (:func:`~ovs_jax.simulation.rendered.fly_rendered`)
hand every rendered image to a servo and fly the plan of its tick in simulation, so
what the sweeps test is what a vehicle flies (:meth:`Servo.setpoint`).

A re-plan that is not ok (no goal pose, a failed or infeasible solve) or that ends
after the tick's deadline (default: the re-plan period) is not flown: the previous
plan goes on, and the tick says why.

On a vehicle a re-plan is ready some time after its frame. ``latency`` says when it
starts: at the frame's time ``t`` (0, the simulator's and a replay's rule), at ``t +
L`` for a fixed lead ``L`` [s], or (``"measured"``) at ``t`` plus the median of the
last five ticks' durations, and the first plan when it is ready (the vehicle holds
its start until then). A plan starting at ``t + L`` starts from the state predicted
there: the flown plan's (``replan_from="reference"``) or the estimate moved on at its
velocity. Setpoints come from the plan being flown at any
time and rate (:meth:`Servo.setpoint`; past its end the plan hovers at its goal).
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import math
import statistics
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..compilation import jit
from ..geometry.camera import Camera, project_points
from ..geometry.rotations import yaw_rotation
from ..perception.features import DETECTORS, ImageFeatures, describe_image
from ..perception.goal_pose import GoalPose, gravity_camera_rotation
from ..perception.pnp import padded_sizes, solve_pnp_4dof
from ..planning import bezier as bz
from ..planning.constraints import check_constraints, violated_at
from ..planning.optimize import check_planner_constants
from ..planning.problem import Features
from ..planning.setpoints import Setpoint, sample_plan, setpoint_from_flat
from ..planning.solver import SolverStatus
from ..planning.trajectory import Trajectory
from ..validation import check_positive, default_float
from ..vehicles.defaults import default_vehicle
from ..vehicles.state import HoverGoal, State
from .controllers import controller_for
from .loop import Frame, TrialScene
from .measurement import FrontEnd, measure_image, pack_frame, yaw_roll_pitch
from .mpc import cast_leaves, plan_ok
from .options import MPCOptions, options_for_fidelity
from .sensing import SensorErrors

__all__ = [
    "GOAL_JUMP_PATIENCE",
    "Servo",
    "ServoTick",
]

GOAL_JUMP_PATIENCE = 3
"""Goal poses in a row beyond ``Servo(goal_jump=...)`` after which the new goal is
taken (:class:`Servo`)."""
MEASURED_TICKS = 5
"""Ticks whose median duration is ``Servo(latency="measured")``'s lead."""


class ServoTick(NamedTuple):
    """What one :meth:`Servo.tick` did.

    Attributes:
      setpoint: the :class:`Setpoint` at the tick's time (None before the first plan).
      plan: the newest :class:`~ovs_jax.planning.Trajectory` to fly (None before the
        first plan); ``plan_time``: when it starts [s] (after ``t`` with a lead:
        ``Servo(latency=...)``).
      replanned: whether this tick's plan is flown from now.
      reason: why not (None when it is): ``"no goal pose (...)"``, ``"implausible goal
        pose: ..."`` (``goal_jump``), ``"re-plan not ok (STATUS)"`` or ``"late: ... s
        past the deadline"``.
      status: the re-plan's :class:`~ovs_jax.planning.SolverStatus`.
      pose: the measured :class:`~ovs_jax.perception.GoalPose` (in the frame G of the
        state given).
      timing: ``{"sense_s", "plan_s", "total_s"}`` wall times of the tick.
      frame: the measurement as the loop reads it
        (:class:`~ovs_jax.simulation.loop.Frame`, its ``truth`` None).
      decision: the plan the loop's MPC rule keeps at this tick
        (:meth:`~ovs_jax.simulation.controllers.MPCController.decide`: the re-plan
        when it is ok, else the plan before it; at the first tick the cold plan,
        flown or not, NaN without a goal pose). The rendered loop flies ``plan``, or
        this one (which cannot fly: the trial fails) while there is no plan.
    """

    setpoint: Setpoint | None
    plan: Trajectory | None
    plan_time: float | None
    replanned: bool
    reason: str | None
    status: SolverStatus
    pose: GoalPose
    timing: dict
    frame: Frame | None = None
    decision: Trajectory | None = None


@functools.partial(jit, static_argnames=("num_replans",))
def _cold_start(t_f, frame, fixed, camera, weights, options, *, num_replans=0):
    """The MPC's first carry (its cold plan over ``t_f``), as the loop's frame 0."""
    ctl = controller_for("mpc", weights, options, num_replans)
    return ctl.start(t_f, frame, fixed, camera, jax.random.PRNGKey(0))


@jit
def _decide(carry, state, frame, i, t, t_f, fixed, camera, weights, options):
    """The loop's MPC decision at frame ``i`` (:meth:`MPCController.decide`)."""
    return controller_for("mpc", weights, options).decide(
        carry, state, frame, i, t, t_f, fixed, camera
    )


class Servo:
    """Visual servoing of a vehicle to the view of a goal image, one camera frame at a
    time (module docstring).

    Args:
      goal_image: the goal view, ``(H, W, 3)`` BGR or ``(H, W)`` gray ``uint8`` (the
        camera's size), or its :class:`~ovs_jax.perception.ImageFeatures`.
      camera: the :class:`~ovs_jax.Camera` of every image.
      t_f: when the vehicle should arrive [s after the first tick] (> 0).
      vehicle: the :class:`~ovs_jax.vehicles.FlatVehicle` (default: the quadrotor).
      weights: its cost weights (default: OVS's; H = 0: PBVS).
      options: the loop's :class:`~ovs_jax.MPCOptions` (default: the rendered loop's,
        re-plans to convergence: :meth:`~ovs_jax.MPCOptions.for_fidelity`); its hard
        ``constraints`` hold in every plan (``(MinAltitude(0.5),)``: z(t) >= 0.5 m in
        the state's frame), a re-plan from a start that violates one says so.
      detector, max_features: the OpenCV front end (as the rendered fidelity's).
      deadline: a re-plan that ends more than this after its tick started is not
        flown [s] (default the re-plan period; ``math.inf``: never late).
      seed: the RANSAC and feature-subset streams (the rendered trial's of that seed).
      warm_up: compile at construction (a synthetic tick; False: at the first tick).
      goal_jump: a goal pose whose goal (in the planning frame) lies more than this
        [m] from the last one flown is not flown (a RANSAC consensus on wrong
        matches); after :data:`GOAL_JUMP_PATIENCE` such poses in a row the new goal is
        taken (the old one was wrong). None (the default, as the simulator's loop):
        every goal pose is taken.
      replan_from: where a re-plan starts: ``"state"`` (the estimate, as the
        simulator's loop, which flies the plan's controls) or ``"reference"`` (the
        flown plan's state at the tick, for a vehicle whose own controller tracks the
        setpoints: its tracking error is not fed back into the plan), falling back to
        the estimate when it is more than ``reset_distance`` [m] from the reference
        or its attitude more than ``reset_angle`` [rad] from the reference's (45°: a
        reference the vehicle cannot be flying, such as one that asks for a thrust
        pointing down, whose heading reads half a turn off).
      converged_only: fly only re-plans that converged (not those stopped at the
        iteration cap, which over a short horizon can swing the heading by turns;
        False, the simulator's rule: every ok re-plan).
      latency: when a re-plan starts after its frame's time (module docstring): 0
        (the default: at the frame), a lead [s] >= 0, or ``"measured"`` (the median
        of the last :data:`MEASURED_TICKS` ticks' durations, the re-plan period before
        the first; the first plan starts when it is ready: for a caller whose ``t``
        is the wall clock in seconds, as :func:`~ovs_jax.robot.mavlink.fly_offboard`'s).
      errors: simulated :class:`~ovs_jax.SensorErrors` of the front end (the pixel
        noise on the matched pixels, the relative depth noise on every depth; the
        rendered loop's); None, as on a vehicle: the images as they come.

    Raises:
      TypeError, ValueError: a bad argument, named; a goal image of another size than
      the camera's, or with fewer features than ``options.min_features``.
    """

    def __init__(
        self,
        goal_image,
        camera: Camera,
        *,
        t_f: float,
        vehicle=None,
        weights=None,
        options: MPCOptions | None = None,
        detector: str = "sift",
        max_features: int | None = 1000,
        deadline: float | None = None,
        seed: int = 0,
        warm_up: bool = True,
        replan_from: str = "state",
        reset_distance: float = 0.5,
        reset_angle: float = math.pi / 4,
        goal_jump: float | None = None,
        latency: float | str = 0.0,
        converged_only: bool = False,
        errors: SensorErrors | None = None,
    ):
        vehicle = default_vehicle() if vehicle is None else vehicle
        weights = check_planner_constants(camera, vehicle, weights)
        options = options_for_fidelity("rendered") if options is None else options
        if not isinstance(options, MPCOptions):
            raise TypeError(f"options must be an ovs_jax.MPCOptions, got {type(options).__name__}")
        try:
            check_constraints(options.constraints, vehicle)
        except (TypeError, ValueError) as exc:
            raise type(exc)(f"options.constraints: {exc}") from None
        check_positive(t_f, "t_f")
        if detector not in DETECTORS:
            raise ValueError(f"detector must be one of {DETECTORS}, got {detector!r}")
        deadline = options.replan_period if deadline is None else deadline
        if not (isinstance(deadline, int | float) and deadline >= 0 and not math.isnan(deadline)):
            raise ValueError(
                f"deadline must be a time >= 0 [s] (inf: never late), got {deadline!r}"
            )
        self.camera = camera  # what every image, the goal's included, is checked against
        if not isinstance(goal_image, ImageFeatures):
            self._check_image(goal_image, "goal_image")
            goal_image = describe_image(goal_image, detector=detector, max_features=max_features)
        if goal_image.descriptors.shape[0] < options.min_features:
            raise ValueError(
                f"the goal image has {goal_image.descriptors.shape[0]} features, fewer than "
                f"the {options.min_features} a goal pose needs (options.min_features)"
            )
        self.vehicle, self.options = vehicle, options
        self.goal_features, self.t_f, self.deadline = goal_image, float(t_f), float(deadline)
        self.detector, self.max_features, self.seed = detector, max_features, int(seed)
        if replan_from not in ("state", "reference"):
            raise ValueError(f"replan_from must be 'state' or 'reference', got {replan_from!r}")
        check_positive(reset_distance, "reset_distance")
        check_positive(reset_angle, "reset_angle")
        self.replan_from, self.reset_distance = replan_from, float(reset_distance)
        self.reset_angle = float(reset_angle)
        if goal_jump is not None:
            check_positive(goal_jump, "goal_jump")
        self.goal_jump = None if goal_jump is None else float(goal_jump)
        if latency != "measured" and not (
            isinstance(latency, int | float) and math.isfinite(latency) and latency >= 0
        ):
            raise ValueError(f"latency must be a lead [s] >= 0 or 'measured', got {latency!r}")
        self.latency = latency if latency == "measured" else float(latency)
        self.converged_only = bool(converged_only)
        if errors is not None and not isinstance(errors, SensorErrors):
            raise TypeError(f"errors must be an ovs_jax.SensorErrors, got {type(errors).__name__}")
        self.errors = errors
        self._durations = collections.deque(maxlen=MEASURED_TICKS)  # recent ticks [s]
        dtype = default_float()
        self._dtype = dtype
        self._weights = cast_leaves(weights, dtype)
        self._t_f = np.asarray(self.t_f, dtype)
        self.reset()
        if warm_up:
            self._warm_up()

    def reset(self) -> None:
        """Forget the flight: the next tick plans cold, its time is the new t = 0."""
        self._rng = np.random.default_rng(self.seed)
        # ((plan, when it starts), ...): the newest last, with the one before it while
        # the newest has not started (a lead); one attribute, read by other threads
        self._flying = ()
        self._t0, self._last_t, self._index = None, None, 0
        self._goal, self._jumps = None, 0  # the last goal flown (planning frame), jumps since

    # -- inputs -----------------------------------------------------------------------

    def _check_image(self, image, name: str) -> None:
        shape = (self.camera.height, self.camera.width)
        a = np.asarray(image)
        if a.dtype != np.uint8 or a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] != 3):
            raise ValueError(
                f"{name} must be a (H, W, 3) BGR or (H, W) gray uint8 image, got "
                f"{a.dtype} {a.shape}"
            )
        if a.size == 0:
            raise ValueError(f"{name} is empty")
        if a.shape[:2] != shape:
            raise ValueError(
                f"{name} is {a.shape[1]}x{a.shape[0]}, the camera {shape[1]}x{shape[0]}"
            )

    def _check_tick(self, image, depth, state, t) -> None:
        self._check_image(image, "image")
        d = np.asarray(depth)
        if d.shape != np.asarray(image).shape[:2]:
            raise ValueError(
                f"depth {d.shape} and image {np.asarray(image).shape[:2]} sizes differ"
            )
        if not np.issubdtype(d.dtype, np.floating) or np.any(np.isnan(d)) or np.any(d < 0):
            raise ValueError("depth must be metric depths [m] >= 0 (inf: none), without NaN")
        if not isinstance(state, State):
            raise TypeError(f"state must be an ovs_jax.State, got {type(state).__name__}")
        state.check("state")
        if not (isinstance(t, int | float) and math.isfinite(t)):
            raise ValueError(f"t must be a finite time [s], got {t!r}")
        if self._last_t is not None and t <= self._last_t:
            raise ValueError(f"t = {t} s is not after the last tick's {self._last_t} s")

    # -- the tick -----------------------------------------------------------------------

    def tick(self, image, depth, state: State, t: float) -> ServoTick:
        """One camera frame: measure the goal pose from ``image`` ``(H, W, 3)`` BGR
        ``uint8`` and its metric ``depth (H, W)`` [m] seen from ``state`` (the
        vehicle's estimate, in the planning frame) at time ``t`` [s] (increasing), re-plan
        warm from the plan being flown, and fly the new plan if it is ok and on time.
        Returns the :class:`ServoTick`."""
        self._check_tick(image, depth, state, t)
        start = time.perf_counter()
        t = float(t)
        t_start = t + self._lead()  # when this tick's re-plan starts
        if self._t0 is None:
            self._t0 = t_start
        i = self._index
        state = _host(state, self._dtype)  # one program whatever arrays the caller has
        pose, error = measure_image(
            image, np.asarray(depth, float), np.asarray(state.rotation), self.goal_features,
            self.camera, front_end=FrontEnd(self.detector, self.max_features, self.errors),
            min_inliers=self.options.min_features, seed=self.seed * 100_003 + i,
        )  # fmt: skip
        frame = pack_frame(
            pose, error, None, state, self.camera, self.options.max_features, self._rng
        )
        jump = self._goal_jump(pose, frame)
        sensed = time.perf_counter()
        flying = self._flown(t)
        origin = self._replan_origin(state, flying, t, t_start)
        fixed = self._fixed(origin)
        newest = self._flying[-1] if self._flying else None
        previous, age = (None, 0.0) if newest is None else (newest[0], t_start - newest[1])
        if previous is None:  # the first plan: cold, as the loop's frame 0
            cold = _cold_start(self._t_f, frame, fixed, self.camera, self._weights, self.options)
            previous = cold[0]
        carry_in = (previous, jnp.asarray(age, self._dtype))
        (plan, _), ok, status = _decide(
            carry_in, origin, frame, i, t_start - self._t0, self._t_f, fixed, self.camera,
            self._weights, self.options,
        )  # fmt: skip
        ok, status, decision = bool(ok), SolverStatus(int(status)), plan
        planned = time.perf_counter()
        late = planned - start > self.deadline
        reason = None
        if not pose.ok:
            reason = f"no goal pose ({pose.status.name})"
        elif jump is not None:
            reason = f"implausible goal pose: its goal {jump:.2f} m from the last one flown"
        elif not ok or (self.converged_only and status != SolverStatus.CONVERGED):
            reason = f"re-plan not ok ({status.name}{self._start_violation(origin)})"
        elif late:
            reason = f"late: {planned - start - self.deadline:.3f} s past the deadline"
        replanned = reason is None
        first = not self._flying
        if first and self.latency == "measured":  # the vehicle holds until it is ready
            t_start = t + (time.perf_counter() - start)
            self._t0 = t_start
        if replanned or (first and pose.ok and bool(plan_ok(previous))):
            flown = plan if replanned else previous  # else the cold plan flies
            before = self._flown(t_start)  # flies on until the new one starts
            entry = (flown, t_start, _host_plan(flown))
            self._flying = (entry,) if before is None else (before, entry)
            self._goal, self._jumps = np.asarray(frame.goal.position), 0
        if first and not self._flying and self.latency == "measured":
            self._t0 = None  # no plan yet: the vehicle holds, its clock starts later
        newest = self._flying[-1] if self._flying else None
        self._index += 1
        self._last_t = t
        self._durations.append(time.perf_counter() - start)
        timing = {"sense_s": sensed - start, "plan_s": planned - sensed,
                  "total_s": time.perf_counter() - start}  # fmt: skip
        plan, plan_time = (None, None) if newest is None else newest[:2]
        setpoint = None if newest is None else self.setpoint(t)
        return ServoTick(
            setpoint, plan, plan_time, replanned, reason, status, pose, timing, frame, decision
        )

    @property
    def plan(self) -> Trajectory | None:
        """The plan being flown (None before the first ok tick); it started at
        :attr:`plan_time` [s]."""
        return self._flying[-1][0] if self._flying else None

    @property
    def plan_time(self) -> float | None:
        """When the plan being flown started [s]."""
        return self._flying[-1][1] if self._flying else None

    def setpoint(self, t: float) -> Setpoint:
        """The :class:`Setpoint` of the plan being flown at time ``t`` [s] (any rate;
        a plan that starts later than ``t`` (a lead) flies after the one before it;
        before the first plan's start its first point, after its end its goal,
        hovering).

        Raises:
          RuntimeError: no plan yet (before the first ok tick).
        """
        flying = self._flown(t)
        if flying is None:
            raise RuntimeError("no plan yet: the servo has not had a tick with a goal pose")
        return sample_plan(*flying[:2], t, self.vehicle)

    def flat_setpoint(self, t: float) -> np.ndarray | None:
        """The flat outputs and their derivatives ``(order + 1, m)`` of
        :meth:`setpoint` at time ``t`` [s] without its state and controls, in NumPy
        alone (a host copy of the plan, no JAX call: a streaming thread never waits
        on the device's work, a re-plan or a render); None before the first plan."""
        flying = self._flown(t)
        if flying is None:
            return None
        points, t_f = flying[2]
        tau = max(float(t) - float(flying[1]), 0.0)
        return bz.evaluate_held_np(points, tau, t_f, self.vehicle.flat_order)

    def _flown(self, t: float):
        """``(plan, start, its host copy)`` flown at ``t``: the newest unless it starts
        after ``t`` and one was flying before it; None before the first plan."""
        flying = self._flying  # read once: another thread may replace it
        if not flying:
            return None
        return flying[0] if len(flying) > 1 and t < flying[-1][1] else flying[-1]

    def _goal_jump(self, pose, frame) -> float | None:
        """How far the goal of an ok ``pose`` (its ``frame``'s, in the planning frame)
        lies from the last goal flown when that is beyond ``goal_jump`` and fewer than
        :data:`GOAL_JUMP_PATIENCE` poses in a row were (then counted); else None."""
        if self.goal_jump is None or self._goal is None or not pose.ok:
            return None
        jump = float(np.linalg.norm(np.asarray(frame.goal.position) - self._goal))
        if jump <= self.goal_jump:
            return None
        self._jumps += 1
        return jump if self._jumps < GOAL_JUMP_PATIENCE else None

    def _start_violation(self, origin: State) -> str:
        """``": the start violates NAME by X"`` for the first hard constraint with a
        host-side ``position_violation`` (``MinAltitude``, ``Cylinder``, ``Box``) that
        the re-plan's start ``origin`` violates by more than 1e-6 (no plan from there
        can meet it: the start is fixed), else ``""``."""
        violated = violated_at(self.options.constraints, origin.position)
        if violated is None:
            return ""
        name, excess = violated
        return f": the start violates {name} by {excess:.3g}"

    def _lead(self) -> float:
        """How long after its frame a re-plan starts [s] (``latency``)."""
        if self.latency != "measured":
            return self.latency
        if not self._durations:
            return float(self.options.replan_period)
        return float(statistics.median(self._durations))

    def _replan_origin(self, state: State, flying, t: float, t_start: float) -> State:
        """The state a re-plan starting at ``t_start`` starts from, ``state`` being the
        estimate at ``t``: the estimate (moved on at its velocity to ``t_start``), or
        with ``replan_from="reference"`` the state at ``t_start`` of the plan flown then
        (a newer plan than ``flying``, flown at ``t``, may start before it) unless the
        estimate is more than ``reset_distance`` from the plan's state at ``t`` or the
        angle ``arccos((tr(R_refᵀ R) - 1) / 2)`` between their attitudes is more than
        ``reset_angle``."""
        if self.replan_from == "reference" and flying is not None:
            now = _host(sample_plan(*flying[:2], t, self.vehicle).state, self._dtype)
            ref = now if t_start == t else _host(  # the plan flown at t_start
                sample_plan(*self._flown(t_start)[:2], t_start, self.vehicle).state, self._dtype
            )  # fmt: skip
            off = np.linalg.norm(np.asarray(now.position) - np.asarray(state.position))
            cos = (np.trace(np.asarray(ref.rotation).T @ np.asarray(state.rotation)) - 1) / 2
            if off <= self.reset_distance and cos >= math.cos(self.reset_angle):
                return ref
        if t_start == t:
            return state
        moved = np.asarray(state.position) + (t_start - t) * np.asarray(state.velocity)
        return dataclasses.replace(state, position=moved.astype(self._dtype))

    def _fixed(self, state: State) -> TrialScene:
        """The loop's scene for the servo's calls: the state as the start (the cold plan
        starts there), no landmarks (nothing here reads the truth)."""
        zero = np.zeros((), self._dtype)
        return TrialScene(
            state,
            HoverGoal(np.zeros(3, self._dtype), zero),
            np.zeros((1, 3), self._dtype),
            np.zeros((1, 2), self._dtype),
            self.camera,
            self.vehicle,
        )

    def _warm_up(self) -> None:
        """Compile the PnP for every padded size up to the goal's feature count, the
        cold plan, the re-plan and the sampling (a synthetic frame of the capacity's
        shape: a goal 5 m ahead, features on a wall behind it)."""
        rng = np.random.default_rng(0)
        for size in padded_sizes(self.goal_features.descriptors.shape[0]):
            ahead = np.stack(
                [rng.uniform(-2, 2, size), rng.uniform(-1, 1, size), rng.uniform(4, 8, size)], -1
            )
            pixels = rng.uniform(0, [self.camera.width, self.camera.height], (size, 2))
            solve_pnp_4dof(ahead, pixels, self.camera, min_inliers=self.options.min_features)
        k = self.options.max_features
        state = _host(State.at_rest([0.0, 0.0, 2.0], 0.0), self._dtype)
        points = np.stack([np.full(k, 12.0), rng.uniform(-3, 3, k), rng.uniform(0.5, 3.5, k)], -1)
        frame = _synthetic_frame(state, points, self.camera, k, self._dtype)
        fixed = self._fixed(state)
        carry = _cold_start(self._t_f, frame, fixed, self.camera, self._weights, self.options)
        carry = (carry[0], jnp.asarray(0.0, self._dtype))
        (plan, _), _, _ = _decide(
            carry, state, frame, 0, 0.0, self._t_f, fixed, self.camera, self._weights, self.options
        )
        sample_plan(plan, 0.0, 0.0, self.vehicle)
        # The host side of a tick and of the failsafe's hold: their small programs too.
        setpoint_from_flat(0.0, np.zeros((self.vehicle.flat_order + 1, self.vehicle.flat_dim)),
                           self.vehicle)  # fmt: skip
        gravity_camera_rotation(0.0, 0.0, self.camera)
        yaw_roll_pitch(np.eye(3))


def _host_plan(plan: Trajectory) -> tuple:
    """``(control points as a NumPy array, t_f as a float)`` of ``plan``."""
    return np.asarray(plan.control_points, np.float64), float(plan.t_f)


def _host(tree, dtype):
    """Every leaf of ``tree`` a host array of ``dtype`` (no weak types)."""
    return jax.tree_util.tree_map(lambda a: np.asarray(a, dtype), tree)


def _synthetic_frame(state: State, points, camera: Camera, capacity: int, dtype) -> Frame:
    """A frame whose goal is 5 m ahead of ``state`` and whose features are ``points``
    ``(capacity, 3)`` seen from that goal (the warm-up's)."""
    goal = np.asarray(state.position) + np.array([5.0, 0.0, 0.0])
    proj = project_points(camera, points, goal, np.asarray(yaw_rotation(0.0)))
    pixels = np.asarray(proj.pixels, dtype)
    ones = np.ones(capacity, dtype)
    return Frame(
        goal=HoverGoal(goal.astype(dtype), np.zeros((), dtype)),
        features=Features(points.astype(dtype), pixels, ones),
        pixels=pixels,
        depth=ones,
        goal_pixels=pixels,
        mask=np.ones(capacity, bool),
        pose_ok=np.asarray(True),
        count=np.asarray(capacity, np.int32),
        error=np.asarray(0.0, dtype),
        matches=np.asarray(capacity, np.int32),
        truth=None,
    )
