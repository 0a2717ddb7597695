"""The closed loop's configuration in cohesive parts, and :class:`MPCOptions`, which
holds one of each.

- :class:`LoopTiming` — the loop's clock and the world's noise: re-plan and control
  periods, how long a trial may run past t_f, the force noise.
- :class:`LoopRules` — what ends a trial or refuses a plan: the goal and speed
  tolerances, the feature count and ground clearance of the failure rule, the
  constraint violation a flown plan may have.
- :class:`ReplanSolver` — how each plan is solved: cold and warm iteration budgets,
  the tolerance, real-time iterations, the warm re-plans' image precision, Newton
  polishing.
- :class:`RecedingHorizon` — what each plan is: its Bézier size and samples, the
  horizon's floor, the feature cap, the hard constraints.

Every part is frozen and hashable. :class:`MPCOptions` is a JAX pytree whose leaves
are the :class:`LoopRules` (the tolerances and thresholds the loop compares
against) and whose timing, solver and horizon are its tree structure: where it is
an argument of a compiled program (the ideal batches, the re-planner) the rules are
traced, so another tolerance reuses the program; the rendered loop's step takes it
as a static argument. :class:`MPCOptions` keeps the flat keyword form
(``MPCOptions(min_horizon=0.3)``, ``options.replan_period``, ``options.replace(...)``)
for every field of every part, and its parts as ``timing``, ``rules``, ``solver`` and
``horizon``. The presets and the serialization are functions of this module
(:func:`options_for_fidelity`, :func:`options_to_dict`, :func:`options_from_dict`),
outside the parts; the flat dictionary is the one ``results.json`` has always
recorded.
"""

from __future__ import annotations

import dataclasses
import math

import jax

from ..planning.bezier import BezierSpec
from ..planning.constraint_io import constraint_from_dict, constraint_to_dict
from ..planning.constraints import ConstraintOptions
from ..planning.problem import PlannerConfig, check_gradient_rule, check_image_precision
from ..planning.solver import SolverOptions
from ..validation import check_int, check_positive

__all__ = [
    "LoopRules",
    "LoopTiming",
    "MPCOptions",
    "RecedingHorizon",
    "ReplanSolver",
    "options_for_fidelity",
    "options_from_dict",
    "options_to_dict",
]


@dataclasses.dataclass(frozen=True)
class LoopTiming:
    """The loop's clock and the world's noise.

    Attributes:
      replan_period: re-plan interval [s] (paper: 10 Hz).
      control_period: control/integration step [s] (paper: 500 Hz); divides
        ``replan_period``.
      margin: a trial runs at most ``t_f + margin`` [s].
      force_noise_std: σ of the external force noise [N] (paper: 1 N).
    """

    replan_period: float = 0.1
    control_period: float = 0.002
    margin: float = 1.0
    force_noise_std: float = 1.0

    def __post_init__(self):
        for name in ("replan_period", "control_period"):
            check_positive(getattr(self, name), f"MPCOptions.{name}")
        for name in ("force_noise_std", "margin"):
            check_positive(getattr(self, name), f"MPCOptions.{name}", allow_zero=True)
        ratio = self.replan_period / self.control_period
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError(
                f"MPCOptions.control_period ({self.control_period}) must divide "
                f"replan_period ({self.replan_period})"
            )


@dataclasses.dataclass(frozen=True)
class LoopRules:
    """What ends a trial, and which plans fly.

    Attributes:
      goal_tolerance, speed_tolerance: converged when ``|p - p_f| <`` [m] and
        ``|v| <`` [m/s].
      min_features: failure below this many features at a re-plan (docs/design.md §6: 8).
      ground_clearance: failure when the altitude drops below this [m].
      flight_tolerance: an INFEASIBLE re-plan whose worst violation is at most this
        (in the rows' units) is still flown (a real-time re-plan makes one multiplier
        update and often ends a fraction of a millimetre outside; not flying it flies
        the previous plan open loop). The rendered loop uses 0
        (:func:`options_for_fidelity`).
    """

    goal_tolerance: float = 0.1
    speed_tolerance: float = 0.1
    min_features: int = 8
    ground_clearance: float = 0.05
    flight_tolerance: float = 0.01

    def __post_init__(self):
        for name in ("goal_tolerance", "speed_tolerance"):
            check_positive(getattr(self, name), f"MPCOptions.{name}")
        check_int(self.min_features, "MPCOptions.min_features", minimum=1)
        check_positive(self.flight_tolerance, "MPCOptions.flight_tolerance", allow_zero=True)


