"""The ideal fidelity of the closed loop: no images, landmark projections, fully jitted.

The features of a re-plan are the goal-image landmarks in the true camera's field of
view, measured from the true pose with the trial's errors (pixel and depth noise, a
wrong camera calibration; none by default, then they are the ground truth), and the
goal pose is estimated from them (:mod:`.sensing`). The controller
(:mod:`.ideal_controllers`) is the MPC re-planner (OVS, PBVS; :mod:`.mpc`) or the IBVS
baseline (:mod:`ovs_jax.servoing.ibvs`, flown by :mod:`.velocity`). One trial is a
``while_loop`` over frames; a batch of trials (speeds × methods × seeds × error
levels) is one ``vmap``-ped, compiled call, optionally sharded over JAX devices.
"""

from __future__ import annotations

import contextlib
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, PartitionSpec

from ..compilation import batched_like, compile_lowered
from ..geometry.camera import Camera
from ..perception.landmarks import Landmarks
from ..servoing.ibvs import IBVSGains
from ..validation import as_float_array, check_int, check_positive
from ..vehicles.state import HoverGoal, State
from .ideal_controllers import IBVSController, MPCController
from .mpc import stop_flags, tree_where
from .sensing import SensorErrors, measure_landmarks, planner_camera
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


def _closed_loop_trial(
    t_f, controller, key, errors, fixed: IdealScene, *, options: MPCOptions, num_replans: int
):
    """One ideal-fidelity trial (no batch dims) of ``controller`` (the MPC re-planner or
    IBVS): a ``while_loop`` over frames that ends when the trial stops (converged,
    timed out or failed) or after ``num_replans``; entries of the trace past the stop
    keep their fill values (NaN error, inactive). Every frame measures the landmarks
    with ``errors`` (:func:`~ovs_jax.simulation.sensing.measure_landmarks`). Under
    ``vmap`` a batch loops until its last trial stops, so batches of similar final
    times waste little work."""
    start, goal, pts, gpix = fixed.start, fixed.goal, fixed.points, fixed.goal_pixels
    true_camera = fixed.camera
    camera = planner_camera(true_camera, errors)
    goal_p = goal.position
    dtype = pts.dtype
    sense_key = jax.random.fold_in(key, SENSE_STREAM)

    def measure(state, i):
        return measure_landmarks(
            true_camera,
            errors,
            pts,
            gpix,
            goal,
            state.position,
            state.rotation,
            jax.random.fold_in(sense_key, i),
        )

    carry0 = controller.start(t_f, measure(start, 0), fixed, camera)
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
        measured = measure(state, i)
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


def _trial(t_f, weights, key, errors, fixed, *, options, num_replans, method):
    """One trial of ``method`` (static: ``"mpc"`` for OVS and PBVS, ``"ibvs"``; the
    weights of an IBVS trial are ignored)."""
    if method == "ibvs":
        controller = IBVSController(IBVSGains(), options)
    else:
        controller = MPCController(weights, options)
    return _closed_loop_trial(
        t_f, controller, key, errors, fixed, options=options, num_replans=num_replans
    )


def _ideal_fn(options: MPCOptions, num_replans: int, num_devices: int, method: str):
    fn = jax.vmap(
        functools.partial(_trial, options=options, num_replans=num_replans, method=method),
        in_axes=(0, 0, 0, 0, None),
    )
    if num_devices > 1:
        mesh = Mesh(np.array(jax.devices()[:num_devices]), ("trials",))
        spec = PartitionSpec("trials")
        fn = jax.shard_map(
            fn,
            mesh=mesh,
            in_specs=(spec, spec, spec, spec, PartitionSpec()),
            out_specs=spec,
            check_vma=False,  # the cold solve's lax.cond branches mix shard and replicated values
        )
    return jax.jit(fn)


def _stack_weights(weights: list, dtype=None):
    """Stack B pytrees of the same structure leafwise (a leading batch dim)."""
    leaves = [jax.tree_util.tree_leaves(w) for w in weights]
    treedef = jax.tree_util.tree_structure(weights[0])
    stacked = [jnp.stack([jnp.asarray(x[i], dtype) for x in leaves]) for i in range(len(leaves[0]))]
    return jax.tree_util.tree_unflatten(treedef, stacked)


