"""The closed loop's configuration and records: :class:`MPCOptions`,
:class:`Scenario`, :class:`ReplanEvent` and :class:`TrialRecord`."""

from __future__ import annotations

import collections
import dataclasses
import math
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

from ..geometry.camera import Camera
from ..perception.landmarks import Landmarks
from ..planning.bezier import BezierSpec
from ..planning.constraint_io import constraint_from_dict, constraint_to_dict
from ..planning.constraints import ConstraintOptions
from ..planning.problem import PlannerConfig, check_image_precision
from ..planning.solver import SolverOptions, SolverStatus
from ..planning.trajectory import Trajectory
from ..validation import as_float_array, check_int, check_positive
from ..vehicles.car import Car
from ..vehicles.defaults import default_vehicle
from ..vehicles.loading import load_vehicle
from ..vehicles.protocol import FlatVehicle, check_vehicle_shapes, is_flat_vehicle
from ..vehicles.state import HoverGoal, State

__all__ = [
    "VEHICLES",
    "MPCOptions",
    "ReplanEvent",
    "Scenario",
    "TrialRecord",
    "check_trial_inputs",
]

VEHICLES = ("quadrotor", "car")
"""The vehicles with a fixed scenario (:meth:`Scenario.for_vehicle`)."""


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
      min_features: failure below this many features at a re-plan (docs/design.md §6: 8).
      ground_clearance: failure when the altitude drops below this [m].
      max_features: features passed to the planner per re-plan (a random subset
        of the inliers when there are more; padded slots are masked).
      num_control_points, num_segments: n_k and N of the plans (paper: 20, 64).
      realtime_iterations: k real-time iterations per warm re-plan: exactly k
        Gauss–Newton/LM iterations from the warm start, branch-free
        (``SolverOptions.fixed_iterations``); None iterates to ``rtol`` with at most
        ``warm_iterations``. The first (cold) plan always iterates to convergence.
        Default 2, the ideal fidelity's: in the ideal sweep with 32 seeds, k = 2 had
        the same failures as converged re-plans and OVS mean image errors 0.1–4.1 px
        above them, at a fraction of the time. The rendered and tracking loops
        default to None (:meth:`for_fidelity`): there a re-plan is a small part of a
        frame's time (rendering and features are most of it), and in the rendered
        sweep with 4 seeds converged re-plans gave OVS lower mean image errors than
        k = 1, 2 or 3 at every speed, with the same failures (docs/benchmarks.md).
      warm_image_precision: ``PlannerConfig.image_precision`` of the warm re-plans
        (the cold plan stays in float64): the image term's per-point sums of their
        normal equations. Default "float32": in the ideal sweep with 32 seeds it
        gave the same failures and cell means as "float64" (to 0.05 px; trial
        errors within 1e-5 px), batches ran 1.17–1.21× and a paper-size re-plan
        3–13 % faster (docs/benchmarks.md). "float64" for the exact arithmetic.
      constraints: hard constraints of every plan (:mod:`ovs_jax.planning.constraints`,
        hashable: e.g. ``(MinAltitude(0.5),)``, a planned ground clearance); ``()``:
        the paper's unconstrained plans. Each re-plan starts from the previous
        plan's multipliers, shifted in time; a real-time re-plan makes one
        augmented-Lagrangian update. A plan that ends INFEASIBLE is not flown (the
        loop keeps the last plan, as for any re-plan that is not ok).
      constraint_options: their :class:`~ovs_jax.planning.ConstraintOptions`.
      polish_iterations: exact-Newton steps after every plan's Gauss–Newton solve
        (``PlannerConfig.polish_iterations``; 0: none). A differentiated plan polishes
        anyway; giving the forward run the same steps makes its value the function
        whose gradient the implicit rule returns (closed-loop gradients checked by
        finite differences: :func:`~ovs_jax.simulation.differentiable.tight_options`).
      flight_tolerance: an INFEASIBLE re-plan whose worst violation is at most this
        (in the rows' units: m, px, N, rad) is still flown. A real-time re-plan makes
        one multiplier update and often ends a fraction of a millimetre outside; not
        flying it would fly the previous plan open loop (its feedforward controls
        under the force noise), which in the ideal trade-off study took the vehicle
        from 0.5 m down to 0.12 m. Default 0.01 (a centimetre under the tracking
        error of the force noise). The rendered loop (converged re-plans,
        :meth:`for_fidelity`) uses 0: a converged re-plan that ends INFEASIBLE has
        spent its outer passes at large penalties and can be wild elsewhere (one
        flown at 0.01 diverged).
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
    realtime_iterations: int | None = 2
    warm_image_precision: str = "float32"
    constraints: tuple = ()
    constraint_options: ConstraintOptions = ConstraintOptions()
    flight_tolerance: float = 0.01
    polish_iterations: int = 0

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
        if self.realtime_iterations is not None:
            check_int(self.realtime_iterations, "MPCOptions.realtime_iterations", minimum=0)
        check_int(self.polish_iterations, "MPCOptions.polish_iterations", minimum=0)
        check_image_precision(self.warm_image_precision, "MPCOptions.warm_image_precision")
        check_positive(self.flight_tolerance, "MPCOptions.flight_tolerance", allow_zero=True)
        if not isinstance(self.constraints, tuple):
            object.__setattr__(self, "constraints", tuple(self.constraints))
        for c in self.constraints:
            try:
                hash(c)
            except TypeError:
                raise TypeError(
                    f"MPCOptions.constraints must be hashable (a static loop setting): "
                    f"{type(c).__name__} is not; subclass "
                    "ovs_jax.planning.constraints.HashableConstraint"
                ) from None

    def to_dict(self) -> dict:
        """The options as JSON-able values (``results.json``'s settings); the
        constraint fields only when there are constraints and ``polish_iterations``
        only when nonzero (so a configuration without them reads as before)."""
        out = {
            f.name: getattr(self, f.name)
            for f in dataclasses.fields(self)
            if f.name
            not in ("constraints", "constraint_options", "flight_tolerance", "polish_iterations")
        }
        if self.polish_iterations:
            out["polish_iterations"] = self.polish_iterations
        if self.constraints:
            out["constraints"] = [constraint_to_dict(c) for c in self.constraints]
            out["constraint_options"] = dataclasses.asdict(self.constraint_options)
            out["flight_tolerance"] = self.flight_tolerance
        return out

    @classmethod
    def from_dict(cls, values: dict) -> MPCOptions:
        """Inverse of :meth:`to_dict`."""
        values = dict(values)
        if "constraints" in values:
            values["constraints"] = tuple(constraint_from_dict(c) for c in values["constraints"])
        if "constraint_options" in values:
            values["constraint_options"] = ConstraintOptions(**values["constraint_options"])
        return cls(**values)

    @classmethod
    def for_fidelity(cls, fidelity: str, **changes) -> MPCOptions:
        """The default options of a fidelity's loop, with ``changes``: ``"ideal"``
        re-plans with 2 real-time iterations, ``"rendered"`` (and the tracking loop)
        to convergence (``realtime_iterations=None``; see the attribute) and flies no
        INFEASIBLE re-plan (``flight_tolerance=0``)."""
        if fidelity not in ("ideal", "rendered"):
            raise ValueError(f"fidelity must be 'ideal' or 'rendered', got {fidelity!r}")
        if fidelity == "rendered":
            changes = {"realtime_iterations": None, "flight_tolerance": 0.0, **changes}
        return cls(**changes)

    @property
    def steps_per_replan(self) -> int:
        """Control steps between re-plans (50 at 10 Hz / 500 Hz)."""
        return round(self.replan_period / self.control_period)

    @property
    def max_history(self) -> int:
        """Entries of a plan's ``cost_history`` in the loop: the largest iteration budget + 1."""
        return max(self.cold_iterations, self.warm_iterations, self.realtime_iterations or 0) + 1

    def num_replans(self, t_f: float) -> int:
        """Re-plans of a trial that runs its full ``t_f + margin``."""
        return math.ceil((float(t_f) + self.margin) / self.replan_period - 1e-9) + 1

    def planner_config(self, vehicle, warm: bool) -> PlannerConfig:
        """The solver's static configuration for a cold or warm-started plan of ``vehicle``."""
        realtime = warm and self.realtime_iterations is not None
        if realtime:
            iterations = self.realtime_iterations
        else:
            iterations = self.warm_iterations if warm else self.cold_iterations
        opts = SolverOptions(max_iterations=iterations, rtol=self.rtol, fixed_iterations=realtime)
        spec = BezierSpec(self.num_control_points, vehicle.boundary_order, vehicle.flat_dim)
        precision = self.warm_image_precision if warm else "float64"
        return PlannerConfig(
            spec,
            self.num_segments,
            opts,
            1e-3,
            image_precision=precision,
            constraint_options=self.constraint_options,
            polish_iterations=self.polish_iterations,
        )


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
    without them.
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
