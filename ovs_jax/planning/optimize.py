"""OVS / PBVS trajectory optimization: the public entry point (paper §II-B–D).

:func:`optimize_trajectory` checks its arguments and builds a
:class:`~ovs_jax.planning.PlanningProblem` (:func:`prepare`), then runs
:func:`solve` — boundary conditions and initial guess (:mod:`.discretization`),
the structured Gauss–Newton solver (:mod:`.solver`, differentiable through
:mod:`.implicit`), the plan sampled back through the vehicle's flatness map — as
one jitted function. Batches (speed sweeps) are a ``vmap`` of it.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import compilation
from ..geometry.camera import DEFAULT_NEAR, Camera, world_to_camera
from ..validation import as_float_array, check_int, check_positive, is_concrete
from ..vehicles.defaults import default_vehicle
from ..vehicles.protocol import FlatVehicle, check_vehicle_shapes, is_flat_vehicle
from ..vehicles.state import HoverGoal, State
from . import bezier as bz
from .augmented import shift_multipliers
from .boundary_check import check_boundary_constraints
from .constraints import ConstraintOptions, check_constraints
from .cost import mean_pixel_error
from .discretization import discretize
from .implicit import differentiable_solution
from .moving_goal import TargetMotion, check_target_motion
from .packing import PackedLayout, pack_problem, unpack_problem
from .problem import (
    Features,
    PlannerConfig,
    PlanningProblem,
    PlanRequest,
    SolveSettings,
    WarmStart,
    plan_arguments,
)
from .solver import SolverOptions, SolverStatus
from .trajectory import Trajectory

__all__ = [
    "PackedLayout",
    "PlanRequest",
    "PreparedProblem",
    "SolveSettings",
    "batch_axes",
    "check_planner_constants",
    "compiled_solve",
    "optimize_trajectory",
    "pack_problem",
    "plan_arguments",
    "prepare",
    "solve",
    "unpack_problem",
]


def solve(problem: PlanningProblem, config: PlannerConfig) -> Trajectory:
    """One solve (no batch dims; pure and jittable). See :func:`optimize_trajectory`."""
    disc = discretize(problem, config)
    s_opt, info, multipliers = differentiable_solution(config, problem)
    k_opt = bz.control_points(config.spec, s_opt, disc.k_r)
    st, controls = problem.vehicle.flat_to_state_and_controls(disc.flats(s_opt))
    features = problem.features
    status = info.status
    if features.points.shape[0] > 0:
        ks = jnp.arange(disc.times.shape[0])
        img = jax.vmap(
            lambda p, r, k: mean_pixel_error(
                problem.camera, disc.data_at(k).points_world, features.pixels, features.mask, p, r
            )
        )(st.position, st.rotation, ks)
        # At the goal (the last sample, hovering there) the features must be in front
        # of the camera: their goal pixels were seen from there.
        last = disc.data_at(ks[-1]).points_world
        depth = world_to_camera(last, st.position[-1], st.rotation[-1], problem.camera)
        in_front = jnp.any((depth[:, 2] > DEFAULT_NEAR) & (features.mask > 0))
        blind = (jnp.asarray(problem.weights.image) > 0) & ~in_front
        status = jnp.where(
            (status != SolverStatus.NONFINITE) & blind, SolverStatus.FEATURES_BEHIND_CAMERA, status
        )
    else:
        img = jnp.zeros_like(disc.times)
    feasible = getattr(problem.vehicle, "plan_feasible", None)
    if feasible is not None:
        status = jnp.where(
            (status != SolverStatus.NONFINITE) & ~feasible(disc.flats(s_opt)),
            SolverStatus.CONTROL_LIMITS,
            status,
        )
    if problem.constraints:
        # the worst violation the solve's last dense check found on this plan
        infeasible = info.max_violation > config.constraint_options.tolerance
        status = jnp.where(
            (status != SolverStatus.NONFINITE) & infeasible, SolverStatus.INFEASIBLE, status
        )
    info = dataclasses.replace(info, status=status.astype(info.status.dtype))
    return Trajectory(
        times=disc.times,
        position=st.position,
        velocity=st.velocity,
        rotation=st.rotation,
        angular_velocity=st.angular_velocity,
        controls=controls,
        image_error=img,
        control_points=k_opt,
        t_f=problem.t_f,
        info=info,
        vehicle=problem.vehicle,
        multipliers=multipliers,
    )


_UNBATCHED = None
_CORE_NDIMS = dict(
    start=(1, 1, 2, 1),
    start_derivatives=0,  # every leaf a per-start scalar
    goal=(1, 0),
    features=(2, 2, 1),
    camera=_UNBATCHED,
    t_f=(0,),
    weights=_UNBATCHED,
    vehicle=_UNBATCHED,
    warm_start=(2, 0, 0),
    constraints=_UNBATCHED,
    multipliers=(2, 2, 1, 1, 1),
    target_motion=(1, 0, 0, 0),
)


def _core_ndims(problem: PlanningProblem) -> tuple:
    """Per leaf of ``problem``: its unbatched rank, or None for a leaf never batched."""
    ndims = []
    for field in dataclasses.fields(PlanningProblem):
        count = len(jax.tree_util.tree_leaves(getattr(problem, field.name)))
        nds = _CORE_NDIMS[field.name]
        if nds is _UNBATCHED or count == 0:  # never batched, or an absent (None) field
            ndims += [None] * count
        else:
            ndims += [nds] * count if isinstance(nds, int) else list(nds)
    return tuple(ndims)


_NDIMS_BY_TREEDEF: dict = {}


def batch_axes(problem: PlanningProblem) -> tuple:
    """Per leaf of ``problem`` (in ``tree_leaves`` order): 0 where the leaf carries one
    leading batch dimension beyond its unbatched rank, else None.

    Raises ``ValueError`` for more than one batch dim or batch sizes that disagree.
    """
    leaves, treedef = jax.tree_util.tree_flatten(problem)
    if treedef not in _NDIMS_BY_TREEDEF:
        _NDIMS_BY_TREEDEF[treedef] = _core_ndims(problem)
    axes, sizes = [], set()
    for leaf, nd in zip(leaves, _NDIMS_BY_TREEDEF[treedef], strict=True):
        extra = 0 if nd is None else np.ndim(leaf) - nd
        if extra > 1:
            raise ValueError(
                f"at most one batch dimension is supported, got shape {np.shape(leaf)}"
            )
        axes.append(0 if extra == 1 else None)
        if extra == 1:
            sizes.add(np.shape(leaf)[0])
    if len(sizes) > 1:
        raise ValueError(f"batched inputs disagree on the batch size: {sorted(sizes)}")
    return tuple(axes)


class PreparedProblem(NamedTuple):
    """What :func:`prepare` returns.

    Attributes:
      problem: the checked :class:`~ovs_jax.planning.PlanningProblem` (host arrays).
      config: its :class:`~ovs_jax.planning.PlannerConfig`.
      axes: :func:`batch_axes` of ``problem``.
    """

    problem: PlanningProblem
    config: PlannerConfig
    axes: tuple


@functools.lru_cache(maxsize=128)
def compiled_solve(axes: tuple, config: PlannerConfig, layout: PackedLayout | None = None):
    """The jitted :func:`solve` for this batch layout and configuration. With a
    ``layout`` (see :func:`pack_problem`) it takes the packed arrays ``(unbatched (n,),
    batched (B, m))``; without, the problem's leaves as a list."""
    batched = any(a is not None for a in axes)
    # The package's compile options suit the exact normal equations; the paper's
    # forward-difference Jacobian (49 residual passes an iteration) ran 1.7x slower
    # per iteration with them, so it gets XLA's defaults (ovs_jax.compilation).
    jit = compilation.jit if config.options.jacobian == "exact" else jax.jit
    if layout is None:

        def from_leaves(treedef, leaves):
            return solve(jax.tree_util.tree_unflatten(treedef, leaves), config)

        @functools.partial(jit, static_argnums=0)
        def leaves_fn(treedef, leaves):
            if batched:
                return jax.vmap(lambda ls: from_leaves(treedef, ls), in_axes=(list(axes),))(leaves)
            return from_leaves(treedef, leaves)

        return leaves_fn

    def packed_fn(flat, flat_batched):
        if batched:
            return jax.vmap(lambda b: solve(unpack_problem(layout, flat, b), config))(flat_batched)
        return solve(unpack_problem(layout, flat, flat_batched), config)

    return jit(packed_fn)


