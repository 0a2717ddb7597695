"""What an ``ovs`` command will run, validated before any work: :func:`plan` turns the
parsed arguments of ``ovs sweep``, ``ovs study`` and ``ovs tune --closed-loop`` into a
:class:`Plan` — the validated configuration, the settings its results record and how
it executes — or refuses an option that does not apply with a one-line ``ValueError``
naming it. No trial runs here (``tests/test_experiment_options.py`` enumerates every
option against every scenario, fidelity and vehicle this way).
"""

from __future__ import annotations

import argparse
import dataclasses
import os

from ..planning.constraints import MinAltitude, vehicle_control_bounds
from ..runtime import available_cpus
from ..simulation.types import MPCOptions, Scenario
from .closed_loop import ClosedLoopTuning, tuning_settings
from .experiment import SweepConfig, sweep_settings
from .scenarios import MOVING_SPEEDS, TRACK_FINAL_TIMES, default_final_times, moving_loop_options
from .studies import plan_study, study_methods

__all__ = [
    "TUNE_LOOP_DEFAULTS",
    "TUNE_PLANNER_DEFAULTS",
    "Plan",
    "check_planner_tuning",
    "plan",
    "sweep_workers",
    "with_defaults",
]


TUNE_PLANNER_DEFAULTS = dict(
    budget=6.5, steps=5, features=50, control_points=20, segments=64, seed=0
)
"""``ovs tune`` without ``--closed-loop``: the defaults of its own options."""
TUNE_LOOP_DEFAULTS = dict(
    methods=["ovs", "pbvs", "ibvs"],
    tuners=["gradient", "search"],
    batching="vmap",
    clearance=None,
    gradient="implicit",
    trials=16,
    minibatch=None,
    tuner_trials=None,
    training_seeds=[100],
    frames=None,
    workers=1,
    held_out_seeds=32,
    out="tuned",
)
"""``ovs tune --closed-loop``: the defaults of its own options."""


@dataclasses.dataclass(frozen=True)
class Plan:
    """What a command will run, validated before any work (:func:`plan`).

    Attributes:
      kind: the result set it writes (:data:`~ovs_jax.experiments.folders.KINDS`).
      out: its output folder.
      settings: what its results depend on, as ``results.json`` records them.
      execution: how it runs (workers, devices, cores, ...), recorded beside them.
      config: the validated configuration
        (:class:`~ovs_jax.experiments.SweepConfig`, a study's
        :class:`~ovs_jax.experiments.studies.StudyPlan`, a
        :class:`~ovs_jax.experiments.closed_loop.ClosedLoopTuning`).
    """

    kind: str
    out: str
    settings: dict
    execution: dict
    config: object


def _given(args, names) -> list[str]:
    """The options of ``names`` (dests) that the command line set (not None/False)."""
    return [
        "--" + n.replace("_", "-") for n in names if getattr(args, n, None) not in (None, False)
    ]


def _refuse(given: list[str], why: str) -> None:
    if given:
        raise ValueError(f"{', '.join(given)}: {why}")


def plan(args: argparse.Namespace) -> Plan:
    """The :class:`Plan` of ``ovs sweep``, ``ovs study`` or ``ovs tune --closed-loop``:
    every option either applied (and so in the plan's settings or execution) or
    refused here, before any trial, with a one-line ``ValueError`` naming it."""
    if args.command == "sweep":
        return _sweep_plan(args)
    if args.command == "study":
        return _study_plan(args)
    if args.command == "tune" and args.closed_loop:
        return _tuning_plan(args)
    if args.command == "tune":
        check_planner_tuning(args)
    raise ValueError(f"ovs {args.command} writes no result set")


def check_planner_tuning(args) -> None:
    """``ovs tune`` without ``--closed-loop`` refuses the closed-loop options."""
    given = _given(args, [*TUNE_LOOP_DEFAULTS, "overwrite", "resume"])
    _refuse(given, "options of the closed-loop tuning (ovs tune --closed-loop)")


def with_defaults(args, defaults: dict) -> dict:
    """The values of ``defaults``' options: the command line's where it set them (not
    None), else the default."""
    return {k: d if getattr(args, k) is None else getattr(args, k) for k, d in defaults.items()}


def _execution(args, num_trials: int) -> dict:
    return {
        "resume": bool(args.resume),
        "overwrite": bool(args.overwrite),
        "workers": sweep_workers(args, num_trials),
        "cores": args.cores,
        "progress": not args.no_progress,
        **({"rerun": args.rerun} if getattr(args, "rerun", None) else {}),
    }


