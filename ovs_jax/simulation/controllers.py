"""The controllers of the closed loop (:mod:`.loop`): what acts at every frame of a
trial, given the frame's measurement, in either fidelity.

* :class:`MPCController` — OVS or PBVS (by its weights): a warm re-plan
  (:func:`ovs_jax.simulation.mpc.replan`) at every frame, the plan flown for one
  re-plan period (:func:`ovs_jax.simulation.mpc.execute_plan`); a re-plan that is not
  ok (:func:`~ovs_jax.simulation.mpc.plan_ok`, or no goal pose measured) keeps the
  last good plan.
* :class:`IBVSController` — the IBVS baseline (:mod:`ovs_jax.servoing.ibvs`), flown
  by :func:`ovs_jax.simulation.velocity.ibvs_step`.
* :class:`TrackController` — plan once at frame 0 (paper §IV), then track that plan
  with the vehicle's tracking controller; feature loss does not stop it.
* :class:`ServoFlight` — the MPC's flight when the decision is made outside the step,
  by :class:`~ovs_jax.simulation.servo.Servo` (the rendered loop's OVS and PBVS).

Each has ``start(t_f, frame, fixed, camera, key) -> carry``, ``act(carry, state,
frame, i, t, t_f, key, fixed, camera) -> (carry, Flight, row, ok, status)`` (``status``:
the re-plan's :class:`~ovs_jax.planning.SolverStatus` as int32, −1 where nothing is
solved) and
``can_fly(carry) -> ()`` bool, and the static attributes ``stops_at_goal``,
``fails_without_features``, ``records_plans`` (what its rows hold, for
:func:`~ovs_jax.simulation.loop.trial_record`) and ``row_shape``. They are pure and
jittable; the ideal loop ``vmap``s them over trials.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..planning import bezier as bz
from ..servoing.ibvs import IBVSGains
from .mpc import Flight, ReplanInputs, execute_plan, plan_ok, replan, tree_where
from .types import MPCOptions
from .velocity import ibvs_step

__all__ = [
    "CONTROLLERS",
    "NO_SOLVE",
    "IBVSController",
    "MPCController",
    "ServoFlight",
    "TrackController",
    "controller_for",
    "frame_plan",
]

NO_SOLVE = jnp.asarray(-1, jnp.int32)
"""The status a controller reports for a frame without a solve (IBVS, tracking)."""


def frame_plan(
    weights, options, fixed, frame, camera, state, horizon, previous, age, target_motion=None
):
    """One (re-)plan of the loop (lean: the loop reads curves, status and positions)
    from ``state`` to the ``frame``'s goal with its features, over ``horizon``, warm
    from ``previous`` flown for ``age`` (None: cold); ``target_motion``: a moving
    target's predicted motion (:class:`~ovs_jax.planning.moving_goal.TargetMotion`)."""
    inputs = ReplanInputs(
        state=state,
        goal=frame.goal,
        features=frame.features,
        camera=camera,
        horizon=horizon,
        weights=weights,
        vehicle=fixed.vehicle,
        previous=previous,
        age=age,
        target_motion=target_motion,
    )
    return replan(inputs, options, lean=True)


def _cold_plan(controller, t_f, frame, fixed, camera, target_motion=None):
    """The first plan of a trial: cold, over ``t_f``, from the start of ``fixed`` (a
    :class:`~ovs_jax.simulation.loop.TrialScene`) with the frame-0 goal and features;
    where no goal pose was measured its control points are NaN, so that it is not
    :func:`~ovs_jax.simulation.mpc.plan_ok` and never flown."""
    plan = frame_plan(
        controller.weights,
        controller.options,
        fixed,
        frame,
        camera,
        fixed.start,
        t_f,
        None,
        0.0,
        target_motion,
    )
    cp = jnp.where(frame.pose_ok, plan.control_points, jnp.nan)
    return dataclasses.replace(plan, control_points=cp)


