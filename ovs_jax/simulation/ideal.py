"""The ideal fidelity of the closed loop: no images, landmark projections, fully jitted.

The features of a re-plan are the goal-image landmarks in the true camera's field of
view, measured from the true pose with the trial's errors (pixel and depth noise, a
wrong camera calibration; none by default, then they are the ground truth), and the
goal pose is estimated from them (:mod:`.sensing`). The controller
(:mod:`.controllers`) is the MPC re-planner (OVS, PBVS; :mod:`.mpc`) or the IBVS
baseline (:mod:`ovs_jax.servoing.ibvs`, flown by :mod:`.velocity`). One trial is a
``while_loop`` over frames (:mod:`.ideal_loop`); a batch of trials (speeds × methods ×
seeds × error levels) is one ``vmap``-ped, compiled call, optionally sharded over JAX
devices. This module is the host side: argument checks, the batch's layout, its
compilation, and per-trial records.
"""

from __future__ import annotations

import contextlib
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..compilation import cast_floats, compile_lowered
from ..perception.landmarks import Landmarks
from ..servoing.ibvs import IBVSGains
from ..validation import as_float_array, check_int, check_positive
from ..vehicles.state import HoverGoal
from .controllers import CONTROLLERS, controller_for
from .ideal_loop import IdealScene, IdealTrace, trials_fn
from .loop import trial_record
from .moving import MovingScenario, TargetControllerSpec, meeting_errors, moving_scene
from .sensing import SensorErrors
from .types import MPCOptions, Scenario, TrialRecord, check_trial_inputs

__all__ = [
    "IdealBatch",
    "IdealScene",
    "IdealTrace",
    "compile_ideal_trials",
    "ideal_scene",
    "records_from_ideal",
    "run_ideal_trials",
    "shared_start",
    "stack_trees",
]


def shared_start(t_f, weights, seeds, errors) -> bool:
    """Whether B trials start from one frame-0 carry (then the batch plans its cold
    start once): the same final time, weights and measurement errors, and a frame-0
    measurement that does not depend on the seed (no pixel or depth noise, or one seed
    for all).

    Args:
      t_f: (B,) final times. weights: B weight pytrees (or Nones, IBVS).
      seeds: B ints. errors: B :class:`~ovs_jax.simulation.sensing.SensorErrors`.
    """

    def same(items):
        first = [np.asarray(x) for x in jax.tree_util.tree_leaves(items[0])]
        return all(
            all(
                np.array_equal(u, np.asarray(v))
                for u, v in zip(first, jax.tree_util.tree_leaves(x), strict=True)
            )
            for x in items[1:]
        )

    noiseless = all(float(e.pixel_noise) == 0.0 and float(e.depth_noise) == 0.0 for e in errors)
    return (
        bool(np.all(np.asarray(t_f) == np.asarray(t_f)[0]))
        and same(list(weights))
        and same(list(errors))
        and (noiseless or len(set(int(s) for s in seeds)) == 1)
    )


def ideal_scene(scenario: Scenario, points, goal_pixels) -> IdealScene:
    """The :class:`IdealScene` of ``scenario`` with the checked landmarks ``points
    (M, 3)`` and their goal pixels ``(M, 2)`` (:func:`~ovs_jax.simulation.check_trial_inputs`):
    the start, the true goal, the camera and the vehicle, as JAX values."""
    return IdealScene(
        jax.tree_util.tree_map(jnp.asarray, scenario.start),
        HoverGoal(
            jnp.asarray(scenario.goal.position, points.dtype),
            jnp.asarray(scenario.goal.yaw, points.dtype),
        ),
        points,
        goal_pixels,
        scenario.camera,
        scenario.vehicle,
    )


def stack_trees(weights: list, dtype=None):
    """Stack B pytrees of the same structure leafwise (a leading batch dim)."""
    leaves = [jax.tree_util.tree_leaves(w) for w in weights]
    treedef = jax.tree_util.tree_structure(weights[0])
    stacked = [jnp.stack([jnp.asarray(x[i], dtype) for x in leaves]) for i in range(len(leaves[0]))]
    return jax.tree_util.tree_unflatten(treedef, stacked)


