"""One ideal-fidelity trial as a pure, jittable function, and the jitted batch of them.

A trial (no batch dims) is a ``while_loop`` over frames (:func:`closed_loop_trial`):
at frame ``i`` the landmarks are measured from the true pose with the trial's errors
(:func:`measure_frame`), the stop rules are checked, and the controller
(:mod:`.ideal_controllers`: the MPC re-planner or IBVS) acts for one re-plan period.
Its carry at frame 0 (:func:`first_frame`; the MPC's cold plan) is computed apart, so
that a batch whose trials share it computes it once (:func:`trials_fn`). The host
side (argument checks, layout, compilation, records) is :mod:`.ideal`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, PartitionSpec

from ..compilation import batched_like
from ..geometry.camera import Camera
from ..servoing.ibvs import IBVSGains
from ..vehicles.state import HoverGoal, State
from .ideal_controllers import IBVSController, MPCController
from .mpc import stop_flags, tree_where
from .sensing import measure_landmarks, planner_camera
from .types import MPCOptions

__all__ = [
    "SENSE_STREAM",
    "IdealScene",
    "IdealTrace",
    "closed_loop_trial",
    "controller_for",
    "first_frame",
    "measure_frame",
    "trials_fn",
]


class IdealTrace(NamedTuple):
    """Per-trial arrays of the jitted ideal loop (leading dims: trials, re-plans)."""

    time: jax.Array  # (R,) re-plan times
    active: jax.Array  # (R,) the vehicle was flying the interval after this re-plan
    error: jax.Array  # (R,) ground-truth image error at the re-plan (NaN if none)
    count: jax.Array  # (R,) landmarks in view
    positions: jax.Array  # (R, S, 3) flown positions
    controls: jax.Array  # (R, S, n_u) applied controls
    plan_positions: jax.Array  # (R, N+1, 3) each re-plan's planned path
    replan_ok: jax.Array  # (R,)
    rotation: jax.Array  # (R, 3, 3) attitude at each re-plan
    failed: jax.Array  # ()
    failure_time: jax.Array  # () (NaN when not failed)
    final_position: jax.Array  # (3,)
    start_position: jax.Array  # (3,)


class IdealScene(NamedTuple):
    """What every trial of an ideal batch shares: start, goal, landmarks, camera, vehicle."""

    start: State
    goal: HoverGoal
    points: jax.Array  # (M, 3) landmark positions
    goal_pixels: jax.Array  # (M, 2) their goal-image pixels
    camera: Camera
    vehicle: object


def measure_frame(fixed: IdealScene, errors, key, state, i):
    """The landmarks of ``fixed`` measured at frame ``i`` from the true pose of
    ``state`` (position (3,), rotation (3, 3)) with ``errors``
    (:func:`~ovs_jax.simulation.sensing.measure_landmarks`: pixels ``π_K(P_i; p, R)``
    plus noise, depths, the goal pose estimated from them); the noise of frame ``i``
    draws from ``fold_in(fold_in(key, SENSE_STREAM), i)``. Returns the measurement
    (M landmarks, padded)."""
    sense_key = jax.random.fold_in(jax.random.fold_in(key, SENSE_STREAM), i)
    return measure_landmarks(
        fixed.camera,
        errors,
        fixed.points,
        fixed.goal_pixels,
        fixed.goal,
        state.position,
        state.rotation,
        sense_key,
    )


def first_frame(t_f, controller, key, errors, fixed: IdealScene):
    """The carry of ``controller`` at frame 0, from the frame-0 measurement
    (:func:`measure_frame` at the scene's start) and the planner's camera: for the MPC
    the cold plan over ``t_f`` (a scalar) and its age 0, for IBVS a zero reference
    velocity (3,). It depends on the seed ``key`` only through the measurement noise."""
    camera = planner_camera(fixed.camera, errors)
    return controller.start(t_f, measure_frame(fixed, errors, key, fixed.start, 0), fixed, camera)


def closed_loop_trial(
    t_f,
    controller,
    key,
    errors,
    carry0,
    fixed: IdealScene,
    *,
    options: MPCOptions,
    num_replans: int,
):
    """One ideal-fidelity trial (no batch dims) of ``controller`` (the MPC re-planner or
    IBVS) from its frame-0 carry ``carry0`` (:func:`first_frame`): a ``while_loop``
    over frames that ends when the trial stops (converged, timed out or failed) or
    after ``num_replans``; entries of the trace past the stop keep their fill values
    (NaN error, inactive). Every frame measures the landmarks with ``errors``
    (:func:`~ovs_jax.simulation.sensing.measure_landmarks`). Under ``vmap`` a batch
    loops until its last trial stops, so batches of similar final times waste little
    work."""
    start, goal, pts = fixed.start, fixed.goal, fixed.points
    camera = planner_camera(fixed.camera, errors)
    goal_p = goal.position
    dtype = pts.dtype

    nan = jnp.full((), jnp.nan, dtype)
    steps = options.steps_per_replan
    n_u = fixed.vehicle.num_controls
    r = num_replans
    trace0 = (
        options.replan_period * jnp.arange(r, dtype=dtype),  # time
        jnp.zeros(r, bool),  # active
        jnp.full(r, jnp.nan, dtype),  # error
        jnp.zeros(r, jnp.int32),  # count
        jnp.zeros((r, steps, 3), dtype),  # positions
        jnp.zeros((r, steps, n_u), dtype),  # controls
        jnp.zeros((r, *controller.row_shape), dtype),  # plan positions
        jnp.zeros(r, bool),  # replan ok
        jnp.zeros((r, 3, 3), dtype),  # rotation
    )

    def body(carry):
        i, state, ctrl, active, failed, fail_t, trace = carry
        t = i * options.replan_period
        measured = measure_frame(fixed, errors, key, state, i)
        seen = measured.truth
        near, timeout, crashed = stop_flags(state, goal_p, t, t_f, options)
        fail_now = active & ((seen.count < options.min_features) | crashed)
        flying = active & ~(fail_now | near | timeout)
        ctrl, flight, plan_row, ok = controller.act(
            ctrl, state, measured, t, t_f, jax.random.fold_in(key, i), fixed, camera
        )
        row = (
            t,
            flying,
            jnp.where(active, seen.error, nan),
            seen.count.astype(jnp.int32),
            flight.positions,
            flight.controls,
            plan_row,
            ok,
            state.rotation,
        )
        trace = tuple(buf.at[i].set(v) for buf, v in zip(trace, row, strict=True))
        state = tree_where(flying, flight.state, state)
        return (
            i + 1,
            state,
            ctrl,
            flying,
            failed | fail_now,
            jnp.where(fail_now, t, fail_t),
            trace,
        )

    init = (
        jnp.asarray(0, jnp.int32),
        start,
        carry0,
        jnp.asarray(True),
        jnp.asarray(False),
        nan,
        trace0,
    )
    # every carry entry but the frame counter per trial from the start: under vmap the
    # loop's body is then traced once (ovs_jax.compilation.batched_like)
    init = (init[0], *batched_like(init[1:], t_f))
    _, state, _, _, failed, fail_t, trace = jax.lax.while_loop(
        lambda c: c[3] & (c[0] < r), body, init
    )
    return IdealTrace(*trace, failed, fail_t, state.position, start.position)


SENSE_STREAM = 1_000_003
"""The measurement noise of a trial draws from ``fold_in(key, SENSE_STREAM)`` (the
force noise from ``key``), so that adding measurement errors leaves the force noise
of every seed as it was."""


def controller_for(weights, options: MPCOptions, method: str):
    """What flies a trial of ``method`` (static: ``"mpc"`` for OVS and PBVS with these
    weights, ``"ibvs"``; the weights of an IBVS trial are ignored)."""
    if method == "ibvs":
        return IBVSController(IBVSGains(), options)
    return MPCController(weights, options)


def trials_fn(
    options: MPCOptions, num_replans: int, num_devices: int, method: str, shared_start: bool
):
    """The jitted batch of B trials of ``method`` (``"mpc"`` or ``"ibvs"``), ``(t_f (B,),
    weights (B-stacked), keys (B, 2), errors (B-stacked), fixed) -> IdealTrace``
    (leading dim B; sharded over ``num_devices`` JAX devices when > 1).

    With ``shared_start`` (every trial has the same frame-0 carry, as
    :func:`ovs_jax.simulation.ideal.shared_start` decides) that carry, the MPC's cold
    plan, is computed once from the first trial, without a batch dim, and broadcast;
    otherwise per trial under ``vmap``."""

    def first(t_f, weights, key, errors, fixed):
        return first_frame(t_f, controller_for(weights, options, method), key, errors, fixed)

    def trial(t_f, weights, key, errors, carry0, fixed):
        return closed_loop_trial(
            t_f,
            controller_for(weights, options, method),
            key,
            errors,
            carry0,
            fixed,
            options=options,
            num_replans=num_replans,
        )

    batch = jax.vmap(trial, in_axes=(0, 0, 0, 0, 0, None))
    if num_devices > 1:
        mesh = Mesh(np.array(jax.devices()[:num_devices]), ("trials",))
        spec = PartitionSpec("trials")
        batch = jax.shard_map(
            batch,
            mesh=mesh,
            in_specs=(spec, spec, spec, spec, spec, PartitionSpec()),
            out_specs=spec,
            check_vma=False,  # the solver's lax.cond branches mix shard and replicated values
        )

    def run(t_f, weights, keys, errors, fixed):
        if shared_start:
            b = t_f.shape[0]
            one = jax.tree_util.tree_map(lambda a: a[0], (t_f, weights, keys, errors))
            carry0 = jax.tree_util.tree_map(
                lambda a: jnp.broadcast_to(a, (b, *jnp.shape(a))), first(*one, fixed)
            )
        else:
            carry0 = jax.vmap(first, in_axes=(0, 0, 0, 0, None))(t_f, weights, keys, errors, fixed)
        return batch(t_f, weights, keys, errors, carry0, fixed)

    return jax.jit(run)
