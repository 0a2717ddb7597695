"""The planning problem: everything one trajectory optimization reads, as one pytree.

:class:`PlanningProblem` carries the data (its leaves can be traced, batched with
``vmap`` and differentiated); :class:`PlannerConfig` carries the static
configuration (Bézier layout, sample count, solver options), a jit cache key.
:class:`PlanRequest` and :class:`SolveSettings` are the same as a caller gives them
(:func:`ovs_jax.optimize_trajectory`'s arguments, unchecked); ``prepare`` checks
them and builds both;
the MPC loop of :mod:`ovs_jax.simulation` builds them directly.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from ..geometry.camera import Camera
from ..vehicles.state import HoverGoal, State
from .bezier import BezierSpec
from .constraints import ConstraintOptions
from .solver import SolverOptions

__all__ = [
    "GRADIENT_RULES",
    "Features",
    "PlanRequest",
    "PlannerConfig",
    "PlanningProblem",
    "SolveSettings",
    "WarmStart",
    "check_gradient_rule",
    "plan_arguments",
]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Features:
    """The matched features of the image term.

    Attributes:
      points: ``(M, 3)`` feature points P_i in the planning frame [m].
      pixels: ``(M, 2)`` their pixels p_i in the goal image [px].
      mask: ``(M,)`` weights in [0, 1]; 0 masks a padded slot. The feature weights
        of the cost are ``mask_i / Σ mask``.
    """

    points: jax.Array
    pixels: jax.Array
    mask: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class WarmStart:
    """A previous plan to start from (MPC): the new initial guess fits its flat
    derivatives at ``offset + t`` (past its ``t_f`` it hovers).

    Attributes:
      control_points: ``(n_k', m)`` its Bézier control points.
      t_f: ``()`` its final time [s].
      offset: ``()`` time elapsed on it since it was planned [s].
    """

    control_points: jax.Array
    t_f: jax.Array
    offset: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PlanningProblem:
    """One OVS/PBVS trajectory optimization (no batch dims inside the solver).

    Attributes:
      start: the current :class:`~ovs_jax.State`.
      start_derivatives: what the state does not fix but the start boundary needs
        (vehicle-specific; the quadrotor's
        :class:`~ovs_jax.vehicles.StartDerivatives`).
      goal: the equilibrium :class:`~ovs_jax.HoverGoal`.
      features: :class:`Features` of the image term.
      camera: the :class:`~ovs_jax.Camera` that projects them.
      t_f: ``()`` final time [s].
      weights: the vehicle's cost weights (``weights.image`` is H; 0 gives PBVS).
      vehicle: the :class:`~ovs_jax.vehicles.FlatVehicle`.
      warm_start: a :class:`WarmStart`, or None for a cold start (paper eq. 2).
      constraints: a tuple of hard constraints (:mod:`ovs_jax.planning.constraints`);
        ``()`` for the unconstrained problem of the paper.
      multipliers: the augmented Lagrangian's starting
        :class:`~ovs_jax.planning.augmented.Multipliers` (a previous plan's, shifted:
        MPC), or None for λ = 0, μ = μ₀.
      target_motion: a :class:`~ovs_jax.planning.moving_goal.TargetMotion`: the goal
        and the features ride on a moving target (``goal`` and ``features.points``
        are where they are at the plan's start; the plan meets the goal where the
        motion carries it at ``t_f``, with its velocity), or None for a goal at rest.
    """

    start: State
    start_derivatives: Any
    goal: HoverGoal
    features: Features
    camera: Camera
    t_f: jax.Array
    weights: Any
    vehicle: Any
    warm_start: WarmStart | None = None
    constraints: tuple = ()
    multipliers: Any = None
    target_motion: Any = None


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    """Static configuration of a solve (hashable: a jit cache key).

    Attributes:
      spec: the :class:`~ovs_jax.planning.bezier.BezierSpec` (n_k, b, m).
      num_segments: N; the cost is sampled at t_k = k t_f / N, k = 0..N.
      options: :class:`~ovs_jax.planning.solver.SolverOptions`.
      smooth_weight: weight of the snap rows of the cold-start fit (paper eq. 2).
      polish_iterations: exact-Newton steps after Gauss–Newton (0: none).
      compare_cold_start: with a warm start, start from whichever of the warm fit and
        the cold start (eq. 2) costs less (the one-shot
        :func:`ovs_jax.optimize_trajectory` does; the MPC loop, whose warm starts are
        its own previous plans, does not pay for the extra evaluations).
      image_precision: ``"float64"`` or ``"float32"``: the precision of the image
        term's per-point work in the Gauss–Newton normal equations (projections, the
        28 Gram and gradient sums over the features; :func:`~ovs_jax.planning.cost.
        image_normal`). "float32" runs batches of ideal trials faster on a CPU. The
        line search's trial costs (and so the convergence mode's final cost) stay
        in the problem's precision; the Gram matrix, the gradient and the cost
        that comes with them (the Armijo reference, the reported initial cost, and
        in real-time iterations the cost of every trial point but the last, which
        are judged by the normal equations evaluated there) are good to ~1e-7
        relative. Without x64 everything is float32 anyway.
      constraint_options: :class:`~ovs_jax.planning.constraints.ConstraintOptions`
        of the constrained solve (read only when the problem has constraints).
      gradient: how the solve is differentiated (:data:`GRADIENT_RULES`):
        ``"implicit"``, the implicit-function rule at the optimum (reverse mode; a
        differentiated solve is polished first: :mod:`ovs_jax.planning.implicit`), or
        ``"unrolled"``, the iterations as they ran (no custom rule, no polishing: the
        derivative of the computation the forward pass made; a converging solve runs
        its reverse-differentiable form, ``SolverOptions.reverse_differentiable``).
        Unconstrained solves only.
    """

    spec: BezierSpec
    num_segments: int
    options: SolverOptions
    smooth_weight: float = 1e-3
    polish_iterations: int = 0
    compare_cold_start: bool = False
    image_precision: str = "float64"
    constraint_options: ConstraintOptions = ConstraintOptions()
    gradient: str = "implicit"

    def __post_init__(self):
        check_image_precision(self.image_precision, "image_precision")
        check_gradient_rule(self.gradient, "PlannerConfig.gradient")

    @property
    def gram_dtype(self):
        """The dtype of the image term's per-point sums: None (the problem's) or float32."""
        return None if self.image_precision == "float64" else jnp.float32


IMAGE_PRECISIONS = ("float64", "float32")
"""The values of :attr:`PlannerConfig.image_precision`."""

GRADIENT_RULES = ("implicit", "unrolled")
"""The values of :attr:`PlannerConfig.gradient`."""


def check_gradient_rule(value, name: str) -> None:
    """Raise ``ValueError`` unless ``value`` is one of :data:`GRADIENT_RULES`."""
    if value not in GRADIENT_RULES:
        raise ValueError(f"{name} must be one of {GRADIENT_RULES}, got {value!r}")


def check_image_precision(value, name: str) -> None:
    """Raise ValueError naming ``name`` unless ``value`` is one of :data:`IMAGE_PRECISIONS`."""
    if value not in IMAGE_PRECISIONS:
        raise ValueError(f"{name} must be one of {IMAGE_PRECISIONS}, got {value!r}")


class PlanRequest(NamedTuple):
    """What to plan: the problem's arguments of :func:`~ovs_jax.optimize_trajectory` (same
    names, meanings and shapes), unchecked until :func:`prepare`."""

    start: State
    goal: HoverGoal
    points_world: object
    goal_pixels: object
    camera: Camera
    t_f: object
    weights: object = None
    vehicle: Any = None
    feature_mask: object = None
    start_derivatives: object = None
    init: Any = None
    init_offset: object = 0.0
    constraints: tuple = ()
    target_motion: Any = None


class SolveSettings(NamedTuple):
    """How to solve it: the solver's arguments of :func:`~ovs_jax.optimize_trajectory` (n_k,
    N, the iteration budget and tolerance, the Jacobian, the cold start's smoothing,
    polish steps, real-time iterations, the constrained solve's options)."""

    num_control_points: int = 20
    num_segments: int = 64
    max_iterations: int = 50
    rtol: float = 1e-7
    jacobian: str = "exact"
    smooth_weight: float = 1e-3
    polish_iterations: int = 0
    fixed_iterations: bool = False
    constraint_options: ConstraintOptions | None = None


def plan_arguments(*args, **kwargs) -> tuple[PlanRequest, SolveSettings]:
    """:func:`~ovs_jax.optimize_trajectory`'s arguments (positional and keyword, the same
    names) split into the :class:`PlanRequest` and the :class:`SolveSettings`
    (``TypeError`` for a name that is neither)."""
    settings = {k: kwargs.pop(k) for k in SolveSettings._fields if k in kwargs}
    return PlanRequest(*args, **kwargs), SolveSettings(**settings)
