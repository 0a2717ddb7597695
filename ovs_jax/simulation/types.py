"""The closed loop's scenarios and records: the :class:`TrialScenario` protocol and
its static :class:`Scenario`, :class:`ReplanEvent` and
:class:`TrialRecord`; its configuration :class:`MPCOptions` (in parts) is
:mod:`.options`'s, re-exported here."""

from __future__ import annotations

import collections
import dataclasses
import math
from typing import Any, NamedTuple, Protocol, runtime_checkable

import jax.numpy as jnp
import numpy as np

from ..geometry.camera import Camera
from ..perception.landmarks import Landmarks
from ..planning.solver import SolverStatus
from ..planning.trajectory import Trajectory
from ..validation import as_float_array
from ..vehicles.car import Car
from ..vehicles.defaults import default_vehicle
from ..vehicles.loading import load_vehicle
from ..vehicles.protocol import FlatVehicle, check_vehicle_shapes, is_flat_vehicle
from ..vehicles.state import HoverGoal, State
from .options import MPCOptions

__all__ = [
    "VEHICLES",
    "MPCOptions",
    "ReplanEvent",
    "Scenario",
    "TrialRecord",
    "TrialScenario",
    "check_trial_inputs",
]

VEHICLES = ("quadrotor", "car")
"""The vehicles with a fixed scenario (:meth:`Scenario.for_vehicle`)."""


@runtime_checkable
class TrialScenario(Protocol):
    """Where a closed-loop trial flies, whatever moves: the vehicle's ``start``
    (:class:`~ovs_jax.State`), the ``goal`` (:class:`~ovs_jax.HoverGoal`; at t = 0
    where it moves), the ``camera`` and the ``vehicle``, and the ``goal_motion`` the
    goal moves with (None: a static goal; else a
    :class:`~ovs_jax.planning.moving_goal.TargetMotion`, the goal riding rigidly with
    it). :class:`Scenario` (the vehicles' fixed scenarios) and
    :class:`~ovs_jax.simulation.moving.MovingScenario` (the platform on a car) are
    its two kinds; :func:`~ovs_jax.simulation.run_ideal_trials` and
    :func:`~ovs_jax.simulation.ideal.records_from_ideal` take either."""

    @property
    def start(self) -> State: ...

    @property
    def goal(self) -> HoverGoal: ...

    @property
    def camera(self) -> Camera: ...

    @property
    def vehicle(self) -> FlatVehicle: ...

    @property
    def goal_motion(self) -> Any: ...


@dataclasses.dataclass(frozen=True)
class Scenario:
    """Where a trial flies: start state, goal pose, camera and vehicle.

    ``Scenario.default()`` is the default scenario of docs/design.md §6: start
    (0, 0, 2) m at rest with yaw 0, goal (8, 2, 2) m with yaw 0, the 640×480 60°
    front camera, the default quadrotor (m = 0.5 kg).

    Attributes:
      start: the start :class:`~ovs_jax.State`.
      goal: the goal :class:`~ovs_jax.HoverGoal` (the controller does not know it:
        it comes from the goal image at every re-plan).
      camera: the :class:`~ovs_jax.Camera` on the vehicle.
      vehicle: the :class:`~ovs_jax.vehicles.FlatVehicle`.
    """

    start: State
    goal: HoverGoal
    camera: Camera
    vehicle: FlatVehicle

    goal_motion = None
    """A static goal (the :class:`TrialScenario` protocol)."""

    @classmethod
    def default(cls) -> Scenario:
        """The default scenario of docs/design.md §6."""
        return cls(
            State.at_rest([0.0, 0.0, 2.0], 0.0),
            HoverGoal(np.array([8.0, 2.0, 2.0]), 0.0),
            Camera.default(),
            default_vehicle(),
        )

    @classmethod
    def car(cls) -> Scenario:
        """The car scenario of docs/design.md §10: the default :class:`~ovs_jax.Car`
        (camera 0.5 m above the ground) at rest at (0, 0) heading 0, goal (8, 2)
        heading 0, the default camera (the packaged street scene)."""
        car = Car()
        h = float(car.camera_height)
        return cls(
            State.at_rest([0.0, 0.0, h], 0.0),
            HoverGoal(np.array([8.0, 2.0, h]), 0.0),
            Camera.default(),
            car,
        )

    @classmethod
    def for_vehicle(cls, name: str) -> Scenario:
        """The fixed scenario of a vehicle by name: ``"quadrotor"`` (:meth:`default`),
        ``"car"`` (:meth:`car`), or a user's ``"package.module:ClassName"`` (its
        ``sweep_scenario()``'s start and goal, with its camera or the default one)."""
        if name in VEHICLES:
            return cls.default() if name == "quadrotor" else cls.car()
        vehicle = load_vehicle(name)
        spec = vehicle.sweep_scenario()
        camera = Camera.default() if spec.camera is None else spec.camera
        return cls(spec.start, spec.goal, camera, vehicle)

    @property
    def distance(self) -> float:
        """Straight-line start–goal distance ``|Δp|`` [m] (``s_nom = |Δp| / t_f``)."""
        return float(np.linalg.norm(np.asarray(self.goal.position) - self.start.position))