def optimize_trajectory(
    start: State,
    goal: HoverGoal,
    points_world,
    goal_pixels,
    camera: Camera,
    t_f,
    *,
    weights=None,
    vehicle: FlatVehicle | None = None,
    num_control_points: int = 20,
    num_segments: int = 64,
    init: Trajectory | None = None,
    init_offset=0.0,
    max_iterations: int = 50,
    feature_mask=None,
    start_derivatives=None,
    rtol: float = 1e-7,
    jacobian: str = "exact",
    smooth_weight: float = 1e-3,
    polish_iterations: int = 0,
    fixed_iterations: bool = False,
    constraints=(),
    constraint_options: ConstraintOptions | None = None,
    target_motion: TargetMotion | None = None,
) -> Trajectory:
    """Optimize a dynamically feasible trajectory from ``start`` to the hover ``goal``.

    Minimizes ``J(ξ) = ½ h(ξ)ᵀ h(ξ)`` (:mod:`ovs_jax.planning.cost`) over the Bézier
    nullspace weights ξ = vec(S) with ``K = B_N S + K_R`` (paper eq. 1), so the
    boundary conditions (for the quadrotor p, v, R, ω, T, Ṫ at the start; hover at the
    goal) hold exactly. OVS: ``weights.image > 0``; PBVS: ``Weights.pbvs()`` (H = 0).

    Args:
      start: current :class:`~ovs_jax.State` (any state, e.g. mid-flight for MPC).
      goal: :class:`~ovs_jax.HoverGoal`; its yaw is unwrapped to within π of the start
        heading.
      points_world: ``(M, 3)`` feature points P_i in the planning frame.
      goal_pixels: ``(M, 2)`` their pixels p_i in the goal image.
      camera: the :class:`~ovs_jax.Camera` whose projection the image term uses.
      t_f: final time [s] > 0. ``(B,)`` solves a speed sweep in one call.
      weights: the vehicle's cost weights (default: ``vehicle.default_weights()``,
        for the quadrotor the authors' OVS :class:`~ovs_jax.Weights`).
      vehicle: the :class:`~ovs_jax.vehicles.FlatVehicle` (default:
        :func:`ovs_jax.vehicles.default_vehicle`, the paper's quadrotor).
      num_control_points: n_k (> 2(b+1); > 8 for the quadrotor); num_segments: N.
      init: a previous :class:`Trajectory` to warm-start from (MPC); the new
        initial guess fits its flat outputs at ``init_offset + t`` (past its t_f it
        hovers): all derivatives when it has ``num_control_points`` control points,
        its positions (with the cold start's smoothing) when it has another number.
        The solve starts from whichever of this fit and the cold start (eq. 2)
        costs less, so a poor ``init`` cannot end worse than where a cold solve
        begins.
      init_offset: [s], time elapsed on ``init`` since it was planned.
      max_iterations: Gauss–Newton iteration cap.
      feature_mask: optional ``(M,)`` weights in [0, 1]; 0 masks a padded slot.
        Feature weights are ``mask_i / Σ mask``.
      start_derivatives: what the start state does not fix (vehicle-specific; for the
        quadrotor a :class:`~ovs_jax.vehicles.StartDerivatives` with T, Ṫ, γ̈, γ⃛ —
        MPC passes the values of the plan being flown, so that consecutive plans join
        smoothly). Default: ``vehicle.default_start()`` (the quadrotor's
        altitude-hold thrust ``m|g|/max(R_33, 0.5)``, zero rates).
      rtol: relative cost-decrease tolerance.
      jacobian: ``"exact"`` (default) or ``"forward_difference"`` (the paper's method).
      smooth_weight: weight w of the snap rows in the eq. 2 (cold-start)
        initialization. A warm start instead fits derivatives 0..d of ``init``.
      polish_iterations: exact-Newton steps after Gauss–Newton (0: none). Use a
        few (e.g. 3) when differentiating the solution or comparing it with finite
        differences: they converge S* to machine precision. When the solve is
        differentiated (``jax.grad``, ``jax.vjp``) at least
        :data:`~ovs_jax.planning.implicit.DIFFERENTIATION_POLISH` steps run anyway.
        With ``constraints`` they are Newton steps on the KKT conditions of the
        active rows (:func:`~ovs_jax.planning.implicit.kkt_polish`), which converge
        the plan and its multipliers beyond the constraint tolerance.
      fixed_iterations: run exactly ``max_iterations`` iterations, branch-free
        (real-time iterations; see :class:`~ovs_jax.planning.SolverOptions`): for
        batches (``vmap``) and a bounded cost per MPC tick.
      target_motion: a :class:`~ovs_jax.planning.moving_goal.TargetMotion`: the goal
        and the features ride on a moving target (``goal`` and ``points_world`` are
        where they are at t = 0); the plan ends where the motion carries the goal at
        ``t_f``, moving with it (docs/design.md §15), and ``jax.grad`` with respect to
        its fields is the plan's sensitivity to the prediction. None: a goal at rest.

    Batching: a leading batch dim on ``t_f``, on the start state fields, on the
    goal fields, on ``points_world`` / ``goal_pixels`` / ``feature_mask`` or on the
    start derivatives (all batched ones the same size B) vmaps the solve; the result
    has leading dim B.

    Returns:
      :class:`Trajectory` (check ``traj.info.status``, a :class:`SolverStatus`: an OVS
      plan whose features are all behind the camera at the goal pose, where their
      goal pixels were seen from, is ``FEATURES_BEHIND_CAMERA``; one that breaks the
      vehicle's control limits (its optional ``plan_feasible``) is ``CONTROL_LIMITS``;
      never raises inside
      jit).

    Raises:
      ValueError: malformed input (shapes, NaN/inf, t_f ≤ 0, H > 0 with no
        features, goal equal to start; what the vehicle's optional ``check_problem``
        refuses, e.g. a goal behind the car).
      TypeError: an argument of the wrong type.
    """
    request = PlanRequest(
        start,
        goal,
        points_world,
        goal_pixels,
        camera,
        t_f,
        weights=weights,
        vehicle=vehicle,
        feature_mask=feature_mask,
        start_derivatives=start_derivatives,
        init=init,
        init_offset=init_offset,
        constraints=constraints,
        target_motion=target_motion,
    )
    settings = SolveSettings(
        num_control_points=num_control_points,
        num_segments=num_segments,
        max_iterations=max_iterations,
        rtol=rtol,
        jacobian=jacobian,
        smooth_weight=smooth_weight,
        polish_iterations=polish_iterations,
        fixed_iterations=fixed_iterations,
        constraint_options=constraint_options,
    )
    problem, config, axes = prepare(request, settings)
    packed = pack_problem(problem, axes)
    if packed is None:
        leaves, treedef = jax.tree_util.tree_flatten(problem)
        return compiled_solve(axes, config)(treedef, leaves)
    layout, flat, flat_batched = packed
    return compiled_solve(axes, config, layout)(flat, flat_batched)


