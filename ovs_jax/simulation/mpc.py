"""Closed-loop visual servoing in simulation: MPC with OVS or PBVS (paper §III).

Every ``replan_period`` (0.1 s) the controller senses, re-plans from the current
true state (attitude, velocity and rates known, as in the paper) with a warm
start, and the plan's controls are executed at 500 Hz (``control_period``) with a
force noise ``w ~ N(0, σ² I)`` (σ = 1 N) through the RK4 dynamics.

This module holds the pure, jittable pieces of one MPC step (a re-plan and one flown
period), which the MPC controller (:mod:`.controllers`) of the one closed loop
(:mod:`.loop`) uses in both fidelities: ``ideal``
(:func:`ovs_jax.simulation.ideal.run_ideal_trials`: ground-truth landmark
projections, the loop jitted and ``vmap``-ped over trials) and ``rendered``
(:func:`ovs_jax.simulation.rendered.run_rendered_trial`: rendered views, OpenCV
features and the 4-DoF RANSAC PnP on the host, the loop's step compiled).

Planning frame. The goal pose and feature points estimated in the current body's
gravity-aligned frame G are moved into the world frame with the true current
position and heading before planning. The cost is invariant to a rotation about
gravity plus a translation, so this is the same plan as one made in G; it only
lets consecutive plans share a frame for warm starts.

Horizon. A re-plan at time t plans over ``max(t_f - t, min_horizon)`` seconds:
the original deadline while it lasts, then a receding floor (1 s) to settle.

Stopping and failure (docs/design.md §6) are the loop's rules
(:func:`ovs_jax.simulation.loop.loop_step`); :func:`stop_flags` and :func:`plan_ok`
are its pieces here.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..compilation import jit
from ..geometry.camera import Camera, in_view, project_points
from ..planning import bezier as bz
from ..planning.augmented import shift_multipliers
from ..planning.constraints import check_constraints
from ..planning.optimize import solve
from ..planning.problem import Features, PlanningProblem, WarmStart
from ..planning.solver import SolverStatus
from ..planning.trajectory import Trajectory
from ..vehicles.state import HoverGoal, State
from .types import MPCOptions

__all__ = [
    "VIEW_NEAR",
    "Flight",
    "Sensed",
    "cast_leaves",
    "execute_plan",
    "landmark_view",
    "landmark_view_jit",
    "lean_plan",
    "mpc_problem",
    "plan_ok",
    "plan_step",
    "replan",
    "replan_jit",
    "replan_on_host",
    "ReplanInputs",
    "stop_flags",
    "tree_where",
]


class Sensed(NamedTuple):
    """Ground-truth view of the landmarks from a pose (see :func:`landmark_view`)."""

    pixels: jax.Array  # (M, 2), NaN where behind
    visible: jax.Array  # (M,) bool
    count: jax.Array  # () int
    error: jax.Array  # () mean |pixel - goal pixel| over visible (NaN if none)


VIEW_NEAR = 0.1
"""The near plane [m] of the landmarks' true view (:func:`landmark_view`)."""


def landmark_view(camera: Camera, landmarks_points, goal_pixels, position, rotation) -> Sensed:
    """Project the landmarks into the true camera: in-view mask and the
    ground-truth image error ``mean_{i visible} |P(x, P_i) - p_i|``.
    ``(M, 3), (M, 2), (3,), (3, 3) -> Sensed``; jittable."""
    proj = project_points(camera, landmarks_points, position, rotation, near=VIEW_NEAR)
    pix = proj.pixels
    visible = in_view(camera, pix, proj.depth)
    count = jnp.sum(visible)
    dist = jnp.where(visible, jnp.linalg.norm(jnp.nan_to_num(pix) - goal_pixels, axis=-1), 0.0)
    error = jnp.where(count > 0, jnp.sum(dist) / jnp.maximum(count, 1), jnp.nan)
    return Sensed(pix, visible, count, error)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ReplanInputs:
    """What one MPC re-plan reads (a pytree; see :func:`mpc_problem`).

    Attributes:
      state: the current :class:`~ovs_jax.State` (true attitude and rates, as in the paper).
      goal: the goal pose estimated at this re-plan (:class:`~ovs_jax.HoverGoal`).
      features: the matched :class:`~ovs_jax.planning.Features` (padded slots masked).
      camera: the :class:`~ovs_jax.Camera`.
      horizon: ``()`` the plan's final time [s].
      weights: the vehicle's cost weights.
      vehicle: the :class:`~ovs_jax.vehicles.FlatVehicle`.
      previous: the plan being flown (None for the first plan).
      age: ``()`` time flown on ``previous`` since it was planned [s].
      target_motion: a moving target's predicted
        :class:`~ovs_jax.planning.moving_goal.TargetMotion` (the goal and features
        ride on it), or None for a goal at rest.
    """

    state: State
    goal: HoverGoal
    features: Features
    camera: Camera
    horizon: jax.Array
    weights: Any
    vehicle: Any
    previous: Trajectory | None
    age: jax.Array
    target_motion: Any = None


