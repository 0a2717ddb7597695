"""Hard constraints on a plan: rows ``g ≤ 0`` that must hold along the whole trajectory.

A constraint is a frozen dataclass registered as a JAX pytree (its parameters are
leaves: they can be traced, batched and differentiated) with

* ``rows(sample: ConstraintSample) -> (c,)``: rows ``g ≤ 0`` at one time of the plan,
  from the flat derivatives, the state and the controls there (the solver enforces
  them at the N + 1 samples, the plan is checked on a grid ``dense_factor`` times
  finer after the solve);
* optionally ``hull_rows(control_points (n_k, m)) -> (h,)``: rows on the Bézier
  control points whose satisfaction implies the constraint at *every* t (the convex
  hull property: a Bézier curve lies in the convex hull of its control points, so
  ``z_i ≥ h`` for every control point gives ``z(t) ≥ h`` for all t ∈ [0, t_f]);
* ``check(vehicle)``: raise ``ValueError`` naming the constraint when it cannot apply
  to the vehicle (e.g. an altitude for a ground vehicle).

Built in: :class:`MinAltitude` (the ground, through the hull), :class:`Cylinder` and
:class:`Box` (obstacles to stay out of, inflated by a clearance, the vehicle's
radius), :class:`FieldOfView` (features inside the image shrunk by a margin and in
front of the camera) and :class:`ControlBounds` (thrust range and tilt of the
quadrotor; steering angle and forward speed of the car). docs/design.md §14 holds
the solver (an augmented Lagrangian on the structured Gauss–Newton) and the
protocol for a user's own constraint.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry.camera import Camera
from ..validation import register_checked_dataclass
from ..vehicles.state import State
from .bezier import subdivision_matrix
from .interval_bounds import control_row_bounds, obstacle_row_bounds

__all__ = [
    "Box",
    "ConstraintOptions",
    "ConstraintSample",
    "ControlBounds",
    "HashableConstraint",
    "Cylinder",
    "MinAltitude",
    "check_constraints",
    "has_hull_rows",
    "hull_rows",
    "sample_rows",
    "vehicle_control_bounds",
    "violated_at",
]


class ConstraintSample(NamedTuple):
    """What a constraint sees at one time of the plan.

    Attributes:
      flat: ``(d+1, m)`` flat outputs and their time derivatives 0..d.
      state: the :class:`~ovs_jax.State` there (no batch dims).
      controls: ``(n_u,)`` the vehicle's controls there.
      vehicle: the :class:`~ovs_jax.vehicles.FlatVehicle`.
      camera: the planner's :class:`~ovs_jax.Camera`.
      points_world: ``(M, 3)`` the image term's feature points.
      feature_mask: ``(M,)`` their weights (0: a padded slot).
    """

    flat: jax.Array
    state: State
    controls: jax.Array
    vehicle: Any
    camera: Camera
    points_world: jax.Array
    feature_mask: jax.Array


@dataclasses.dataclass(frozen=True)
class ConstraintOptions:
    """Static settings of the constrained solve (hashable; part of the jit key).

    Attributes:
      tolerance: the largest violation of a row accepted as feasible (in the row's
        units: m, px, N, rad). A plan whose worst violation on the dense grid (or on
        its control points) exceeds it is INFEASIBLE, never CONVERGED.
      outer_iterations: augmented-Lagrangian updates of the multipliers in the
        convergence mode (each after an inner Gauss–Newton solve). The real-time
        mode makes one update per solve (warm-started multipliers carry the rest
        to the next re-plan).
      initial_penalty: μ₀ of every row.
      penalty_growth: φ: a row still violated after an update gets μ ← φ μ (ALTRO's
        per-constraint update).
      max_penalty: cap on μ.
      dense_factor: the dense check runs at ``dense_factor · N + 1`` times.
      backoff: the solver enforces ``g + backoff ≤ 0``, so that a plan that meets
        its rows to the solver's accuracy meets ``g ≤ 0`` on the control points
        exactly (a violation of 0 for the hull constraints). [row units]
    """

    tolerance: float = 1e-6
    outer_iterations: int = 12
    initial_penalty: float = 10.0
    penalty_growth: float = 10.0
    max_penalty: float = 1e10
    dense_factor: int = 10
    backoff: float = 1e-5

    def __post_init__(self):
        for name in ("tolerance", "initial_penalty", "max_penalty"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"ConstraintOptions.{name} must be finite and > 0, got {value}")
        if not (math.isfinite(self.penalty_growth) and self.penalty_growth > 1):
            raise ValueError(
                f"ConstraintOptions.penalty_growth must be > 1, got {self.penalty_growth}"
            )
        if not (math.isfinite(self.backoff) and self.backoff >= 0):
            raise ValueError(f"ConstraintOptions.backoff must be >= 0, got {self.backoff}")
        if int(self.outer_iterations) < 1 or int(self.dense_factor) < 1:
            raise ValueError(
                "ConstraintOptions.outer_iterations and dense_factor must be >= 1, got "
                f"{self.outer_iterations} and {self.dense_factor}"
            )


def _field(name: str, value, shape: tuple) -> np.ndarray | jax.Array:
    """A constraint parameter as a float array of ``shape``: finite, or a ValueError
    naming the field (tracers pass unchecked)."""
    if isinstance(value, jax.core.Tracer):
        return value
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be numeric, got {type(value).__name__}") from None
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    return arr


def nonnegative_parameter(name: str, value, shape: tuple = ()):
    """A constraint parameter as a finite float array of ``shape`` with every entry
    ≥ 0, or a ValueError naming the field (tracers pass unchecked)."""
    arr = _field(name, value, shape)
    if isinstance(arr, np.ndarray) and np.any(arr < 0):
        raise ValueError(f"{name} must be >= 0, got {arr.tolist()}")
    return arr


class HashableConstraint:
    """Mixin: equality and hash by type, static fields and parameter values, so that a
    constraint can sit in a static (hashable) configuration such as
    :class:`~ovs_jax.simulation.MPCOptions` (its parameters become constants of the
    compiled loop). Built-in constraints use it; a user's own may subclass it (declare
    the dataclass with ``eq=False`` so that this ``__eq__``/``__hash__`` stay)."""

    def _key(self):
        leaves, treedef = jax.tree_util.tree_flatten(self)
        if not all(isinstance(leaf, np.ndarray | float | int) for leaf in leaves):
            return None  # traced parameters: identity
        return (type(self), treedef, tuple(np.asarray(leaf, float).tobytes() for leaf in leaves))

    def __eq__(self, other):
        key = self._key()
        return (
            self is other
            if key is None
            else (isinstance(other, HashableConstraint) and key == other._key())
        )

    def __hash__(self):
        key = self._key()
        return id(self) if key is None else hash(key)

    @property
    def name(self) -> str:
        """The constraint's name in messages: its class name."""
        return type(self).__name__

    def check(self, vehicle) -> None:
        """Raise ``ValueError`` if the constraint cannot apply to ``vehicle`` (default: it
        applies to any)."""
        del vehicle


