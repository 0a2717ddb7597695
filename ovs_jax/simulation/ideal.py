"""The ideal fidelity of the closed loop: no images, ground-truth features, fully jitted.

The features of a re-plan are the goal-image landmarks in the true camera's field of
view (their ground-truth projections), the goal pose is the true one. One trial is a
``lax.scan`` over re-plans (:mod:`.mpc`); a batch of trials (speeds × methods ×
seeds) is one ``vmap``-ped, compiled call, optionally sharded over JAX devices.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, PartitionSpec

from ..geometry.camera import Camera
from ..perception.landmarks import Landmarks
from ..planning.problem import Features
from ..validation import as_float_array, check_int, check_positive
from ..vehicles.state import HoverGoal, State
from .mpc import (
    ReplanInputs,
    execute_plan,
    landmark_view,
    plan_ok,
    replan,
    stop_flags,
    tree_where,
)
from .types import MPCOptions, Scenario, TrialRecord, check_trial_inputs

__all__ = [
    "IdealScene",
    "IdealTrace",
    "compile_ideal_trials",
    "records_from_ideal",
    "run_ideal_trials",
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


class _FlownPlan(NamedTuple):
    """What the ideal loop keeps of the plan being flown (the rest of a
    :class:`~ovs_jax.planning.Trajectory` is never read, so XLA drops its work)."""

    control_points: jax.Array  # (n_k, m)
    t_f: jax.Array  # ()
    vehicle: object
    position: jax.Array  # (N+1, 3) the planned path, recorded


def _flown(plan) -> _FlownPlan:
    return _FlownPlan(plan.control_points, plan.t_f, plan.vehicle, plan.position)


def _ideal_trial(t_f, weights, key, fixed: IdealScene, *, options: MPCOptions, num_replans: int):
    """One ideal-fidelity trial (no batch dims): a ``while_loop`` over re-plans that
    ends when the trial stops (converged, timed out or failed) or after
    ``num_replans``; entries of the trace past the stop keep their fill values (NaN
    error, inactive). Under ``vmap`` a batch loops until its last trial stops, so
    batches of similar final times waste little work."""
    start, goal, pts, gpix, camera = (
        fixed.start,
        fixed.goal,
        fixed.points,
        fixed.goal_pixels,
        fixed.camera,
    )
    goal_p = goal.position
    dtype = pts.dtype

    def replan_from(state, visible, horizon, previous, age):
        inputs = ReplanInputs(
            state=state,
            goal=goal,
            features=Features(pts, gpix, visible.astype(dtype)),
            camera=camera,
            horizon=horizon,
            weights=weights,
            vehicle=fixed.vehicle,
            previous=previous,
            age=age,
        )
        return replan(inputs, options)

    sensed0 = landmark_view(camera, pts, gpix, start.position, start.rotation)
    plan0 = _flown(replan_from(start, sensed0.visible, t_f, None, 0.0))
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
        jnp.zeros((r, *plan0.position.shape), dtype),  # plan positions
        jnp.zeros(r, bool),  # replan ok
        jnp.zeros((r, 3, 3), dtype),  # rotation
    )

    def body(carry):
        i, state, plan, age, active, failed, fail_t, trace = carry
        t = i * options.replan_period
        seen = landmark_view(camera, pts, gpix, state.position, state.rotation)
        near, timeout, crashed = stop_flags(state, goal_p, t, t_f, options)
        fail_now = active & ((seen.count < options.min_features) | crashed)
        flying = active & ~(fail_now | near | timeout)
        horizon = jnp.maximum(t_f - t, options.min_horizon)
        new = replan_from(state, seen.visible, horizon, plan, age)
        ok = plan_ok(new)
        plan = tree_where(ok, _flown(new), plan)
        age = jnp.where(ok, 0.0, age)
        flight = execute_plan(state, plan, age, jax.random.fold_in(key, i), options)
        row = (
            t,
            flying,
            jnp.where(active, seen.error, nan),
            seen.count.astype(jnp.int32),
            flight.positions,
            flight.controls,
            plan.position,
            ok,
            state.rotation,
        )
        trace = tuple(buf.at[i].set(v) for buf, v in zip(trace, row, strict=True))
        state = tree_where(flying, flight.state, state)
        return (
            i + 1,
            state,
            plan,
            age + options.replan_period,
            flying,
            failed | fail_now,
            jnp.where(fail_now, t, fail_t),
            trace,
        )

    init = (
        jnp.asarray(0, jnp.int32),
        start,
        plan0,
        jnp.zeros((), dtype),
        jnp.asarray(True),
        jnp.asarray(False),
        nan,
        trace0,
    )
    _, state, _, _, _, failed, fail_t, trace = jax.lax.while_loop(
        lambda c: c[4] & (c[0] < r), body, init
    )
    return IdealTrace(*trace, failed, fail_t, state.position, start.position)


def _ideal_fn(options: MPCOptions, num_replans: int, num_devices: int):
    fn = jax.vmap(
        functools.partial(_ideal_trial, options=options, num_replans=num_replans),
        in_axes=(0, 0, 0, None),
    )
    if num_devices > 1:
        mesh = Mesh(np.array(jax.devices()[:num_devices]), ("trials",))
        spec = PartitionSpec("trials")
        fn = jax.shard_map(
            fn,
            mesh=mesh,
            in_specs=(spec, spec, spec, PartitionSpec()),
            out_specs=spec,
            check_vma=False,  # the cold solve's lax.cond branches mix shard and replicated values
        )
    return jax.jit(fn)


def _stack_weights(weights: list):
    leaves = [jax.tree_util.tree_leaves(w) for w in weights]
    treedef = jax.tree_util.tree_structure(weights[0])
    stacked = [jnp.stack([jnp.asarray(x[i]) for x in leaves]) for i in range(len(leaves[0]))]
    return jax.tree_util.tree_unflatten(treedef, stacked)


def run_ideal_trials(
    scenario: Scenario,
    landmarks: Landmarks,
    t_f,
    weights: list,
    seeds,
    *,
    options: MPCOptions | None = None,
    devices: int | str = 1,
    num_replans: int | None = None,
) -> IdealTrace:
    """Run B ideal-fidelity trials in one jitted, vmapped call.

    Args:
      scenario: :class:`Scenario`.
      landmarks: :class:`Landmarks` (the features; ground-truth projections).
      t_f: ``(B,)`` final times [s] (> 0).
      weights: B cost weights of the vehicle (OVS or ``Weights.pbvs()`` per trial).
      seeds: ``(B,)`` ints, the force-noise seeds.
      options: :class:`MPCOptions`.
      devices: 1, a device count, or ``"all"``: shard the trials over that many
        JAX devices (``jax.shard_map``; the batch is padded to a multiple).
      num_replans: scan length (default: enough for the largest t_f + margin);
        fixing it across calls avoids recompiles.

    Returns:
      :class:`IdealTrace` with leading dim B (NumPy arrays).
    """
    executable, args, b = _ideal_call(
        scenario, landmarks, t_f, weights, seeds, options, devices, num_replans
    )
    out = executable(*args)
    return jax.tree_util.tree_map(lambda a: np.asarray(a)[:b], out)


def _ideal_call(scenario, landmarks, t_f, weights, seeds, options, devices, num_replans):
    """Validate and lay out the arguments of :func:`run_ideal_trials`; returns the
    compiled executable, its arguments and the number of real (unpadded) trials."""
    options = MPCOptions() if options is None else options
    pts, gpix = check_trial_inputs(scenario, landmarks, list(weights))
    t_f = as_float_array(t_f, "t_f", (None,))
    b = t_f.shape[0]
    if b == 0:
        raise ValueError("no trials: t_f is empty")
    check_positive(t_f, "t_f")
    if len(weights) != b or len(seeds) != b:
        raise ValueError(
            f"t_f, weights and seeds must have the same length, got {b}, "
            f"{len(weights)}, {len(seeds)}"
        )
    n_dev = jax.device_count() if devices == "all" else check_int(devices, "devices", minimum=1)
    if n_dev > jax.device_count():
        raise ValueError(f"devices={n_dev} but JAX sees {jax.device_count()} device(s)")
    if num_replans is None:
        num_replans = options.num_replans(float(np.max(np.asarray(t_f))))
    pad = (-b) % n_dev
    idx = np.concatenate([np.arange(b), np.zeros(pad, int)])
    keys = jnp.stack([jax.random.PRNGKey(int(seeds[i])) for i in idx])
    w = _stack_weights([weights[i] for i in idx])
    fixed = IdealScene(
        jax.tree_util.tree_map(jnp.asarray, scenario.start),
        HoverGoal(
            jnp.asarray(scenario.goal.position, pts.dtype),
            jnp.asarray(scenario.goal.yaw, pts.dtype),
        ),
        pts,
        gpix,
        scenario.camera,
        scenario.vehicle,
    )
    args = (t_f[idx], w, keys, fixed)
    return _ideal_executable(options, int(num_replans), n_dev, args), args, b


_EXECUTABLES: dict = {}


def _ideal_executable(options: MPCOptions, num_replans: int, n_dev: int, args):
    """The compiled ideal sweep for this configuration and these argument shapes
    (ahead-of-time compiled once and cached, so that compilation can be timed apart)."""
    leaves, tree = jax.tree_util.tree_flatten(args)
    avals = tuple((np.shape(a), str(getattr(a, "dtype", type(a)))) for a in leaves)
    key = (options, num_replans, n_dev, tree, avals)
    if key not in _EXECUTABLES:
        _EXECUTABLES[key] = _ideal_fn(options, num_replans, n_dev).lower(*args).compile()
    return _EXECUTABLES[key]


def compile_ideal_trials(
    scenario: Scenario,
    landmarks: Landmarks,
    num_trials: int,
    *,
    options: MPCOptions | None = None,
    devices: int | str = 1,
    num_replans: int,
) -> None:
    """Compile :func:`run_ideal_trials` for ``num_trials`` trials ahead of time (for
    timing compilation separately); later calls with these shapes reuse it."""
    n = check_int(num_trials, "num_trials", minimum=1)
    _ideal_call(
        scenario,
        landmarks,
        [1.0] * n,
        [scenario.vehicle.default_weights()] * n,
        [0] * n,
        options,
        devices,
        num_replans,
    )


def records_from_ideal(
    trace: IdealTrace, methods, t_f, seeds, scenario: Scenario, options: MPCOptions
) -> list[TrialRecord]:
    """Split a batched :class:`IdealTrace` into per-trial :class:`TrialRecord` s (the
    intervals after the trial stopped are dropped)."""
    out = []
    s = options.steps_per_replan
    for b in range(len(methods)):
        active = np.asarray(trace.active[b], bool)
        n_fly = int(active.sum())  # flying intervals are a prefix
        # re-plans that happened: the flying ones plus the one at which it stopped
        n_rep = min(n_fly + 1, active.size)
        err = np.asarray(trace.error[b][:n_rep], float)
        count = np.asarray(trace.count[b][:n_rep], int)
        pos = np.concatenate(
            [trace.start_position[b][None], trace.positions[b][:n_fly].reshape(-1, 3)]
        )
        failed = bool(trace.failed[b])
        controls = np.asarray(trace.controls[b][:n_fly])
        controls = controls.reshape(-1, controls.shape[-1])
        out.append(
            TrialRecord(
                method=methods[b],
                fidelity="ideal",
                t_f=float(t_f[b]),
                s_nom=scenario.distance / float(t_f[b]),
                seed=int(seeds[b]),
                replan_times=np.asarray(trace.time[b][:n_rep], float),
                pixel_error=err,
                gt_pixel_error=err.copy(),
                num_matches=count,
                num_inliers=count.copy(),
                num_visible=count.copy(),
                plan_positions=np.asarray(trace.plan_positions[b][:n_fly]),
                times=options.control_period * np.arange(n_fly * s + 1),
                positions=pos,
                controls=controls,
                failed=failed,
                failure_time=float(trace.failure_time[b]) if failed else None,
                replan_failures=int((~np.asarray(trace.replan_ok[b][:n_fly], bool)).sum()),
                goal_position=np.asarray(scenario.goal.position, float),
                replan_rotations=np.asarray(trace.rotation[b][:n_rep]),
                effort=scenario.vehicle.effort_metrics(controls),
            )
        )
    return out