def mpc_problem(inputs: ReplanInputs) -> PlanningProblem:
    """The :class:`~ovs_jax.planning.PlanningProblem` of one (re-)plan (pure, jittable):
    cold when ``inputs.previous`` is None (the vehicle's ``hover_start``), else
    warm-started from ``previous`` shifted by ``age`` [s], with the start derivatives
    (for the quadrotor T, Ṫ, γ̈, γ⃛) continuous with what ``previous`` commands at
    ``age`` (the vehicle's ``start_from_plan``)."""
    state, vehicle, previous = inputs.state, inputs.vehicle, inputs.previous
    dtype = state.position.dtype
    if previous is None:
        start, warm = vehicle.hover_start(state), None
    else:
        flat = bz.evaluate_held(
            previous.control_points,
            jnp.asarray(inputs.age)[None],
            previous.t_f,
            vehicle.boundary_order,
        )[:, 0]
        start = vehicle.start_from_plan(flat)
        warm = WarmStart(previous.control_points, previous.t_f, jnp.asarray(inputs.age, dtype))
    start = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), start)
    return PlanningProblem(
        start=state,
        start_derivatives=start,
        goal=inputs.goal,
        features=inputs.features,
        camera=inputs.camera,
        t_f=jnp.asarray(inputs.horizon, dtype),
        weights=inputs.weights,
        vehicle=vehicle,
        warm_start=warm,
        multipliers=None if previous is None else previous.multipliers,
        target_motion=inputs.target_motion,
    )


def constrained_problem(problem: PlanningProblem, options: MPCOptions) -> PlanningProblem:
    """``problem`` with the constraints of ``options`` and, when it is warm-started from
    a constrained plan, that plan's multipliers shifted to the new samples
    (:func:`~ovs_jax.planning.augmented.shift_multipliers`)."""
    constraints = check_constraints(options.constraints, problem.vehicle)
    problem = dataclasses.replace(problem, constraints=constraints)
    warm, previous = problem.warm_start, problem.multipliers
    if warm is not None and previous is not None:
        shifted = shift_multipliers(
            previous, warm.t_f, warm.offset, problem.t_f, options.constraint_options
        )
        problem = dataclasses.replace(problem, multipliers=shifted)
    return problem


def plan_step(problem: PlanningProblem, options: MPCOptions) -> Trajectory:
    """Solve one MPC planning problem (pure, jittable) with the cold or warm iteration
    cap of ``options``; the plan's ``cost_history`` is padded to
    ``max(cold, warm iterations) + 1`` entries so that cold and warm plans have the
    same pytree shapes (the MPC loop carries either)."""
    warm = problem.warm_start is not None
    if options.constraints:
        problem = constrained_problem(problem, options)
    plan = solve(problem, options.planner_config(problem.vehicle, warm))
    hist = plan.info.cost_history
    pad = options.max_history - hist.shape[0]
    hist = jnp.concatenate([hist, jnp.repeat(hist[-1:], pad)])
    return dataclasses.replace(plan, info=dataclasses.replace(plan.info, cost_history=hist))


def lean_plan(plan: Trajectory) -> Trajectory:
    """``plan`` with only what a closed loop reads: its ``times``, ``position``,
    ``control_points``, ``t_f``, ``info`` and ``vehicle``; the other sampled fields
    (velocity, rotation, angular velocity, controls, image error) are None
    (``plan.at(t)`` evaluates states and controls from the curves). Returned from a
    jitted function, it lets XLA drop the work of the fields left out: for the
    paper-size warm re-plan, the image error of 65 samples × M features and the
    flatness map's rates and controls."""
    return dataclasses.replace(
        plan,
        velocity=None,
        rotation=None,
        angular_velocity=None,
        controls=None,
        image_error=None,
    )


def replan(inputs: ReplanInputs, options: MPCOptions, lean: bool = False) -> Trajectory:
    """One MPC re-plan: :func:`plan_step` of :func:`mpc_problem` (pure, jittable);
    with ``lean``, its :func:`lean_plan`."""
    plan = plan_step(mpc_problem(inputs), options)
    return lean_plan(plan) if lean else plan