def _check_start_derivatives(start_derivatives):
    """Every leaf of the vehicle's start derivatives a float array (finite when concrete)."""
    leaves, treedef = jax.tree_util.tree_flatten(start_derivatives)
    try:
        checked = [as_float_array(leaf, "start_derivatives", batch=True) for leaf in leaves]
    except (TypeError, ValueError):  # again, for a message that names the field
        for path, leaf in jax.tree_util.tree_flatten_with_path(start_derivatives)[0]:
            as_float_array(leaf, "start_derivatives" + jax.tree_util.keystr(path), batch=True)
        raise
    if all(c is leaf for c, leaf in zip(checked, leaves, strict=True)):
        return start_derivatives
    return jax.tree_util.tree_unflatten(treedef, checked)


def check_planner_constants(camera, vehicle, weights):
    """Check the inputs that stay fixed over a flight: ``camera`` a
    :class:`~ovs_jax.Camera`, ``vehicle`` a :class:`~ovs_jax.vehicles.FlatVehicle`,
    ``weights`` its cost weights (None: ``vehicle.default_weights()``). Returns the
    weights; raises ``TypeError`` naming the argument."""
    if not isinstance(camera, Camera):
        raise TypeError(f"camera must be an ovs_jax.Camera, got {type(camera).__name__}")
    if not is_flat_vehicle(vehicle):
        raise TypeError(
            f"vehicle must implement ovs_jax.vehicles.FlatVehicle, got {type(vehicle).__name__}"
        )
    weights = vehicle.default_weights() if weights is None else weights
    if not hasattr(weights, "image"):
        raise TypeError(
            f"weights must be the vehicle's cost weights (e.g. ovs_jax.Weights), "
            f"got {type(weights).__name__}"
        )
    return weights