def run_ideal_trials(
    scenario: Scenario,
    landmarks: Landmarks,
    t_f,
    weights,
    seeds,
    *,
    errors=None,
    controller: str = "mpc",
    options: MPCOptions | None = None,
    devices: int | str = 1,
    num_replans: int | None = None,
    single_precision: bool = False,
) -> IdealTrace:
    """Run B ideal-fidelity trials in one jitted, vmapped call.

    Args:
      scenario: :class:`Scenario`.
      landmarks: :class:`Landmarks` (the features; ground-truth projections).
      t_f: ``(B,)`` final times [s] (> 0).
      weights: B cost weights of the vehicle (OVS or ``Weights.pbvs()`` per trial);
        None for IBVS.
      seeds: ``(B,)`` ints, the noise seeds (force noise; measurement noise from a
        separate stream of the same seed).
      errors: the measurement errors (:class:`~ovs_jax.simulation.sensing.SensorErrors`):
        None (none), one for all trials, or B of them (one compiled call whatever
        their values).
      controller: ``"mpc"`` (OVS/PBVS re-planning) or ``"ibvs"`` (the IBVS baseline,
        :mod:`ovs_jax.servoing.ibvs`; quadrotor only).
      options: :class:`MPCOptions`.
      devices: 1, a device count, or ``"all"``: shard the trials over that many
        JAX devices (``jax.shard_map``; the batch is padded to a multiple).
      num_replans: scan length (default: enough for the largest t_f + margin);
        fixing it across calls avoids recompiles.
      single_precision: trace, compile and run the batch in float32 (as JAX does
        without x64), the inputs cast to it. 1.27–1.35× faster per trial on this
        project's CPU, but it does **not** hold the default scenario's accuracy:
        in the 32-seed ideal sweep OVS failed 33 of 224 trials in float32 and none
        in float64, cell means moved by up to 35 px (docs/benchmarks.md), so the
        sweeps run in float64. For exploration (e.g. on a GPU, where float64 is slow).

    Returns:
      :class:`IdealTrace` with leading dim B (NumPy arrays; float32 ones with
      ``single_precision``).

    Raises:
      TypeError, ValueError: inputs of the wrong type, length or value.
    """
    with _precision(single_precision):
        executable, args, b = _ideal_call(
            scenario,
            landmarks,
            t_f,
            weights,
            seeds,
            errors,
            controller,
            options,
            devices,
            num_replans,
            single_precision,
        )
        out = executable(*args)
    return jax.tree_util.tree_map(lambda a: np.asarray(a)[:b], out)


def _precision(single: bool):
    """The context a batch is traced, compiled and run in: JAX's default precision,
    or float32 (x64 off) for ``single`` (a bool, else TypeError)."""
    if not isinstance(single, bool):
        raise TypeError(f"single_precision must be a bool, got {type(single).__name__}")
    return jax.enable_x64(False) if single else contextlib.nullcontext()


CONTROLLERS = ("mpc", "ibvs")
"""What flies an ideal trial: the re-planning MPC (OVS, PBVS) or IBVS."""


def _check_errors(errors, b: int) -> list[SensorErrors]:
    if errors is None:
        return [SensorErrors()] * b
    if isinstance(errors, SensorErrors):
        return [errors] * b
    errors = list(errors)
    if len(errors) != b or not all(isinstance(e, SensorErrors) for e in errors):
        raise ValueError(
            f"errors must be None, one SensorErrors or {b} of them (one per trial), "
            f"got {len(errors)} items"
        )
    return errors