replan_jit = jit(replan, static_argnames=("lean",))
""":func:`replan`, jitted (``lean`` static; ``options`` a pytree argument whose
timing, solver and horizon select the program)."""


def cast_leaves(tree, dtype):
    """Every leaf of ``tree`` as an array of ``dtype`` for a jitted call: JAX arrays
    (and tracers) of that dtype as they are, others cast; Python and NumPy values as
    host arrays (the jitted call moves them in one batch: no per-leaf device transfer,
    and no weak types, so one compiled program whatever mix the caller passes)."""

    def leaf(a):
        if isinstance(a, jax.Array):
            return a if a.dtype == dtype else a.astype(dtype)
        return np.asarray(a, dtype)

    return jax.tree_util.tree_map(leaf, tree)


def replan_on_host(inputs: ReplanInputs, options: MPCOptions) -> Trajectory:
    """:func:`replan` (jitted) on inputs of host values, their arrays converted to JAX's
    default float (:func:`cast_leaves`)."""
    return replan_jit(cast_leaves(inputs, jnp.result_type(float)), options=options)


class Flight(NamedTuple):
    """One re-plan interval flown (see :func:`execute_plan`)."""

    state: State  # the state at the end
    positions: jax.Array  # (S, 3) positions after each control step
    controls: jax.Array  # (S, n_u) applied controls


def execute_plan(state: State, plan: Trajectory, age, key, options: MPCOptions) -> Flight:
    """Fly ``plan`` from its time ``age`` for one re-plan period: S = steps_per_replan
    integration steps (``plan.vehicle.step``) of ``control_period`` with the plan's
    controls at the stage times (t, t + dt/2, t + dt) and a force ``w_k ~ N(0, σ² I)``
    held over each step."""
    vehicle = plan.vehicle
    s, dt = options.steps_per_replan, options.control_period
    dtype = state.position.dtype
    t = age + dt * jnp.arange(2 * s + 1, dtype=dtype) / 2.0
    flat = bz.evaluate_held(plan.control_points, t, plan.t_f, vehicle.flat_order)
    _, u = vehicle.flat_to_state_and_controls(jnp.moveaxis(flat, 0, 1))  # (2S+1, n_u)
    stages = jnp.stack([u[0:-1:2], u[1::2], u[2::2]], 1)  # (S, 3, n_u)
    forces = options.force_noise_std * jax.random.normal(key, (s, 3), dtype)

    def step(x, inputs):
        uk, fk = inputs
        x1 = vehicle.step(x, uk, dt, fk)
        return x1, x1.position

    final, positions = jax.lax.scan(step, state, (stages, forces))
    return Flight(final, positions, stages[:, 0])


landmark_view_jit = jax.jit(landmark_view)
""":func:`landmark_view`, jitted."""


def tree_where(cond, a, b):
    """Leafwise ``where(cond, a, b)`` of two pytrees of the same structure."""
    return jax.tree_util.tree_map(lambda x, y: jnp.where(cond, x, y), a, b)


def plan_ok(plan: Trajectory, flight_tolerance=0.0):
    """The plan can be flown: the solve did not fail (status not NONFINITE, control
    points finite), the plan keeps the vehicle's control limits (status not
    CONTROL_LIMITS, e.g. a car's steering limit) and its constraints (not INFEASIBLE,
    unless its worst violation is at most ``flight_tolerance``, in the rows' units:
    a millimetre below a floor is less than the tracking error, and refusing such a
    plan would fly the last one open loop): ``()`` bool. A plan that is not ok is
    not flown; the previous one goes on."""
    status = plan.info.status
    violation = plan.info.max_violation
    within = jnp.asarray(True) if violation is None else violation <= flight_tolerance
    return (
        (status != SolverStatus.NONFINITE)
        & (status != SolverStatus.CONTROL_LIMITS)
        & ((status != SolverStatus.INFEASIBLE) | within)
        & jnp.all(jnp.isfinite(plan.control_points))
    )


def stop_flags(state: State, goal_position, t, t_f, options: MPCOptions):
    """(converged, timed out, crashed) at a re-plan instant; a state that is not finite
    (a diverged flight) counts as crashed."""
    near = (jnp.linalg.norm(state.position - goal_position) < options.goal_tolerance) & (
        jnp.linalg.norm(state.velocity) < options.speed_tolerance
    )
    timeout = t >= t_f + options.margin - 1e-9
    crashed = (state.position[2] < options.ground_clearance) | ~jnp.all(
        jnp.isfinite(state.position)
    )
    return near, timeout, crashed