def _smooth_norm(v):
    """``sqrt(‖v‖² + ε²)`` (ε = 1e-9): differentiable at 0."""
    return jnp.sqrt(jnp.sum(v * v) + 1e-18)


@register_checked_dataclass
@dataclasses.dataclass(frozen=True, eq=False)
class MinAltitude(HashableConstraint):
    """The ground: ``z(t) ≥ height`` for every t ∈ [0, t_f], through the convex hull.

    The altitude's Bézier curve is split into ``subdivisions`` pieces (de Casteljau,
    :func:`~ovs_jax.planning.bezier.subdivision_matrix`); every piece lies in the
    convex hull of its control points, so ``height − (D K)_{i,z} ≤ 0`` for all of
    them gives ``z(t) ≥ height`` for all t, not only at the samples. More pieces hug
    the curve closer (the hull's gap shrinks ~P²): with 20 control points the
    whole curve's hull kept the facade plans 0.47 m above the floor, 8 pieces 3 cm.

    Attributes:
      height: [m] the lowest altitude allowed (e.g. a ground clearance of 0.5 m).
      subdivisions: P ≥ 1 pieces (static).
    """

    height: float | jax.Array = 0.5
    subdivisions: int = dataclasses.field(default=8, metadata=dict(static=True))

    def __post_init__(self):
        object.__setattr__(self, "height", _field("MinAltitude.height", self.height, ()))
        p = self.subdivisions
        if isinstance(p, bool) or not isinstance(p, int) or p < 1:
            raise ValueError(f"MinAltitude.subdivisions must be an int >= 1, got {p!r}")

    def position_violation(self, position) -> float:
        """Host-side ``height − z`` at a ``(3,)`` position (> 0: violated), to refuse
        a start or goal before any solve."""
        return float(np.asarray(self.height) - np.asarray(position, float)[2])

    def check(self, vehicle) -> None:
        """The vehicle must fly: its flat outputs (x, y, z, …) carry an altitude."""
        if vehicle.flat_dim < 3:
            raise ValueError(
                f"MinAltitude needs a vehicle with an altitude flat output (z); "
                f"{type(vehicle).__name__} has {vehicle.flat_dim} flat outputs"
            )

    def rows(self, sample: ConstraintSample):
        """No sample rows (the hull rows imply them); the dense check reads
        :meth:`dense_rows`."""
        return jnp.zeros((0,), sample.flat.dtype)

    def dense_rows(self, sample: ConstraintSample):
        """``(1,)`` ``height − z``: what the dense check evaluates."""
        return jnp.reshape(self.height - sample.flat[0, 2], (1,))

    def hull_rows(self, control_points, num_fixed: int = 0):
        """``height − (D K)_{i,z}`` for the pieces' control points, less the first
        ``num_fixed`` (fixed by the start with the first ``num_fixed`` of K)."""
        d = subdivision_matrix(control_points.shape[0], self.subdivisions)
        z = jnp.asarray(d, control_points.dtype) @ control_points[:, 2]
        return self.height - z[num_fixed:]