class IdealBatch(NamedTuple):
    """A batch of ideal trials as :func:`run_ideal_trials` takes it (same names and
    meanings): what flies (``scenario``, ``landmarks``, the B ``t_f``, ``weights`` and
    ``seeds``, the measurement ``errors``, the ``controller`` and its ``options``) and
    how (``devices``, ``num_replans``, ``single_precision``)."""

    scenario: object
    landmarks: object
    t_f: object
    weights: object
    seeds: object
    errors: object = None
    controller: str = "mpc"
    options: MPCOptions | None = None
    devices: int | str = 1
    num_replans: int | None = None
    single_precision: bool = False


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

    A batch whose trials share their first frame (one final time, one set of weights
    and of errors, and no pixel or depth noise or one seed: a sweep's batches of one
    speed and method) plans the MPC's cold start once and broadcasts it (~20 % of a
    batch of 32's time); any other batch plans it per trial (a second compiled
    program for the same shapes).

    A :class:`~ovs_jax.simulation.moving.MovingScenario` runs the same loop with the
    moving target's controllers (the MPC with the target as its goal source, or the
    target's IBVS: :class:`~ovs_jax.simulation.moving.TargetControllerSpec`),
    measuring the platform's landmarks (``landmarks`` None); its batches plan their
    first frame per trial.

    Args:
      scenario: :class:`Scenario` or :class:`~ovs_jax.simulation.moving.MovingScenario`.
      landmarks: :class:`Landmarks` (the features; ground-truth projections); None
        for a moving scenario.
      t_f: ``(B,)`` final times [s] (> 0).
      weights: B cost weights of the vehicle (OVS or ``Weights.pbvs()`` per trial);
        for IBVS None (its default gains) or B :class:`~ovs_jax.servoing.IBVSGains`.
      seeds: ``(B,)`` ints, the noise seeds (force noise; measurement noise from a
        separate stream of the same seed).
      errors: the measurement errors (:class:`~ovs_jax.simulation.sensing.SensorErrors`):
        None (none), one for all trials, or B of them (one compiled call whatever
        their values).
      controller: ``"mpc"`` (OVS/PBVS re-planning), ``"ibvs"`` (the IBVS baseline,
        :mod:`ovs_jax.servoing.ibvs`; quadrotor only) or ``"track"`` (plan once with
        ``weights`` and track, paper §IV; :mod:`ovs_jax.simulation.controllers`).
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
    batch = IdealBatch(
        scenario,
        landmarks,
        t_f,
        weights,
        seeds,
        errors=errors,
        controller=controller,
        options=options,
        devices=devices,
        num_replans=num_replans,
        single_precision=single_precision,
    )
    with _precision(single_precision):
        executable, args, b = _ideal_call(batch)
        out = executable(*args)
    return jax.tree_util.tree_map(lambda a: np.asarray(a)[:b], out)


def _precision(single: bool):
    """The context a batch is traced, compiled and run in: JAX's default precision,
    or float32 (x64 off) for ``single`` (a bool, else TypeError)."""
    if not isinstance(single, bool):
        raise TypeError(f"single_precision must be a bool, got {type(single).__name__}")
    return jax.enable_x64(False) if single else contextlib.nullcontext()


def _ibvs_gains(gains, b: int) -> list:
    """IBVS trials' gains: None (the defaults for all), or B of them, each an
    :class:`~ovs_jax.servoing.IBVSGains` (None: the defaults); the defaults for all
    stay None (the static program of the committed sweeps)."""
    if gains is None:
        return [None] * b
    gains = list(gains)
    if all(g is None for g in gains):
        return gains
    bad = [type(g).__name__ for g in gains if g is not None and not isinstance(g, IBVSGains)]
    if bad:
        raise TypeError(f"IBVS trials take IBVSGains (or None) as weights, got {bad[0]}")
    return [IBVSGains() if g is None else g for g in gains]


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


def _ideal_call(batch: IdealBatch):
    """Validate and lay out an :class:`IdealBatch` (the arguments of
    :func:`run_ideal_trials`); returns the compiled executable, its arguments and the
    number of real (unpadded) trials."""
    scenario, landmarks, t_f, weights, seeds, errors, controller, options = batch[:8]
    devices, num_replans, single_precision = batch[8:]
    options = MPCOptions() if options is None else options
    if controller not in CONTROLLERS:
        raise ValueError(f"controller must be one of {CONTROLLERS}, got {controller!r}")
    t_f = as_float_array(t_f, "t_f", (None,))
    b = t_f.shape[0]
    if b == 0:
        raise ValueError("no trials: t_f is empty")
    check_positive(t_f, "t_f")
    moving = isinstance(scenario, MovingScenario)
    if moving:
        if landmarks is not None or controller == "track":
            raise ValueError(
                "a MovingScenario measures its platform's landmarks (landmarks=None) and "
                f"re-plans or servos (controller 'mpc' or 'ibvs'), got controller={controller!r}"
            )
        fixed = moving_scene(scenario)
        pts = fixed.points
        weights = [None] * b if controller == "ibvs" else list(weights)
        controller = TargetControllerSpec(controller, tuple(float(x) for x in scenario.offset))
    elif controller == "ibvs":
        if scenario.vehicle.flat_dim != 4 or getattr(scenario.vehicle, "flat_order", 0) < 4:
            raise ValueError(
                "IBVS flies (x, y, z, yaw) velocity commands: it needs the quadrotor, got "
                f"{type(scenario.vehicle).__name__}"
            )
        pts, gpix = check_trial_inputs(scenario, landmarks, [])
        weights = _ibvs_gains(weights, b)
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
    if all(x is None for x in weights):  # IBVS with its default gains, static
        w = None
    else:
        dtype = pts.dtype if controller == "ibvs" else None  # gains: Python floats
        w = stack_trees([weights[i] for i in idx], dtype)
    err = stack_trees([errors[i] for i in idx], pts.dtype)
    if not moving:
        fixed = ideal_scene(scenario, pts, gpix)
    shared = not moving and shared_start(t_f, weights, seeds, errors)
    if controller == "track":  # its first carry holds the seed's force noise
        shared = shared and len({int(x) for x in seeds}) == 1
    args = (t_f[idx], w, keys, err, fixed, options)
    if single_precision:
        args = cast_floats(args, jnp.float32)
    executable = _ideal_executable(int(num_replans), n_dev, controller, shared, args)
    return executable, args, b


