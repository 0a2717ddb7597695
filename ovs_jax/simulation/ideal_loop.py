"""One ideal-fidelity trial as a pure, jittable function, and the jitted batch of them.

A trial (no batch dims) is a ``while_loop`` over frames (:func:`closed_loop_trial`):
at frame ``i`` the landmarks are measured from the true pose with the trial's errors
(:func:`measure_frame`) and the loop's one step (:func:`ovs_jax.simulation.loop.loop_step`:
the stop, failure and keep-the-last-plan rules) lets the controller
(:mod:`.controllers`: the MPC re-planner, IBVS, or plan once and track) act for one
re-plan period. Its carry at frame 0 (:func:`first_frame`; the MPC's cold plan) is
computed apart, so that a batch whose trials share it computes it once
(:func:`trials_fn`). The host side (argument checks, layout, compilation, records) is
:mod:`.ideal`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, PartitionSpec

from ..compilation import batched_like
from ..planning.moving_goal import carried_goal, rigid_motion
from ..vehicles.state import HoverGoal
from .controllers import controller_for
from .loop import Frame, FrameRow, TrialScene, TrialTrace, loop_step, start_loop
from .sensing import image_error, measure_landmarks, measured_pixels, planner_camera
from .types import MPCOptions

__all__ = [
    "SENSE_STREAM",
    "IdealScene",
    "IdealTrace",
    "closed_loop_trial",
    "first_frame",
    "measure_frame",
    "measured_errors",
    "scene_at",
    "trials_fn",
]


IdealTrace = TrialTrace
"""The ideal loop's output: :class:`~ovs_jax.simulation.loop.TrialTrace` (leading dims:
trials, frames)."""
IdealScene = TrialScene
"""What every trial of an ideal batch shares: :class:`~ovs_jax.simulation.loop.TrialScene`."""


def scene_at(fixed: TrialScene, t):
    """The landmarks ``(M, 3)`` and the true goal (a :class:`~ovs_jax.HoverGoal`) at time
    ``t`` [s]: those of ``fixed``, or, with a moving ``fixed.target``, where its motion
    carries them (:func:`~ovs_jax.planning.moving_goal.rigid_motion`)."""
    if fixed.target is None:
        return fixed.points, fixed.goal
    rotation, offset = rigid_motion(fixed.target, t)
    goal = HoverGoal(*carried_goal(fixed.target, fixed.goal.position, fixed.goal.yaw, t))
    return fixed.points @ rotation.T + offset, goal


def measure_frame(fixed: TrialScene, errors, key, state, i, period) -> Frame:
    """The landmarks of ``fixed`` measured at frame ``i`` from the true pose of
    ``state`` (position (3,), rotation (3, 3)) with ``errors``
    (:func:`~ovs_jax.simulation.sensing.measure_landmarks`: pixels ``π_K(P_i; p, R)``
    plus noise, depths, the goal pose estimated from them), as the loop's
    :class:`~ovs_jax.simulation.loop.Frame` (M slots, those in view unmasked; the
    failure rule counts the landmarks in view; its ``error`` is the ground truth's,
    the loop's rows get the measured one from :func:`measured_errors`); the noise of
    frame ``i`` draws from ``fold_in(fold_in(key, SENSE_STREAM), i)``. A moving target
    is seen where it is at ``t = i period`` (:func:`scene_at`)."""
    sense_key = jax.random.fold_in(jax.random.fold_in(key, SENSE_STREAM), i)
    points, goal = scene_at(fixed, i * period)
    m = measure_landmarks(
        fixed.camera,
        errors,
        points,
        fixed.goal_pixels,
        goal,
        state.position,
        state.rotation,
        sense_key,
    )
    seen = m.truth
    return Frame(
        goal=m.goal,
        features=m.features,
        pixels=m.pixels,
        depth=m.depth,
        goal_pixels=fixed.goal_pixels,
        mask=seen.visible,
        pose_ok=jnp.asarray(True),
        count=seen.count,
        error=seen.error,  # the measured error is computed after the loop: measured_errors
        matches=seen.count,
        truth=seen,
    )


def measured_errors(rows: FrameRow, fixed: TrialScene, errors, key, period):
    """The measured image error ``mean_{i in view} |ũ_i - p*_i|`` (noisy pixels,
    :func:`~ovs_jax.simulation.sensing.measured_pixels`, the same noise as the frame's
    measurement) of every frame of a trial's ``rows`` (frames, no batch dims), from the
    pose at each frame ``i`` (at ``t = i period``, ``period`` the re-plan period [s]:
    where a moving target is then) (the start, then the end of the previous frame's flight); NaN
    where the ground-truth error is (past the stop). Computed after the loop, from its
    rows, so that the loop's program is the same with or without it (an extra reader
    of the measured pixels inside it changes XLA's fusion, and the trials' last digits)."""
    r = rows.time.shape[0]
    position = jnp.concatenate([fixed.start.position[None], rows.positions[:-1, -1]])

    def one(p, rotation, i):
        sense_key = jax.random.fold_in(jax.random.fold_in(key, SENSE_STREAM), i)
        points, _ = scene_at(fixed, i * period)
        truth, pix = measured_pixels(
            fixed.camera, errors, points, fixed.goal_pixels, p, rotation, sense_key
        )
        return image_error(pix, fixed.goal_pixels, truth.visible)

    err = jax.vmap(one)(position, rows.rotation, jnp.arange(r))
    return jnp.where(jnp.isnan(rows.gt_error), jnp.nan, err)


def first_frame(t_f, controller, key, errors, fixed: TrialScene, period):
    """The carry of ``controller`` at frame 0, from the frame-0 measurement
    (:func:`measure_frame` at the scene's start) and the planner's camera: for the MPC
    the cold plan over ``t_f`` (a scalar) and its age 0, for IBVS a zero reference
    velocity (3,). It depends on the seed ``key`` only through the measurement noise
    (and, for plan-once-and-track, the force noise it draws for the whole trial).
    ``period``: the re-plan period [s] (:func:`measure_frame`)."""
    camera = planner_camera(fixed.camera, errors)
    frame = measure_frame(fixed, errors, key, fixed.start, 0, period)
    return controller.start(t_f, frame, fixed, camera, key)


def closed_loop_trial(
    t_f,
    controller,
    key,
    errors,
    carry0,
    fixed: TrialScene,
    *,
    options: MPCOptions,
    num_replans: int,
) -> TrialTrace:
    """One ideal-fidelity trial (no batch dims) of ``controller`` from its frame-0
    carry ``carry0`` (:func:`first_frame`): a ``while_loop`` of
    :func:`~ovs_jax.simulation.loop.loop_step` over frames measured by
    :func:`measure_frame`, until the trial stops (converged, timed out or failed) or
    after ``num_replans``; rows past the stop keep their fill values (NaN errors, not
    flying). Under ``vmap`` a batch loops until its last trial stops, so batches of
    similar final times waste little work."""
    camera = planner_camera(fixed.camera, errors)
    dtype = fixed.points.dtype
    r = num_replans
    s, n_u = options.steps_per_replan, fixed.vehicle.num_controls
    rows0 = FrameRow(
        options.replan_period * jnp.arange(r, dtype=dtype),  # time
        jnp.zeros(r, bool),  # flying
        jnp.full(r, jnp.nan, dtype),  # error
        jnp.full(r, jnp.nan, dtype),  # gt error
        jnp.zeros(r, jnp.int32),  # count
        jnp.zeros(r, jnp.int32),  # matches
        jnp.zeros(r, jnp.int32),  # visible
        jnp.zeros((r, s, 3), dtype),  # positions
        jnp.zeros((r, s, n_u), dtype),  # controls
        jnp.zeros((r, *controller.row_shape), dtype),  # plan
        jnp.zeros(r, bool),  # ok
        jnp.zeros((r, 3, 3), dtype),  # rotation
        jnp.zeros(r, jnp.int32),  # stop
        jnp.full(r, -1, jnp.int32),  # status
    )

    def body(carry):
        loop, rows = carry
        frame = measure_frame(fixed, errors, key, loop.state, loop.index, options.replan_period)
        i = loop.index
        loop, row = loop_step(loop, frame, controller, t_f, key, fixed, camera, options)
        rows = jax.tree_util.tree_map(lambda buf, v: buf.at[i].set(v), rows, row)
        return loop, rows

    loop0 = start_loop(carry0, fixed)
    # every carry entry but the frame counter per trial from the start: under vmap the
    # loop's body is then traced once (ovs_jax.compilation.batched_like)
    loop0 = batched_like(loop0, t_f)._replace(index=loop0.index)
    loop, rows = jax.lax.while_loop(
        lambda c: c[0].active & (c[0].index < r), body, (loop0, batched_like(rows0, t_f))
    )
    rows = rows._replace(error=measured_errors(rows, fixed, errors, key, options.replan_period))
    return TrialTrace(
        rows, loop.failed, loop.failure_time, loop.state.position, fixed.start.position
    )


SENSE_STREAM = 1_000_003
"""The measurement noise of a trial draws from ``fold_in(key, SENSE_STREAM)`` (the
force noise from ``key``), so that adding measurement errors leaves the force noise
of every seed as it was."""


def trials_fn(num_replans: int, num_devices: int, method: str, shared_start: bool):
    """The jitted batch of B trials of ``method`` (``"mpc"``, ``"ibvs"``, ``"track"`` or
    a hashable controller spec such as the moving target's
    :class:`~ovs_jax.simulation.moving.TargetControllerSpec`;
    :func:`~ovs_jax.simulation.controllers.controller_for`), ``(t_f (B,),
    weights (B-stacked), keys (B, 2), errors (B-stacked), fixed, options) ->
    IdealTrace`` (leading dim B; sharded over ``num_devices`` JAX devices when > 1).
    ``options`` (:class:`~ovs_jax.MPCOptions`) is an argument: its rules (the
    tolerances) are traced, its other parts select the compiled program.

    With ``shared_start`` (every trial has the same frame-0 carry, as
    :func:`ovs_jax.simulation.ideal.shared_start` decides) that carry, the MPC's cold
    plan, is computed once from the first trial, without a batch dim, and broadcast;
    otherwise per trial under ``vmap``."""

    def first(t_f, weights, key, errors, fixed, options):
        ctl = controller_for(method, weights, options, num_replans)
        return first_frame(t_f, ctl, key, errors, fixed, options.replan_period)

    def trial(t_f, weights, key, errors, carry0, fixed, options):
        return closed_loop_trial(
            t_f,
            controller_for(method, weights, options, num_replans),
            key,
            errors,
            carry0,
            fixed,
            options=options,
            num_replans=num_replans,
        )

    batch = jax.vmap(trial, in_axes=(0, 0, 0, 0, 0, None, None))
    if num_devices > 1:
        mesh = Mesh(np.array(jax.devices()[:num_devices]), ("trials",))
        spec = PartitionSpec("trials")
        batch = jax.shard_map(
            batch,
            mesh=mesh,
            in_specs=(spec, spec, spec, spec, spec, PartitionSpec(), PartitionSpec()),
            out_specs=spec,
            check_vma=False,  # the solver's lax.cond branches mix shard and replicated values
        )

    def run(t_f, weights, keys, errors, fixed, options):
        if shared_start:
            b = t_f.shape[0]
            one = jax.tree_util.tree_map(lambda a: a[0], (t_f, weights, keys, errors))
            carry0 = jax.tree_util.tree_map(
                lambda a: jnp.broadcast_to(a, (b, *jnp.shape(a))), first(*one, fixed, options)
            )
        else:
            carry0 = jax.vmap(first, in_axes=(0, 0, 0, 0, None, None))(
                t_f, weights, keys, errors, fixed, options
            )
        return batch(t_f, weights, keys, errors, carry0, fixed, options)

    return jax.jit(run)