@register_checked_dataclass
@dataclasses.dataclass(frozen=True, eq=False)
class Cylinder(HashableConstraint):
    """A vertical cylinder (a pole, a tree trunk) to stay out of:
    ``radius + clearance − ‖p_xy − center_xy‖ ≤ 0``.

    Attributes:
      center_xy: ``(2,)`` [m].
      radius: [m] > 0.
      clearance: [m] ≥ 0, the vehicle's radius.
    """

    center_xy: jax.Array = dataclasses.field(default_factory=lambda: np.zeros(2))
    radius: float | jax.Array = 1.0
    clearance: float | jax.Array = 0.0

    def __post_init__(self):
        object.__setattr__(self, "center_xy", _field("Cylinder.center_xy", self.center_xy, (2,)))
        radius = nonnegative_parameter("Cylinder.radius", self.radius)
        if isinstance(radius, np.ndarray) and radius <= 0:
            raise ValueError(f"Cylinder.radius must be > 0, got {float(radius)}")
        object.__setattr__(self, "radius", radius)
        clearance = nonnegative_parameter("Cylinder.clearance", self.clearance)
        object.__setattr__(self, "clearance", clearance)

    def position_violation(self, position) -> float:
        """Host-side inflated radius minus the horizontal distance at a ``(3,)``
        position (> 0: violated)."""
        d = np.asarray(position, float)[:2] - np.asarray(self.center_xy, float)
        return float(np.asarray(self.radius + self.clearance) - np.linalg.norm(d))

    def rows(self, sample: ConstraintSample):
        """``(1,)`` the inflated radius minus the horizontal distance to the axis."""
        d = sample.state.position[:2] - self.center_xy
        return jnp.reshape(self.radius + self.clearance - _smooth_norm(d), (1,))

    dense_rows = rows

    def interval_bounds(self, g, control_points, t_f, vehicle):
        """``(T, 1)`` bounds of the row between the grid's samples ``g (T+1, 1)``
        (:func:`~ovs_jax.planning.interval_bounds.distance_row_bounds`: the row is
        the inflated radius less a distance to the axis, 1-Lipschitz and concave
        with curvature 1/distance); None for a vehicle whose position is not its
        flat outputs (then the dense grid's samples are what is checked)."""
        reach = self.radius + self.clearance
        return obstacle_row_bounds(g, control_points, t_f, vehicle, reach, planar=True)