class MPCController(NamedTuple):
    """OVS/PBVS in the loop: re-plan (warm) at every frame, fly the plan. The plans
    are lean (:func:`ovs_jax.simulation.mpc.lean_plan`: the loop reads their curves,
    status and positions, so XLA drops the rest of their work). ``min_horizon``: the
    horizon's floor [s] as a (possibly traced) value; None: ``options.min_horizon``.

    ``goal_source``: where the goal comes from. None: the frame's measured goal pose,
    at rest (the static scenarios; the carry is ``(plan, age)``). Otherwise an object
    that keeps a belief about a moving goal (the moving target's filter,
    :class:`~ovs_jax.simulation.moving.MovingTarget`), with ``initial(frame, dtype)
    -> belief``, ``update(belief, frame, i, period) -> belief``, ``goal(belief, frame)
    -> (frame, TargetMotion)`` (the frame with the goal the belief predicts, and the
    goal's motion for the plan), ``horizon(horizon, t, t_f, floor, period)`` and
    ``accept(plan, ok, t, t_f, floor, period, vehicle) -> (fly, ok)`` (its own rules
    for which re-plans fly), and ``stops_at_goal``; the carry is then ``(plan, age,
    belief)``. Everything else — the cold plan, the horizon floor, keeping the last
    good plan, the flight — is this controller's, for every scenario."""

    weights: object
    options: MPCOptions
    min_horizon: object = None
    goal_source: object = None

    fails_without_features = True
    records_plans = "each"

    @property
    def stops_at_goal(self) -> bool:
        """A goal at rest is reached and the trial stops; a moving one is followed."""
        return self.goal_source is None or bool(self.goal_source.stops_at_goal)

    @property
    def row_shape(self):
        """The recorded plan of a frame: ``(N+1, 3)`` positions."""
        return (self.options.num_segments + 1, 3)

    def start(self, t_f, frame, fixed, camera, key):
        """The carry of the first frame: the cold plan over ``t_f`` (:func:`_cold_plan`)
        and its age 0 (and, with a ``goal_source``, its first belief, the cold plan
        going to the goal that belief predicts)."""
        age = jnp.zeros((), fixed.points.dtype)
        if self.goal_source is None:
            return (_cold_plan(self, t_f, frame, fixed, camera), age)
        belief = self.goal_source.initial(frame, fixed.points.dtype)
        goal_frame, motion = self.goal_source.goal(belief, frame)
        return (_cold_plan(self, t_f, goal_frame, fixed, camera, motion), age, belief)

    def can_fly(self, carry):
        """A good plan exists (the first one or a later re-plan: only good ones replace
        the plan flown)."""
        return plan_ok(carry[0], self.options.flight_tolerance)

    def act(self, carry, state, frame, i, t, t_f, key, fixed, camera):
        """One frame at time ``t``: :meth:`decide`, then fly the plan it keeps for a
        re-plan period with the force noise of ``fold_in(key, i)``. Returns ``(carry,
        Flight, planned positions (N+1, 3), ok, the re-plan's solver status)``."""
        (plan, age, *belief), ok, status = self.decide(
            carry, state, frame, i, t, t_f, fixed, camera
        )
        flown, flight, row, ok, status = ServoFlight(self.options).act(
            (plan, age, ok, status), state, frame, i, t, t_f, key, fixed, camera
        )
        return (plan, flown[1], *belief), flight, row, ok, status

    def decide(self, carry, state, frame, i, t, t_f, fixed, camera):
        """Which plan flies from frame ``i`` at time ``t`` (what a vehicle's servo runs,
        :class:`ovs_jax.simulation.servo.Servo`): re-plan (warm, over ``max(t_f - t,
        min_horizon)``) from ``state`` with the ``frame``'s goal and features and the
        planner's ``camera``; the new plan when it is ok, else the last one. With a
        ``goal_source`` its belief is updated with the frame first, the plan goes to
        the goal it predicts (moving with it), and its rules may change the horizon
        and which re-plans fly. ``carry[1]``: the age of the plan flown [s]. Returns
        ``((plan, its age, *belief), ok, the re-plan's solver status)``."""
        plan, age = carry[0], carry[1]
        period = self.options.replan_period
        floor = self.options.min_horizon if self.min_horizon is None else self.min_horizon
        source, motion, belief = self.goal_source, None, ()
        if source is not None:
            belief = (source.update(carry[2], frame, i, period),)
            frame, motion = source.goal(belief[0], frame)
        horizon = jnp.maximum(t_f - t, floor)
        if source is not None:
            horizon = source.horizon(horizon, t, t_f, floor, period)
        new = frame_plan(
            self.weights, self.options, fixed, frame, camera, state, horizon, plan, age, motion
        )
        ok = plan_ok(new, self.options.flight_tolerance) & frame.pose_ok
        fly = ok
        if source is not None:
            fly, ok = source.accept(new, ok, t, t_f, floor, period, fixed.vehicle)
        plan = tree_where(fly, new, plan)
        age = jnp.where(fly, 0.0, age)
        status = new.info.status.astype(jnp.int32)
        return (plan, age, *belief), ok, status