def prepare(request: PlanRequest, settings: SolveSettings | None = None) -> PreparedProblem:
    """Check a :class:`PlanRequest` solved with :class:`SolveSettings` (the arguments
    of :func:`optimize_trajectory`, same meaning; :func:`plan_arguments` splits them)
    and build the :class:`~ovs_jax.planning.PlanningProblem`, its
    :class:`~ovs_jax.planning.PlannerConfig` and its batch axes."""
    if not isinstance(request, PlanRequest):
        raise TypeError(f"request must be a PlanRequest, got {type(request).__name__}")
    settings = SolveSettings() if settings is None else settings
    if not isinstance(settings, SolveSettings):
        raise TypeError(f"settings must be a SolveSettings, got {type(settings).__name__}")
    start, goal, points_world, goal_pixels, camera, t_f = request[:6]
    weights, vehicle, feature_mask, start_derivatives = request[6:10]
    init, init_offset, constraints, target_motion = request[10:]
    num_control_points, num_segments, max_iterations, rtol, jacobian = settings[:5]
    smooth_weight, polish_iterations, fixed_iterations, constraint_options = settings[5:]
    vehicle = default_vehicle() if vehicle is None else vehicle
    if not isinstance(start, State):
        raise TypeError(f"start must be an ovs_jax.State, got {type(start).__name__}")
    if not isinstance(goal, HoverGoal):
        raise TypeError(f"goal must be an ovs_jax.HoverGoal, got {type(goal).__name__}")
    weights = check_planner_constants(camera, vehicle, weights)
    start.check("start")
    spec = bz.BezierSpec(
        check_int(num_control_points, "num_control_points"),
        vehicle.boundary_order,
        vehicle.flat_dim,
    )
    num_segments = check_int(num_segments, "num_segments", minimum=2)
    max_iterations = check_int(max_iterations, "max_iterations", minimum=0)
    if not isinstance(fixed_iterations, bool):
        raise TypeError(f"fixed_iterations must be a bool, got {type(fixed_iterations).__name__}")
    options = SolverOptions(
        max_iterations=max_iterations,
        rtol=float(rtol),
        jacobian=jacobian,
        fixed_iterations=fixed_iterations,
    )

    fields = (
        as_float_array(start.position, "start.position", (3,), batch=True),
        as_float_array(start.velocity, "start.velocity", (3,), batch=True),
        as_float_array(start.rotation, "start.rotation", (3, 3), batch=True),
        as_float_array(start.angular_velocity, "start.angular_velocity", (3,), batch=True),
    )
    old = (start.position, start.velocity, start.rotation, start.angular_velocity)
    state = start if all(a is b for a, b in zip(fields, old, strict=True)) else State(*fields)
    sp = state.position
    gp = as_float_array(goal.position, "goal.position", (3,), batch=True)
    gy = as_float_array(goal.yaw, "goal.yaw")
    pts = as_float_array(points_world, "points_world", (None, 3), batch=True)
    pix = as_float_array(goal_pixels, "goal_pixels", (None, 2), batch=True)
    if pts.shape[:-1] != pix.shape[:-1]:
        raise ValueError(
            f"points_world {pts.shape} and goal_pixels {pix.shape} must hold the "
            "same number of features"
        )
    num_features = pts.shape[-2]
    mask = (
        np.ones(pts.shape[:-1], sp.dtype)
        if feature_mask is None
        else as_float_array(feature_mask, "feature_mask", (num_features,), batch=True)
    )
    check_positive(mask, "feature_mask", allow_zero=True)
    tf = bz.checked_final_time(t_f)
    if is_concrete(weights.image) and np.any(np.asarray(weights.image) > 0):
        if num_features == 0:
            raise ValueError(
                "weights.image > 0 (OVS) needs at least one feature, got M = 0; "
                "use Weights.pbvs() for a plan without features"
            )
        if is_concrete(mask) and np.any(np.asarray(mask).sum(-1) <= 0):
            raise ValueError("feature_mask masks every feature but weights.image > 0")
    if is_concrete(sp) and is_concrete(gp) and sp.ndim == 1 and gp.ndim == 1:
        dist = float(np.linalg.norm(np.asarray(gp) - np.asarray(sp)))
        if dist < 1e-9:
            raise ValueError("goal.position equals start.position: nothing to plan")
    check_problem = getattr(vehicle, "check_problem", None)
    if check_problem is not None:
        check_problem(state, HoverGoal(gp, gy))
    start_derivatives = _check_start_derivatives(
        vehicle.default_start() if start_derivatives is None else start_derivatives
    )
    one_start = jax.tree_util.tree_map(lambda a: a[(0,) * np.ndim(a)], start_derivatives)
    check_vehicle_shapes(vehicle, vehicle.default_weights(), one_start)
    warm_start = None
    if init is not None:
        if not isinstance(init, Trajectory):
            raise TypeError(f"init must be a Trajectory, got {type(init).__name__}")
        m = init.control_points.shape[-1]
        if m != spec.num_outputs or init.control_points.shape[-2] < 2:
            raise ValueError(
                f"init has control points of shape {tuple(init.control_points.shape)}: a "
                f"plan of another vehicle (this one has {spec.num_outputs} flat outputs)"
            )
        warm_start = WarmStart(
            init.control_points, init.t_f, as_float_array(init_offset, "init_offset")
        )
    problem = PlanningProblem(
        start=state,
        start_derivatives=start_derivatives,
        goal=HoverGoal(gp, gy),
        features=Features(pts, pix, mask),
        camera=camera,
        t_f=tf,
        weights=weights,
        vehicle=vehicle,
        warm_start=warm_start,
        target_motion=check_target_motion(target_motion),
    )
    polish_iterations = check_int(polish_iterations, "polish_iterations", minimum=0)
    if constraint_options is None:
        constraint_options = ConstraintOptions()
    if not isinstance(constraint_options, ConstraintOptions):
        raise TypeError(
            "constraint_options must be an ovs_jax.planning.ConstraintOptions, got "
            f"{type(constraint_options).__name__}"
        )
    constraints = check_constraints(constraints, vehicle)
    for c in constraints:  # e.g. FieldOfView(min_features=k) with fewer than k features
        check_features = getattr(c, "check_features", None)
        if check_features is not None:
            check_features(num_features)
    if constraints:
        problem = dataclasses.replace(problem, constraints=constraints)
        multipliers = getattr(init, "multipliers", None)
        if multipliers is not None and multipliers.sample.shape[-2] == num_segments + 1:
            problem = dataclasses.replace(
                problem,
                multipliers=shift_multipliers(
                    multipliers, init.t_f, warm_start.offset, tf, constraint_options
                ),
            )
    config = PlannerConfig(
        spec,
        num_segments,
        options,
        float(smooth_weight),
        polish_iterations,
        init is not None,
        constraint_options=constraint_options,
    )
    if constraints:
        check_boundary_constraints(problem, config)
    return PreparedProblem(problem, config, batch_axes(problem))