@register_checked_dataclass
@dataclasses.dataclass(frozen=True, eq=False)
class Box(HashableConstraint):
    """An axis-aligned box (a building, a facade) to stay out of: the signed distance
    ``sd(p) = ‖max(q, 0)‖ + min(max_i q_i, 0)``, ``q = |p − center| − half_extents``,
    must be at least the clearance: ``clearance − sd(p) ≤ 0``.

    Attributes:
      center: ``(3,)`` [m].
      half_extents: ``(3,)`` [m] > 0.
      clearance: [m] ≥ 0, the vehicle's radius.
    """

    center: jax.Array = dataclasses.field(default_factory=lambda: np.zeros(3))
    half_extents: jax.Array = dataclasses.field(default_factory=lambda: np.ones(3))
    clearance: float | jax.Array = 0.0

    def __post_init__(self):
        object.__setattr__(self, "center", _field("Box.center", self.center, (3,)))
        half = nonnegative_parameter("Box.half_extents", self.half_extents, (3,))
        if isinstance(half, np.ndarray) and np.any(half <= 0):
            raise ValueError(f"Box.half_extents must be > 0, got {half.tolist()}")
        object.__setattr__(self, "half_extents", half)
        clearance = nonnegative_parameter("Box.clearance", self.clearance)
        object.__setattr__(self, "clearance", clearance)

    def position_violation(self, position) -> float:
        """Host-side clearance minus the signed distance at a ``(3,)`` position
        (> 0: violated)."""
        q = np.abs(np.asarray(position, float) - self.center) - self.half_extents
        sd = np.linalg.norm(np.maximum(q, 0.0)) + min(float(np.max(q)), 0.0)
        return float(np.asarray(self.clearance) - sd)

    def rows(self, sample: ConstraintSample):
        """``(1,)`` clearance minus the signed distance to the box."""
        q = jnp.abs(sample.state.position - self.center) - self.half_extents
        outside = _smooth_norm(jnp.maximum(q, 0.0)) - 1e-9
        inside = jnp.minimum(jnp.max(q), 0.0)
        return jnp.reshape(self.clearance - (outside + inside), (1,))

    dense_rows = rows

    def interval_bounds(self, g, control_points, t_f, vehicle):
        """``(T, 1)`` bounds of the row between the grid's samples ``g (T+1, 1)``
        (:func:`~ovs_jax.planning.interval_bounds.distance_row_bounds`: the signed
        distance to a convex box is 1-Lipschitz and convex, with curvature at most
        1/distance outside it); None for a vehicle whose position is not its flat
        outputs."""
        return obstacle_row_bounds(g, control_points, t_f, vehicle, self.clearance, planar=False)