class ReplanEvent(NamedTuple):
    """Passed to the ``observer`` of :func:`run_rendered_trial` at every re-plan."""

    index: int
    time: float
    state: State
    image: np.ndarray  # (H, W, 3) BGR current view
    pose: Any  # ovs_jax.perception.GoalPose
    plan: Trajectory | None  # the plan flown from here (None when the trial stops)
    gt_pixel_error: float
    stopped: str | None  # None, "converged", "timeout" or "failed"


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
    ``positions`` ``(K + 1, 3)`` (from the start), ``controls`` ``(K, n_u)`` (the
    applied controls; for the quadrotor u = (τ_x, τ_y, τ_z, T)); ``replan_rotations``
    ``(R, 3, 3)``: the attitude at each re-plan.
    ``effort``: the vehicle's control-effort figures
    (:meth:`~ovs_jax.vehicles.FlatVehicle.effort_metrics`, for the quadrotor
    ``rms_thrust`` and ``rms_torque``; None when nothing was flown).
    Per flown re-plan (F entries, the frames the vehicle flew after): ``replan_status``
    ``(F,)`` the re-plan's :class:`~ovs_jax.planning.SolverStatus` code (−1: no solve,
    e.g. IBVS) and ``replan_ok`` ``(F,)`` whether it was flown (``replan_failures``
    counts the others; :meth:`refused_replans` says why); None in records built
    without them. ``extra``: a scenario's own per-trial figures (the moving target's
    meeting errors), added to :meth:`metrics`.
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
    controls: np.ndarray
    failed: bool
    failure_time: float | None
    replan_failures: int
    goal_position: np.ndarray
    replan_rotations: np.ndarray
    effort: dict
    replan_status: np.ndarray | None = None
    replan_ok: np.ndarray | None = None
    extra: dict = dataclasses.field(default_factory=dict)

    def refused_replans(self) -> dict[str, int]:
        """``{status name: count}`` of the re-plans that were not flown (their solver
        status: e.g. ``{"INFEASIBLE": 2}``; ``"NO_POSE"`` where the solve was fine but
        no goal pose was measured, ``"NO_SOLVE"`` for a controller without one); ``{}``
        when every re-plan was flown or the record has no statuses."""
        if self.replan_status is None or self.replan_ok is None:
            return {}
        pairs = zip(self.replan_status, self.replan_ok, strict=True)
        return dict(collections.Counter(_refusal_name(int(c)) for c, ok in pairs if not ok))

    def metrics(self) -> dict:
        """The ``results.json`` fields of this trial (None where a value does not exist)."""

        def stat(fn, a):
            a = np.asarray(a, float)
            a = a[np.isfinite(a)]
            return float(fn(a)) if a.size else None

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
            **self.effort,
            "final_position_error": _finite(
                np.linalg.norm(self.positions[-1] - self.goal_position)
            ),
            "duration": float(self.times[-1]),
            "replan_failures": int(self.replan_failures),
            "min_altitude": stat(np.min, self.positions[:, 2]),
            **self.extra,
        }


def _refusal_name(code: int) -> str:
    """The name of a refused re-plan's status code (see :meth:`TrialRecord.refused_replans`)."""
    if code < 0:
        return "NO_SOLVE"
    try:
        name = SolverStatus(code).name
    except ValueError:
        return f"STATUS_{code}"
    # a plan that converged (or ran its iterations) was refused for another reason
    return "NO_POSE" if code in (SolverStatus.CONVERGED, SolverStatus.MAX_ITERATIONS) else name


def _finite(value) -> float | None:
    """``float(value)``, or None when it is not finite (a trial whose state diverged)."""
    value = float(value)
    return value if math.isfinite(value) else None


def check_trial_inputs(scenario, landmarks, weights):
    """Type and shape checks shared by the trial runners (clear errors at the boundary;
    the vehicle's maps and index tables checked once per vehicle type,
    :func:`~ovs_jax.vehicles.protocol.check_vehicle_shapes`). Returns the landmark
    points ``(M, 3)`` and goal pixels ``(M, 2)`` in JAX's default float."""
    if not isinstance(scenario, Scenario):
        raise TypeError(f"scenario must be an ovs_jax.Scenario, got {type(scenario).__name__}")
    vehicle = scenario.vehicle
    if not is_flat_vehicle(vehicle):
        raise TypeError(
            f"scenario.vehicle must be a flat vehicle (ovs_jax.vehicles.FlatVehicle), got "
            f"{type(vehicle).__name__}"
        )
    check_vehicle_shapes(vehicle, vehicle.default_weights(), vehicle.hover_start(scenario.start))
    if not isinstance(landmarks, Landmarks):
        raise TypeError(
            f"landmarks must be ovs_jax.perception.Landmarks, got {type(landmarks).__name__}"
        )
    pts = as_float_array(landmarks.points, "landmarks.points", (None, 3))
    gpix = as_float_array(landmarks.goal_pixels, "landmarks.goal_pixels", (pts.shape[0], 2))
    if pts.shape[0] == 0:
        raise ValueError("landmarks is empty")
    for w in weights if isinstance(weights, list | tuple) else [weights]:
        if not hasattr(w, "image"):
            raise TypeError(
                f"weights must be the vehicle's cost weights (e.g. ovs_jax.Weights), "
                f"got {type(w).__name__}"
            )
    return jnp.asarray(pts), jnp.asarray(gpix)