@dataclasses.dataclass(frozen=True)
class ReplanSolver:
    """How each plan is solved.

    Attributes:
      cold_iterations, warm_iterations: Gauss–Newton caps of the first plan and of
        warm-started re-plans.
      rtol: relative cost-decrease tolerance.
      realtime_iterations: k real-time iterations per warm re-plan (exactly k,
        branch-free, ``SolverOptions.fixed_iterations``); None iterates to ``rtol``
        within ``warm_iterations``. The cold plan always iterates to convergence.
        Default 2, the ideal fidelity's; the rendered and tracking loops re-plan to
        convergence (:func:`options_for_fidelity`).
      warm_image_precision: ``PlannerConfig.image_precision`` of the warm re-plans
        (``"float32"``: the image term's per-point sums; the cold plan stays float64).
      polish_iterations: exact-Newton steps after every plan (0: none; a
        differentiated trial needs them: ``simulation.differentiable.tight_options``).
      gradient: how a differentiated trial differentiates its plans
        (``PlannerConfig.gradient``): ``"unrolled"`` (the iterations as run),
        ``"implicit"`` (the rule of the converged plan), or None (default): each
        plan by its budget, the real-time re-plans unrolled and the converging
        plans (the cold plan, ``realtime_iterations=None``, constrained plans) by the
        implicit rule. ``"unrolled"`` runs converging plans in their bounded,
        reverse-differentiable form (``SolverOptions.reverse_differentiable``: the
        same iterations and augmented-Lagrangian passes, equal up to rounding);
        otherwise no forward value changes.
    """

    cold_iterations: int = 50
    warm_iterations: int = 10
    rtol: float = 1e-3
    realtime_iterations: int | None = 2
    warm_image_precision: str = "float32"
    polish_iterations: int = 0
    gradient: str | None = None

    def __post_init__(self):
        check_int(self.cold_iterations, "MPCOptions.cold_iterations", minimum=1)
        check_int(self.warm_iterations, "MPCOptions.warm_iterations", minimum=1)
        if self.realtime_iterations is not None:
            check_int(self.realtime_iterations, "MPCOptions.realtime_iterations", minimum=0)
        check_int(self.polish_iterations, "MPCOptions.polish_iterations", minimum=0)
        check_image_precision(self.warm_image_precision, "MPCOptions.warm_image_precision")
        if self.gradient is not None:
            check_gradient_rule(self.gradient, "MPCOptions.gradient")


@dataclasses.dataclass(frozen=True)
class RecedingHorizon:
    """What each plan is.

    Attributes:
      num_control_points, num_segments: n_k and N of the plans (paper: 20, 64).
      min_horizon: floor of the re-planning horizon [s].
      max_features: features passed to the planner per re-plan (a random subset of
        the inliers when there are more; padded slots are masked).
      constraints: hard constraints of every plan (hashable, e.g.
        ``(MinAltitude(0.5),)``); ``()``: the paper's unconstrained plans. Each
        re-plan starts from the previous plan's multipliers, shifted in time; a plan
        that ends INFEASIBLE beyond ``LoopRules.flight_tolerance`` is not flown.
      constraint_options: their :class:`~ovs_jax.planning.ConstraintOptions`.
    """

    num_control_points: int = 20
    num_segments: int = 64
    min_horizon: float = 1.0
    max_features: int = 100
    constraints: tuple = ()
    constraint_options: ConstraintOptions = ConstraintOptions()

    def __post_init__(self):
        check_positive(self.min_horizon, "MPCOptions.min_horizon")
        check_int(self.max_features, "MPCOptions.max_features", minimum=1)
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


_RULE_FIELDS = tuple(f.name for f in dataclasses.fields(LoopRules))


def _rules_unflatten(_, values) -> LoopRules:
    """A :class:`LoopRules` of ``values`` (tracers inside jit: not validated again)."""
    rules = object.__new__(LoopRules)
    for name, value in zip(_RULE_FIELDS, values, strict=True):
        object.__setattr__(rules, name, value)
    return rules


jax.tree_util.register_pytree_node(
    LoopRules,
    lambda r: (tuple(getattr(r, name) for name in _RULE_FIELDS), None),
    _rules_unflatten,
)