@register_checked_dataclass
@dataclasses.dataclass(frozen=True, eq=False)
class ControlBounds(HashableConstraint):
    """The vehicle's own limits as hard bounds (None: that bound off).

    Quadrotor: ``thrust = (T_min, T_max)`` [N] and ``tilt`` [rad], the largest angle
    between the body z axis and the vertical (rows ``T_min − T``, ``T − T_max``,
    ``cos(tilt) − R_33``). Car: ``speed = (v_min, v_max)`` [m/s] and ``steering``
    [rad], the largest |φ| (rows ``v_min − v``, ``v − v_max``, ``|φ| − steering``,
    the last as two rows ±φ − steering).

    Attributes:
      thrust: ``(2,)`` or None.
      tilt: ``()`` in (0, π/2], or None.
      speed: ``(2,)`` or None.
      steering: ``()`` in (0, π/2), or None.
      steering_min_speed: [m/s] the steering bound applies where the speed exceeds
        it (static; at a standstill the path does not define the steering angle:
        the car sets it before it moves).
    """

    thrust: jax.Array | None = None
    tilt: float | jax.Array | None = None
    speed: jax.Array | None = None
    steering: float | jax.Array | None = None
    steering_min_speed: float = dataclasses.field(default=0.1, metadata=dict(static=True))

    def __post_init__(self):
        for name, shape in (("thrust", (2,)), ("speed", (2,))):
            value = getattr(self, name)
            if value is None:
                continue
            arr = _field(f"ControlBounds.{name}", value, shape)
            if isinstance(arr, np.ndarray) and not arr[0] < arr[1]:
                raise ValueError(
                    f"ControlBounds.{name} must be (lower, upper) with lower < upper, got "
                    f"{arr.tolist()}"
                )
            object.__setattr__(self, name, arr)
        for name, top in (("tilt", math.pi / 2), ("steering", math.pi / 2)):
            value = getattr(self, name)
            if value is None:
                continue
            arr = _field(f"ControlBounds.{name}", value, ())
            if isinstance(arr, np.ndarray) and not 0 < float(arr) <= top:
                raise ValueError(f"ControlBounds.{name} must be in (0, π/2] rad, got {float(arr)}")
            object.__setattr__(self, name, arr)
        if all(getattr(self, n) is None for n in ("thrust", "tilt", "speed", "steering")):
            raise ValueError(
                "ControlBounds needs at least one bound (thrust, tilt, speed, steering)"
            )

    def check(self, vehicle) -> None:
        """Each bound set must be one the vehicle's controls have."""
        named = vehicle.named_controls(jnp.zeros((1, vehicle.num_controls)))
        for bound, part in (
            ("thrust", "thrust"),
            ("tilt", "thrust"),
            ("speed", "speed"),
            ("steering", "steering"),
        ):
            if getattr(self, bound) is not None and not hasattr(named, part):
                raise ValueError(
                    f"ControlBounds.{bound} does not apply to {type(vehicle).__name__}: its "
                    f"controls are {tuple(named._fields)}"
                )

    def rows(self, sample: ConstraintSample):
        """The bound rows that are set (see the class docstring)."""
        named = sample.vehicle.named_controls(sample.controls)
        rows = []
        if self.thrust is not None:
            rows += [self.thrust[0] - named.thrust, named.thrust - self.thrust[1]]
        if self.tilt is not None:
            rows.append(jnp.cos(self.tilt) - sample.state.rotation[2, 2])
        if self.speed is not None:
            rows += [self.speed[0] - named.speed, named.speed - self.speed[1]]
        if self.steering is not None:
            # at a standstill the path does not define the steering angle (the car
            # sets it before it moves): bounded only above steering_min_speed
            moving = named.speed > self.steering_min_speed
            rows += [
                jnp.where(moving, named.steering - self.steering, -1.0),
                jnp.where(moving, -named.steering - self.steering, -1.0),
            ]
        return jnp.stack([jnp.asarray(r, sample.flat.dtype).reshape(()) for r in rows])

    dense_rows = rows

    def interval_bounds(self, g, control_points, t_f, vehicle):
        """``(T, r)`` the quadrotor's thrust and tilt rows, the car's speed rows bounded
        between the samples ``g (T+1, r)`` (:func:`.interval_bounds.control_row_bounds`;
        the car's steering checked at the samples); None when none is."""
        return control_row_bounds(self, g, control_points, t_f, vehicle)


def constraint_name(constraint) -> str:
    """The constraint's ``name`` (its class name by default)."""
    return getattr(constraint, "name", type(constraint).__name__)


def violated_at(constraints, position) -> tuple[str, float] | None:
    """``(name, excess)`` of the first of ``constraints`` with a host-side
    ``position_violation`` (``MinAltitude``, ``Cylinder``, ``Box``) that a ``(3,)``
    position violates by more than 1e-6 (a fixed start or goal: no plan meets it)."""
    for c in constraints:
        check = getattr(c, "position_violation", None)
        if check is not None and (excess := check(np.asarray(position, float))) > 1e-6:
            return constraint_name(c), excess
    return None