def _sweep_plan(args) -> Plan:
    moving = args.scenario == "moving"
    if args.fidelity == "ideal":
        _refuse(_given(args, ["detector", "max_features"]), "rendered-fidelity options")
    if args.mode == "track":
        _refuse(_given(args, ["iterations"]), "track mode plans once (no warm re-plans)")
    if moving:
        scenario_options = dict(speeds=args.speeds, yaw_rate=args.yaw_rate or 0.0)
        options = moving_loop_options(**_loop_changes(args))
        tfs = args.tf
    else:
        _refuse(_given(args, ["speeds", "yaw_rate"]), "belong to --scenario moving")
        scenario_options = {}
        options = MPCOptions.for_fidelity(args.fidelity, **_loop_changes(args))
        if args.tf:
            tfs = args.tf
        elif args.vehicle == "quadrotor" and args.mode == "track":
            tfs = TRACK_FINAL_TIMES
        else:
            tfs = default_final_times(args.vehicle)
    methods = tuple(args.methods or ("ovs", "pbvs"))
    num_trials = (len(tfs) if tfs else len(args.speeds or MOVING_SPEEDS)) * len(methods)
    workers = sweep_workers(args, num_trials * args.seeds)
    config = SweepConfig(
        vehicle=args.vehicle,
        fidelity=args.fidelity,
        mode=args.mode,
        final_times=None if tfs is None else tuple(tfs),
        methods=methods,
        seeds=args.seeds,
        scene=args.scene,
        detector=args.detector or "sift",
        max_features=_max_features(args.max_features),
        options=options,
        devices=args.devices,
        batch_size=args.batch_size,
        allow_paths=tuple(args.allow_path),
        workers=workers,
        cluster=args.cluster,
        tuned=args.tuned,
        scenario=args.scenario,
        **scenario_options,
    )
    kind = "moving-sweep" if moving else "sweep"
    execution = {**_execution(args, num_trials * args.seeds), **config.execution()}
    return Plan(kind, args.out or "sweep", sweep_settings(config), execution, config)


def _max_features(value):
    """``--max-features``: None (the default 1000), 0 (unlimited: None) or a count."""
    if value is None:
        return 1000
    return None if value == 0 else value


def _study_plan(args) -> Plan:
    tfs = tuple(args.tf) if args.tf else default_final_times(args.vehicle)
    methods = None if args.methods is None else tuple(args.methods)
    num_trials = len(tfs) * len(study_methods(args.name, methods, args.vehicle)) * args.seeds
    changes = _constraint_changes(args)  # without them the study keeps its defaults
    workers = sweep_workers(args, num_trials)
    study = plan_study(
        args.name,
        seeds=args.seeds,
        final_times=tfs,
        vehicle=args.vehicle,
        fidelity=args.fidelity,
        methods=methods,
        values=args.levels,
        focal_errors=args.focal_errors,
        principal_errors=args.principal_errors,
        batch_size=args.batch_size,
        devices=args.devices,
        workers=workers,
        tuned=args.tuned,
        **({"options": MPCOptions.for_fidelity(args.fidelity, **changes)} if changes else {}),
    )
    execution = {**_execution(args, num_trials), **study.configs[0].execution()}
    return Plan("study", args.out or f"study_{args.name}", study.settings, execution, study)


def _tuning_plan(args) -> Plan:
    _refuse(
        _given(args, [*TUNE_PLANNER_DEFAULTS, "thrust_weight"]),
        "options of the planner's tuning (ovs tune without --closed-loop)",
    )
    v = with_defaults(args, TUNE_LOOP_DEFAULTS)
    config = ClosedLoopTuning(
        methods=tuple(v["methods"]),
        tuners=tuple(v["tuners"]),
        batching=v["batching"],
        clearance=v["clearance"],
        gradient=v["gradient"],
        **({} if args.tf is None else {"final_times": tuple(args.tf)}),
        seeds=tuple(v["training_seeds"]),
        budget=v["trials"],
        minibatch=v["minibatch"],
        tuner_budgets=tuple(v["tuner_trials"] or ()),
        num_frames=v["frames"],
        learning_rate=args.lr,
        held_out_seeds=v["held_out_seeds"],
        workers=v["workers"],
    )
    settings = {**tuning_settings(config), "methods": list(config.methods)}
    execution = {
        "workers": config.workers,
        "resume": bool(args.resume),
        "overwrite": bool(args.overwrite),
    }
    return Plan("tuning", v["out"], settings, execution, config)


def sweep_workers(args, num_trials: int) -> int:
    """``--workers``: a count, or for 'auto' one per available core (at most one per
    trial) for rendered trials, which are host-bound (rendering, OpenCV, one small
    jitted program after another); 1 for ideal ones (jitted batches or cheap trials;
    tracing the loop is ~15 s of Python per process) and with ``--rerun`` (camera
    views are logged live, in this process)."""
    if args.workers != "auto":
        return args.workers
    if args.fidelity == "ideal" or getattr(args, "rerun", None):
        return 1
    try:
        cores = len(available_cpus())  # after --cores, which pins this process
    except OSError:  # pragma: no cover - no affinity API (macOS)
        cores = os.cpu_count() or 1
    return max(1, min(cores, num_trials))


def _loop_changes(args) -> dict:
    """The sweep's :class:`MPCOptions` changes from ``--noise``, ``--iterations``,
    ``--clearance`` and ``--control-bounds`` (applied to the scenario's defaults:
    :meth:`MPCOptions.for_fidelity`, or the moving target's
    :func:`~ovs_jax.experiments.scenarios.moving_loop_options`)."""
    changes = {"force_noise_std": args.noise, **_constraint_changes(args)}
    if args.iterations is not None:
        changes["realtime_iterations"] = None if args.iterations == "converge" else args.iterations
    return changes


def _constraint_changes(args) -> dict:
    """``MPCOptions`` changes for ``--clearance`` and ``--control-bounds`` (none
    without them)."""
    constraints = []
    if getattr(args, "clearance", None) is not None:
        constraints.append(MinAltitude(args.clearance))
    if getattr(args, "control_bounds", False):
        try:
            bounds = vehicle_control_bounds(Scenario.for_vehicle(args.vehicle).vehicle)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"--control-bounds: {exc}") from None
        constraints.append(bounds)
    return {"constraints": tuple(constraints)} if constraints else {}