_PARTS = {
    "timing": LoopTiming,
    "rules": LoopRules,
    "solver": ReplanSolver,
    "horizon": RecedingHorizon,
}
_FIELD_PART = {f.name: part for part, cls in _PARTS.items() for f in dataclasses.fields(cls)}
FIELD_ORDER = (
    "replan_period",
    "control_period",
    "force_noise_std",
    "margin",
    "min_horizon",
    "cold_iterations",
    "warm_iterations",
    "rtol",
    "goal_tolerance",
    "speed_tolerance",
    "min_features",
    "ground_clearance",
    "max_features",
    "num_control_points",
    "num_segments",
    "realtime_iterations",
    "warm_image_precision",
    "constraints",
    "constraint_options",
    "flight_tolerance",
    "polish_iterations",
    "gradient",
)
"""Every field of the parts, in the order of the flat dictionary ``results.json`` records."""


class MPCOptions:
    """The closed loop's configuration: one :class:`LoopTiming`, :class:`LoopRules`,
    :class:`ReplanSolver` and :class:`RecedingHorizon` (``timing``, ``rules``,
    ``solver``, ``horizon``). Built from parts or from any of their fields by name
    (``MPCOptions(min_horizon=0.3, force_noise_std=0.0)``; the rest default); every
    field reads as an attribute; :meth:`replace` returns a changed copy. Immutable and
    hashable; a JAX pytree whose leaves are the rules (module docstring), so the
    compiled loops take it as an argument and recompile only for the other parts.

    Raises:
      TypeError: an unknown field, or a part of the wrong type.
      ValueError: a field out of range (named).
    """

    __slots__ = ("timing", "rules", "solver", "horizon")

    def __init__(self, *, timing=None, rules=None, solver=None, horizon=None, **fields):
        unknown = sorted(set(fields) - set(_FIELD_PART))
        if unknown:
            raise TypeError(
                f"MPCOptions has no field {unknown[0]!r} (fields: {', '.join(FIELD_ORDER)})"
            )
        given = {"timing": timing, "rules": rules, "solver": solver, "horizon": horizon}
        for name, cls in _PARTS.items():
            part = given[name]
            if part is not None and not isinstance(part, cls):
                raise TypeError(
                    f"MPCOptions.{name} must be a {cls.__name__}, got {type(part).__name__}"
                )
            own = {k: v for k, v in fields.items() if _FIELD_PART[k] == name}
            if part is None:
                part = cls(**own)
            elif own:
                part = dataclasses.replace(part, **own)
            object.__setattr__(self, name, part)

    def __getattr__(self, name):
        part = _FIELD_PART.get(name)
        if part is None:
            raise AttributeError(f"'MPCOptions' object has no attribute {name!r}")
        return getattr(object.__getattribute__(self, part), name)

    def __setattr__(self, name, value):
        raise dataclasses.FrozenInstanceError(f"cannot assign to field {name!r}")

    def _parts(self) -> tuple:
        return (self.timing, self.rules, self.solver, self.horizon)

    def __eq__(self, other):
        return isinstance(other, MPCOptions) and self._parts() == other._parts()

    def __hash__(self):
        return hash(self._parts())

    def __repr__(self):
        changed = [
            f"{k}={getattr(self, k)!r}"
            for k in FIELD_ORDER
            if getattr(self, k) != getattr(_DEFAULT, k, object())
        ]
        return f"MPCOptions({', '.join(changed)})"

    def __reduce__(self):  # pickled to worker processes
        return (_rebuild, self._parts())

    def replace(self, **fields) -> MPCOptions:
        """A copy with ``fields`` (any part's, by name) changed."""
        return MPCOptions(
            timing=self.timing, rules=self.rules, solver=self.solver, horizon=self.horizon, **fields
        )

    def to_dict(self) -> dict:
        """:func:`options_to_dict`."""
        return options_to_dict(self)

    @classmethod
    def from_dict(cls, values: dict) -> MPCOptions:
        """:func:`options_from_dict`."""
        return options_from_dict(values)

    @classmethod
    def for_fidelity(cls, fidelity: str, **changes) -> MPCOptions:
        """:func:`options_for_fidelity`."""
        return options_for_fidelity(fidelity, **changes)

    @property
    def steps_per_replan(self) -> int:
        """Control steps between re-plans (50 at 10 Hz / 500 Hz)."""
        return round(self.replan_period / self.control_period)

    @property
    def max_history(self) -> int:
        """Entries of a plan's ``cost_history`` in the loop: the largest iteration budget + 1."""
        s = self.solver
        return max(s.cold_iterations, s.warm_iterations, s.realtime_iterations or 0) + 1

    def num_replans(self, t_f: float) -> int:
        """Re-plans of a trial that runs its full ``t_f + margin``."""
        return math.ceil((float(t_f) + self.margin) / self.replan_period - 1e-9) + 1

    def planner_config(self, vehicle, warm: bool) -> PlannerConfig:
        """The solver's static configuration for a cold or warm-started plan of ``vehicle``."""
        s, h = self.solver, self.horizon
        realtime = warm and s.realtime_iterations is not None
        if realtime:
            iterations = s.realtime_iterations
        else:
            iterations = s.warm_iterations if warm else s.cold_iterations
        opts = SolverOptions(max_iterations=iterations, rtol=s.rtol, fixed_iterations=realtime)
        spec = BezierSpec(h.num_control_points, vehicle.boundary_order, vehicle.flat_dim)
        precision = s.warm_image_precision if warm else "float64"
        gradient = s.gradient
        if gradient is None:
            gradient = "unrolled" if realtime and not h.constraints else "implicit"
        return PlannerConfig(
            spec,
            h.num_segments,
            opts,
            1e-3,
            image_precision=precision,
            constraint_options=h.constraint_options,
            polish_iterations=s.polish_iterations,
            gradient=gradient,
        )