class ServoFlight(NamedTuple):
    """The MPC in a loop whose decisions a :class:`~ovs_jax.simulation.servo.Servo`
    makes (the rendered loop's OVS and PBVS): the carry ``(plan, age, ok, status)`` is
    the servo's plan at the frame, its age [s] (0 when the frame re-planned), whether
    the frame's re-plan is flown and its solver status (int32); :meth:`act` flies the
    plan for a re-plan period as :meth:`MPCController.act` does."""

    options: MPCOptions

    fails_without_features = True
    stops_at_goal = True
    records_plans = "each"
    row_shape = MPCController.row_shape
    can_fly = MPCController.can_fly

    def act(self, carry, state, frame, i, t, t_f, key, fixed, camera):
        """Fly the carry's plan from its age with the force noise of ``fold_in(key,
        i)``. Returns ``((plan, age + period, ok, status), Flight, planned positions
        (N+1, 3), ok, status)``."""
        plan, age, ok, status = carry
        flight = execute_plan(state, plan, age, jax.random.fold_in(key, i), self.options)
        period = self.options.replan_period
        return (plan, age + period, ok, status), flight, plan.position, ok, status


class IBVSController(NamedTuple):
    """IBVS in the loop: a velocity command at every frame (:mod:`ovs_jax.servoing.ibvs`)."""

    gains: IBVSGains
    options: MPCOptions

    row_shape = (1, 3)  # no plan: one placeholder row per frame (not recorded)
    stops_at_goal = True
    fails_without_features = True
    records_plans = "none"

    def start(self, t_f, frame, fixed, camera, key):
        """The carry of the first frame: a zero reference velocity."""
        return jnp.zeros(3, fixed.points.dtype)  # the reference velocity

    def can_fly(self, carry):
        """IBVS always has a command."""
        return jnp.asarray(True)

    def act(self, carry, state, frame, i, t, t_f, key, fixed, camera):
        """One frame: the IBVS command from the frame's pixels, depths and goal pixels
        under the limits of ``t_f`` (:meth:`~ovs_jax.servoing.ibvs.IBVSGains.limits`),
        flown for a re-plan period (:func:`~ovs_jax.simulation.velocity.ibvs_step`).
        Returns ``(reference velocity, Flight, a placeholder row (1, 3), a goal pose
        was measured, −1)``."""
        d = jnp.linalg.norm(fixed.goal.position - fixed.start.position)
        limits = self.gains.limits(t_f, d, self.options.goal_tolerance)
        flight, reference = ibvs_step(
            camera,
            frame.pixels,
            frame.depth,
            frame.goal_pixels,
            frame.mask,
            state,
            carry,
            limits,
            t,
            jax.random.fold_in(key, i),
            fixed.vehicle,
            self.options,
            self.gains,
        )
        row = jnp.zeros((1, 3), state.position.dtype)
        return reference, flight, row, jnp.asarray(frame.pose_ok), NO_SOLVE