def _ideal_call(
    scenario,
    landmarks,
    t_f,
    weights,
    seeds,
    errors,
    controller,
    options,
    devices,
    num_replans,
    single_precision=False,
):
    """Validate and lay out the arguments of :func:`run_ideal_trials`; returns the
    compiled executable, its arguments and the number of real (unpadded) trials."""
    options = MPCOptions() if options is None else options
    if controller not in CONTROLLERS:
        raise ValueError(f"controller must be one of {CONTROLLERS}, got {controller!r}")
    t_f = as_float_array(t_f, "t_f", (None,))
    b = t_f.shape[0]
    if b == 0:
        raise ValueError("no trials: t_f is empty")
    check_positive(t_f, "t_f")
    if controller == "ibvs":
        if scenario.vehicle.flat_dim != 4 or getattr(scenario.vehicle, "flat_order", 0) < 4:
            raise ValueError(
                "IBVS flies (x, y, z, yaw) velocity commands: it needs the quadrotor, got "
                f"{type(scenario.vehicle).__name__}"
            )
        pts, gpix = check_trial_inputs(scenario, landmarks, [])
        weights = [None] * b
    else:
        weights = list(weights)
        pts, gpix = check_trial_inputs(scenario, landmarks, weights)
    if len(weights) != b or len(seeds) != b:
        raise ValueError(
            f"t_f, weights and seeds must have the same length, got {b}, "
            f"{len(weights)}, {len(seeds)}"
        )
    errors = _check_errors(errors, b)
    n_dev = jax.device_count() if devices == "all" else check_int(devices, "devices", minimum=1)
    if n_dev > jax.device_count():
        raise ValueError(f"devices={n_dev} but JAX sees {jax.device_count()} device(s)")
    if num_replans is None:
        num_replans = options.num_replans(float(np.max(np.asarray(t_f))))
    pad = (-b) % n_dev
    idx = np.concatenate([np.arange(b), np.zeros(pad, int)])
    keys = jnp.stack([jax.random.PRNGKey(int(seeds[i])) for i in idx])
    w = None if controller == "ibvs" else _stack_weights([weights[i] for i in idx])
    err = _stack_weights([errors[i] for i in idx], pts.dtype)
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
    args = (t_f[idx], w, keys, err, fixed)
    if single_precision:
        args = _cast_floats(args, jnp.float32)
    return _ideal_executable(options, int(num_replans), n_dev, controller, args), args, b


def _cast_floats(tree, dtype):
    """Every floating leaf of ``tree`` as ``dtype`` (keys and integers kept)."""

    def cast(a):
        a = jnp.asarray(a)
        return a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a

    return jax.tree_util.tree_map(cast, tree)


_EXECUTABLES: dict = {}


def _ideal_executable(options: MPCOptions, num_replans: int, n_dev: int, controller: str, args):
    """The compiled ideal sweep for this configuration and these argument shapes
    (ahead-of-time compiled once and cached, so that compilation can be timed apart)."""
    leaves, tree = jax.tree_util.tree_flatten(args)
    avals = tuple((np.shape(a), str(getattr(a, "dtype", type(a)))) for a in leaves)
    key = (options, num_replans, n_dev, controller, tree, avals)
    if key not in _EXECUTABLES:
        fn = _ideal_fn(options, num_replans, n_dev, controller)
        _EXECUTABLES[key] = compile_lowered(fn.lower(*args))
    return _EXECUTABLES[key]


def compile_ideal_trials(
    scenario: Scenario,
    landmarks: Landmarks,
    num_trials: int,
    *,
    controller: str = "mpc",
    options: MPCOptions | None = None,
    devices: int | str = 1,
    num_replans: int,
    single_precision: bool = False,
) -> None:
    """Compile :func:`run_ideal_trials` for ``num_trials`` trials ahead of time (for
    timing compilation separately); later calls with these shapes reuse it."""
    n = check_int(num_trials, "num_trials", minimum=1)
    with _precision(single_precision):
        _ideal_call(
            scenario,
            landmarks,
            [1.0] * n,
            [scenario.vehicle.default_weights()] * n,
            [0] * n,
            None,
            controller,
            options,
            devices,
            num_replans,
            single_precision,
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
                plan_positions=(
                    np.zeros((0, options.num_segments + 1, 3))
                    if methods[b] == "ibvs"  # no plan
                    else np.asarray(trace.plan_positions[b][:n_fly])
                ),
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