def check_constraints(constraints, vehicle) -> tuple:
    """Check a user's ``constraints`` (a sequence of constraint objects) against the
    vehicle: each must have ``rows`` and be a pytree whose leaves are numbers (its
    parameters), and apply to the vehicle (its ``check``). Returns them as a tuple;
    raises ``TypeError``/``ValueError`` naming the constraint."""
    if constraints is None:
        return ()
    if not isinstance(constraints, list | tuple):
        constraints = (constraints,)
    out = []
    for i, c in enumerate(constraints):
        label = f"constraints[{i}] ({constraint_name(c)})"
        if not callable(getattr(c, "rows", None)):
            raise TypeError(
                f"{label} must have a rows(sample) -> (c,) method returning rows g <= 0 "
                "(see ovs_jax.planning.constraints)"
            )
        for leaf in jax.tree_util.tree_leaves(c):
            if not (
                isinstance(leaf, jax.core.Tracer)
                or np.issubdtype(np.asarray(leaf).dtype, np.number)
            ):
                raise TypeError(
                    f"{label} is not a pytree of numbers: register it with "
                    "jax.tree_util.register_dataclass (parameters as data fields), got a "
                    f"leaf of type {type(leaf).__name__}"
                )
            if not isinstance(leaf, jax.core.Tracer) and not np.all(
                np.isfinite(np.asarray(leaf, float))
            ):
                raise ValueError(f"{label} has a non-finite parameter: {np.asarray(leaf).tolist()}")
        check = getattr(c, "check", None)
        if check is not None:
            check(vehicle)
        out.append(c)
    return tuple(out)


def _dense(constraint, sample: ConstraintSample):
    fn = getattr(constraint, "dense_rows", None)
    return constraint.rows(sample) if fn is None else fn(sample)


def sample_rows(constraints: tuple, sample: ConstraintSample, dense: bool = False):
    """``(c,)`` every constraint's rows at one sample, concatenated (``dense``: the rows
    the dense check evaluates, which for hull constraints are their sample form)."""
    parts = [(_dense(c, sample) if dense else c.rows(sample)) for c in constraints]
    parts = [jnp.reshape(p, (-1,)).astype(sample.flat.dtype) for p in parts]
    return jnp.concatenate(parts) if parts else jnp.zeros((0,), sample.flat.dtype)


def has_hull_rows(constraint) -> bool:
    """Whether the constraint has ``hull_rows`` (rows on the control points that imply
    it at every t)."""
    return callable(getattr(constraint, "hull_rows", None))


def hull_rows(constraints: tuple, control_points, num_fixed: int = 0):
    """``(h,)`` the hull rows of the constraints that have them, concatenated (rows that
    only the first ``num_fixed`` control points, fixed by the start, determine are
    left out by each constraint)."""
    parts = [
        jnp.reshape(c.hull_rows(control_points, num_fixed), (-1,))
        for c in constraints
        if has_hull_rows(c)
    ]
    return jnp.concatenate(parts) if parts else jnp.zeros((0,), control_points.dtype)


def vehicle_control_bounds(vehicle) -> ControlBounds:
    """The vehicle's own limits as a :class:`ControlBounds` (``--control-bounds``): its
    ``control_bounds()`` if it has one; a car (``max_steering``): its steering limit; a
    vehicle with a thrust: its default weights' thrust range and a 60° tilt.
    ``ValueError`` for a vehicle with none of these."""
    own = getattr(vehicle, "control_bounds", None)
    if callable(own):
        return own()
    if hasattr(vehicle, "max_steering"):
        return ControlBounds(steering=float(vehicle.max_steering))
    named = vehicle.named_controls(jnp.zeros((1, vehicle.num_controls)))
    bounds = getattr(vehicle.default_weights(), "thrust_bounds", None)
    if hasattr(named, "thrust") and bounds is not None:
        low, high = np.asarray(bounds, float).tolist()
        return ControlBounds(thrust=(low, high), tilt=math.pi / 3)
    raise ValueError(
        f"{type(vehicle).__name__} has no control limits to bound: give it a "
        "control_bounds() -> ovs_jax.planning.ControlBounds"
    )