class TrackController(NamedTuple):
    """Plan once, then track (paper §IV): the cold plan of frame 0 over ``t_f``, tracked
    at the control rate by the vehicle's tracking controller (``vehicle.tracking_control``
    with ``gains``; for the quadrotor a velocity controller with position feedback around
    the plan and a geometric attitude controller) under the force noise of the trial's
    seed, drawn for all ``num_steps`` control steps of the trial at once. Nothing is
    re-planned: losing the features does not stop it, nor does reaching the goal."""

    weights: object
    options: MPCOptions
    num_steps: int
    gains: object = None

    stops_at_goal = False
    fails_without_features = False
    records_plans = "first"
    row_shape = MPCController.row_shape
    can_fly = MPCController.can_fly

    def start(self, t_f, frame, fixed, camera, key):
        """The plan (:func:`_cold_plan`) and the force noise of every control step
        ``(num_steps, 3)``."""
        dtype = fixed.points.dtype
        forces = self.options.force_noise_std * jax.random.normal(key, (self.num_steps, 3), dtype)
        return (_cold_plan(self, t_f, frame, fixed, camera), forces)

    def act(self, carry, state, frame, i, t, t_f, key, fixed, camera):
        """Track the plan over frame ``i``'s period: control steps ``i S .. i S + S - 1``
        at ``t_k = k Δt_c``, the reference held past the plan's end. Returns ``(carry,
        Flight, the plan's positions (N+1, 3), True, −1)``."""
        plan, forces = carry
        vehicle, s, dt = fixed.vehicle, self.options.steps_per_replan, self.options.control_period
        dtype = state.position.dtype
        k0 = i * s
        times = dt * (k0 + jnp.arange(s)).astype(dtype)
        refs = bz.evaluate_held(plan.control_points, times, plan.t_f, vehicle.flat_order)
        refs = jnp.moveaxis(refs, 0, 1)
        fk = jax.lax.dynamic_slice_in_dim(forces, jnp.minimum(k0, self.num_steps - s), s)

        def step(x, inputs):
            ref, f = inputs
            u = vehicle.tracking_control(x, ref, self.gains)
            x1 = vehicle.step(x, jnp.stack([u, u, u]), dt, f)
            return x1, (x1.position, u)

        final, (positions, controls) = jax.lax.scan(step, state, (refs, fk))
        flight = Flight(final, positions, controls)
        return carry, flight, plan.position, jnp.asarray(True), NO_SOLVE


CONTROLLERS = ("mpc", "ibvs", "track")
"""What flies a trial: the re-planning MPC (OVS, PBVS), IBVS, or plan once and track."""


def controller_for(controller, weights, options: MPCOptions, num_replans: int = 0):
    """What flies a trial (static: ``"mpc"`` for OVS and PBVS with these weights,
    ``"ibvs"`` (``weights``: its :class:`~ovs_jax.servoing.IBVSGains`, None for the
    defaults), ``"track"`` (plan once with these weights, tracked for
    ``num_replans - 1`` periods)), or a controller of the user's: ``controller`` a
    hashable callable ``(weights, options, num_replans) -> controller`` (e.g. the
    moving target's, :class:`~ovs_jax.simulation.moving.TargetControllerSpec`)."""
    if callable(controller):
        return controller(weights, options, num_replans)
    if controller == "ibvs":
        gains = weights if isinstance(weights, IBVSGains) else IBVSGains()
        return IBVSController(gains, options)
    if controller == "track":
        steps = options.steps_per_replan * max(int(num_replans) - 1, 1)
        return TrackController(weights, options, steps)
    if controller == "mpc":
        return MPCController(weights, options)
    raise ValueError(f"controller must be one of {CONTROLLERS}, got {controller!r}")