_EXECUTABLES: dict = {}


def _ideal_executable(num_replans: int, n_dev: int, controller: str, shared: bool, args):
    """The compiled ideal sweep for this configuration and these argument shapes
    (ahead-of-time compiled once and cached, so that compilation can be timed apart).
    The loop options are the last argument: their tree structure (timing, solver,
    horizon) is part of the key, their rules are data."""
    leaves, tree = jax.tree_util.tree_flatten(args)
    avals = tuple((np.shape(a), str(getattr(a, "dtype", type(a)))) for a in leaves)
    key = (num_replans, n_dev, controller, shared, tree, avals)
    if key not in _EXECUTABLES:
        fn = trials_fn(num_replans, n_dev, controller, shared)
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
    shared_start: bool = True,
) -> None:
    """Compile :func:`run_ideal_trials` for ``num_trials`` trials ahead of time (for
    timing compilation separately); later calls with these shapes reuse it.

    ``shared_start``: compile the program for batches whose trials share their first
    frame (one final time, one set of weights and of errors, no measurement noise; as
    a sweep's batches of one speed and method are), which plans the cold start once;
    False: the program for other batches, which plans it per trial (a batch of one
    trial always shares its start: then the flag makes no difference)."""
    n = check_int(num_trials, "num_trials", minimum=1)
    if not isinstance(shared_start, bool):
        raise TypeError(f"shared_start must be a bool, got {type(shared_start).__name__}")
    with _precision(single_precision):
        _ideal_call(
            IdealBatch(
                scenario,
                landmarks,
                [1.0] * n if shared_start else [1.0 + i for i in range(n)],
                [scenario.vehicle.default_weights()] * n,
                [0] * n,
                controller=controller,
                options=options,
                devices=devices,
                num_replans=num_replans,
                single_precision=single_precision,
            )
        )


def records_from_ideal(
    trace: IdealTrace,
    methods,
    t_f,
    seeds,
    scenario: Scenario,
    options: MPCOptions,
    controller: str = "mpc",
    fidelity: str = "ideal",
    meet_tolerance: float = 0.1,
) -> list[TrialRecord]:
    """Split a batched :class:`IdealTrace` of ``controller``'s trials (as in
    :func:`run_ideal_trials`) into per-trial :class:`TrialRecord` s
    (:func:`~ovs_jax.simulation.loop.trial_record`; the frames after a trial stopped are
    dropped). ``methods``, ``t_f``, ``seeds``: each trial's method name, final time and
    seed; ``fidelity``: what the records say (a stacked batch of rendered trials is
    split the same way).

    A :class:`~ovs_jax.simulation.moving.MovingScenario`'s records are built against
    its :meth:`~ovs_jax.simulation.moving.MovingScenario.meeting_scenario` and carry
    as ``extra`` the platform's ``speed`` and ``yaw_rate`` and the meeting errors
    (:func:`~ovs_jax.simulation.moving.meeting_errors` with ``meet_tolerance`` [m];
    None where a value does not exist)."""
    extras = [{}] * len(methods)
    if isinstance(scenario, MovingScenario):
        err = meeting_errors(trace, scenario, options, meet_tolerance)
        motion = {"speed": float(scenario.speed), "yaw_rate": float(scenario.yaw_rate)}
        extras = [
            {
                **motion,
                **{
                    key: (float(v[i]) if np.isfinite(float(v[i])) else None)
                    for key, v in err.items()
                },
            }
            for i in range(len(methods))
        ]
        scenario = scenario.meeting_scenario()
    plans = controller_for(controller, None, options).records_plans
    out = []
    for b, method in enumerate(methods):
        rows = jax.tree_util.tree_map(lambda a, b=b: np.asarray(a[b]), trace.rows)
        out.append(
            trial_record(
                rows,
                bool(trace.failed[b]),
                trace.failure_time[b],
                trace.start_position[b],
                method=method,
                fidelity=fidelity,
                t_f=t_f[b],
                seed=seeds[b],
                scenario=scenario,
                options=options,
                plans=plans,
            )
        )
        out[-1].extra = extras[b]
    return out