def _rebuild(timing, rules, solver, horizon) -> MPCOptions:
    return MPCOptions(timing=timing, rules=rules, solver=solver, horizon=horizon)


def _options_unflatten(static, children) -> MPCOptions:
    timing, solver, horizon = static
    options = object.__new__(MPCOptions)
    for name, part in zip(
        ("timing", "rules", "solver", "horizon"), (timing, *children, solver, horizon), strict=True
    ):
        object.__setattr__(options, name, part)
    return options


jax.tree_util.register_pytree_node(
    MPCOptions,
    lambda o: ((o.rules,), (o.timing, o.solver, o.horizon)),
    _options_unflatten,
)


_DEFAULT = MPCOptions()


def options_to_dict(options: MPCOptions) -> dict:
    """The options as the flat JSON-able dictionary ``results.json``'s settings record:
    every field in :data:`FIELD_ORDER`, the constraint fields only when there are
    constraints, ``polish_iterations`` only when nonzero and ``gradient`` only when
    set (so that a configuration without them reads as before)."""
    optional = (
        "constraints", "constraint_options", "flight_tolerance", "polish_iterations", "gradient"
    )  # fmt: skip
    out = {k: getattr(options, k) for k in FIELD_ORDER if k not in optional}
    if options.polish_iterations:
        out["polish_iterations"] = options.polish_iterations
    if options.gradient is not None:
        out["gradient"] = options.gradient
    if options.constraints:
        out["constraints"] = [constraint_to_dict(c) for c in options.constraints]
        out["constraint_options"] = dataclasses.asdict(options.constraint_options)
        out["flight_tolerance"] = options.flight_tolerance
    return out


def options_from_dict(values: dict) -> MPCOptions:
    """Inverse of :func:`options_to_dict`."""
    values = dict(values)
    if "constraints" in values:
        values["constraints"] = tuple(constraint_from_dict(c) for c in values["constraints"])
    if "constraint_options" in values:
        values["constraint_options"] = ConstraintOptions(**values["constraint_options"])
    return MPCOptions(**values)


def options_for_fidelity(fidelity: str, **changes) -> MPCOptions:
    """The default options of a fidelity's loop, with ``changes``: ``"ideal"`` re-plans
    with 2 real-time iterations; ``"rendered"`` (and the tracking loop) to convergence
    (``realtime_iterations=None``) and flies no INFEASIBLE re-plan
    (``flight_tolerance=0``)."""
    if fidelity not in ("ideal", "rendered"):
        raise ValueError(f"fidelity must be 'ideal' or 'rendered', got {fidelity!r}")
    if fidelity == "rendered":
        changes = {"realtime_iterations": None, "flight_tolerance": 0.0, **changes}
    return MPCOptions(**changes)
