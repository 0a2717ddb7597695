"""The speed sweep of the paper's Tables I–II (an edge module: file I/O, progress).

:func:`run_sweep` runs OVS and PBVS closed-loop trials over final times and seeds
(:mod:`ovs_jax.simulation`), writes ``results.json`` after every finished trial
(or batch of ideal trials) so an interrupted sweep keeps its work and
``resume=True`` continues it, keeps each trial's tracks in ``tracks/*.npz`` and
at the end writes ``table.md``, ``image_error.png`` and ``trajectories.png``.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable

import jax
import numpy as np

from ..geometry.rotations import yaw_rotation
from ..perception.features import describe_image
from ..perception.landmarks import goal_landmarks
from ..runtime import prepare_worker
from ..simulation.ideal import records_from_ideal, run_ideal_trials
from ..simulation.moving import MovingScenario
from ..simulation.moving_rendered import (
    moving_renderer,
    platform_goal_image,
    run_rendered_moving_trial,
)
from ..simulation.rendered import run_rendered_trial
from ..simulation.tracking import run_tracking_trial
from ..simulation.types import Scenario, TrialRecord
from ..vehicles.defaults import default_vehicle
from ..world.render import Renderer
from ..world.scene import (
    load_scene,
)
from .dispatch import run_tasks
from .experiment import (
    DEFAULT_METHODS,
    FIDELITIES,
    FOV_METHOD,
    METHODS,
    MODES,
    SCENARIOS,
    SweepConfig,
    check_scenario_constraints,
    config_from_settings,
    method_options,
    moving_methods,
    sweep_settings,
)
from .figures import moving_paths, write_figures, write_moving_paths, write_table
from .folders import claim_result_folder
from .parameters import load_parameters
from .progress import SweepProgress
from .recording import write_moving_recording
from .results import (
    ResultStore,
    TrialsRaised,
    axis_of,
    load_results_file,
    moving_row,
    save_track,
    track_file_name,
)
from .scenarios import (
    CAR_FINAL_TIMES,
    MOVING_MEET_TOLERANCE,
    PAPER_FINAL_TIMES,
    TRACK_FINAL_TIMES,
    moving_weights,
    vehicle_scene_path,
    with_image_weight,
)

__all__ = [
    "DEFAULT_METHODS",
    "SCENARIOS",
    "check_scenario_constraints",
    "moving_methods",
    "FIDELITIES",
    "IDEAL_CHUNK",
    "METHODS",
    "MODES",
    "CAR_FINAL_TIMES",
    "PAPER_FINAL_TIMES",
    "TRACK_FINAL_TIMES",
    "SweepConfig",
    "config_from_settings",
    "run_sweep",
    "run_sweep_task",
    "sweep_inputs",
    "sweep_settings",
]

IDEAL_CHUNK = 32
"""Ideal fidelity without ``batch_size``: trials per jitted call and device (results are
written after each call). The trials run in order of final time, so a chunk holds
trials of one or two final times and its loop stops soon after its last trial does."""


@dataclasses.dataclass(frozen=True)
class _Setting:
    """What every trial of a sweep shares, built once per process (:func:`_setting`)."""

    scenario: Scenario
    scene: object
    renderer: Renderer
    goal_view: object
    landmarks: object
    goal_features: object
    weights: dict


def _setting(config: SweepConfig) -> _Setting:
    """The scenario, scene, renderer, goal view and its landmarks and features, and the
    methods' weights of ``config`` (cached: a worker builds them once)."""
    rendered = config.fidelity == "rendered"
    return _build_setting(
        config.vehicle,
        _scene_path(config),
        config.allow_paths,
        config.num_landmarks,
        config.detector if rendered else None,
        config.max_features if rendered else None,
    )


def sweep_inputs(config: SweepConfig):
    """``(Scenario, Landmarks)`` of ``config``: its vehicle's scenario and the goal
    image's landmarks in its scene (what an ideal trial of the sweep measures)."""
    st = _setting(config)
    return st.scenario, st.landmarks


def _scene_path(config: SweepConfig):
    """The scene file of ``config``: its own, else its vehicle's (a packaged scene, or
    the one of a user's vehicle's ``sweep_scenario``)."""
    if config.scene is not None:
        return config.scene
    return vehicle_scene_path(config.vehicle)


@functools.lru_cache(maxsize=1)
def _scene(scene_path, allow_paths):
    """The sweep's scene, loaded (and checked) once per process."""
    return load_scene(scene_path, allow_paths=allow_paths)


@functools.lru_cache(maxsize=1)
def _build_setting(
    vehicle, scene_path, allow_paths, num_landmarks, detector, max_features
) -> _Setting:
    scenario = Scenario.for_vehicle(vehicle)
    scene = _scene(scene_path, allow_paths)
    renderer = Renderer(scene, scenario.camera)
    goal_rotation = np.asarray(yaw_rotation(float(scenario.goal.yaw)))
    goal_view = renderer(np.asarray(scenario.goal.position), goal_rotation)
    landmarks = goal_landmarks(
        goal_view.bgr,
        goal_view.depth,
        scenario.camera,
        scenario.goal,
        max_landmarks=num_landmarks,
    )
    goal_features = None
    if detector is not None:
        goal_features = describe_image(goal_view.bgr, detector=detector, max_features=max_features)
    ovs_weights = scenario.vehicle.default_weights()
    weights = {"ovs": ovs_weights, "pbvs": with_image_weight(ovs_weights, 0.0)}
    weights[FOV_METHOD] = weights["pbvs"]
    weights["ibvs"] = None
    return _Setting(scenario, scene, renderer, goal_view, landmarks, goal_features, weights)


def run_sweep_task(config: SweepConfig, trials, observers=None) -> list[TrialRecord]:
    """Run one task of a sweep, in whatever process: ``trials`` (``(method, t_f, seed)``
    tuples) as one jitted batch (ideal fidelity, padded to
    ``batch_size`` so that every batch has one compiled shape) or one after the other.

    Args:
      config: the sweep's :class:`SweepConfig`.
      trials: the task's trials.
      observers: rendered MPC trials only, in the driver: ``(method, t_f, seed) →``
        a :class:`~ovs_jax.simulation.ReplanEvent` callback (e.g. a Rerun logger).

    Returns:
      One :class:`~ovs_jax.simulation.TrialRecord` per trial, in order.
    """
    trials = [tuple(t) for t in trials]
    if config.scenario == "moving":
        return _moving_task(config, trials)
    st = _setting(config)
    opts = config.options
    weights = _weights(st, config)
    if config.fidelity == "ideal":
        out = {}
        planned = "track" if config.mode == "track" else "mpc"
        groups = {}  # one jitted batch per controller and loop options
        for t in trials:
            controller = "ibvs" if t[0] == "ibvs" else planned
            groups.setdefault((controller, method_options(opts, t[0])), []).append(t)
        for (controller, group_options), group in groups.items():
            recs = _ideal_batch(st, config, group, weights, controller, group_options)
            out.update(zip(group, recs, strict=True))
        return [out[t] for t in trials]
    records = []
    for method, t_f, seed in trials:
        front_end = dict(
            options=method_options(opts, method),
            detector=config.detector,
            max_features=config.max_features,
        )
        args = (
            st.scenario,
            st.renderer,
            st.goal_features,
            st.landmarks,
            t_f,
            weights[method],
            seed,
        )
        if config.mode == "track":
            rec = run_tracking_trial(*args, fidelity=config.fidelity, method=method, **front_end)
        else:
            observer = None if observers is None else observers(method, t_f, seed)
            rec = run_rendered_trial(
                *args, method=method, observer=observer, errors=config.errors, **front_end
            )
        records.append(rec)
    return records


@functools.lru_cache(maxsize=1)
def _moving_front_end(detector: str, max_features):
    """The moving world's renderer and the platform's goal image (rendered fidelity),
    built once per process."""
    goal = platform_goal_image(MovingScenario(), detector=detector, max_features=max_features)
    return moving_renderer(), goal


def _moving_task(config: SweepConfig, trials) -> list[TrialRecord]:
    """The moving scenario's share of :func:`run_sweep_task`: ``trials`` (``(method,
    speed, seed)``) by speed and method, in ideal fidelity as one jitted batch
    (:func:`~ovs_jax.simulation.run_ideal_trials` of the
    :class:`~ovs_jax.simulation.moving.MovingScenario`: one compiled program for every
    speed and method), in rendered fidelity one trial at a time; their records carry
    the meeting errors."""
    weights = moving_weights(default_vehicle())
    opts, rendered = config.options, config.fidelity == "rendered"
    groups: dict = {}
    for t in trials:
        groups.setdefault((t[1], t[0]), []).append(t)
    out = {}
    for (speed, method), group in groups.items():
        scenario = config.moving_scenario(speed)
        seeds = [s for _, _, s in group]
        controller = "ibvs" if method == "ibvs" else "mpc"
        if rendered:
            renderer, goal = _moving_front_end(config.detector, config.max_features)
            runs = [
                run_rendered_moving_trial(
                    scenario,
                    weights[method],
                    seed,
                    method=controller,
                    options=opts,
                    renderer=renderer,
                    goal_image=goal,
                    errors=config.errors,
                    detector=config.detector,
                    max_features=config.max_features,
                )
                for seed in seeds
            ]
            trace = jax.tree_util.tree_map(lambda *a: np.stack(a), *runs)
        else:
            trace = run_ideal_trials(
                scenario,
                None,
                [scenario.meet_time] * len(seeds),
                [weights[method]] * len(seeds),
                seeds,
                errors=config.errors,
                controller=controller,
                options=opts,
            )
        records = records_from_ideal(
            trace,
            [method] * len(seeds),
            [scenario.meet_time] * len(seeds),
            seeds,
            scenario,
            opts,
            controller=controller,
            fidelity=config.fidelity,
            meet_tolerance=MOVING_MEET_TOLERANCE,
        )
        out.update(zip(group, records, strict=True))
    return [out[t] for t in trials]


def _weights(st: _Setting, config: SweepConfig) -> dict:
    """Each method's cost weights (OVS with the sweep's image weight, if it sets one),
    or IBVS gains (None: the defaults); a tuned file's replace them."""
    weights = dict(st.weights)
    if config.tuned is not None:
        weights.update(load_parameters(config.tuned))
    if config.image_weight is not None:
        weights["ovs"] = with_image_weight(weights["ovs"], config.image_weight)
    return weights


def _ideal_batch(st: _Setting, config: SweepConfig, trials, weights, controller, opts):
    """Ideal trials of one controller (``"mpc"``, ``"ibvs"`` or ``"track"``) and loop
    options ``opts`` as one jitted batch, padded to ``batch_size`` so that every batch
    has one compiled shape."""
    bs = max(config.batch_size or len(trials), len(trials))
    padded = trials + [trials[-1]] * (bs - len(trials))  # fixed shapes: one compile
    trace = run_ideal_trials(
        st.scenario,
        st.landmarks,
        [t for _, t, _ in padded],
        [weights[m] for m, _, _ in padded],
        [s for _, _, s in padded],
        errors=config.errors,
        controller=controller,
        options=opts,
        devices=config.devices,
        num_replans=opts.num_replans(max(config.final_times)),
    )
    return records_from_ideal(  # one record per real (unpadded) trial
        trace,
        [m for m, _, _ in trials],
        [t for _, t, _ in trials],
        [s for _, _, s in trials],
        st.scenario,
        opts,
        controller=controller,
    )


def run_sweep(
    config: SweepConfig,
    out_dir,
    *,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    recorder=None,
    on_trial: Callable[[dict], None] | None = None,
    execution: dict | None = None,
) -> list[dict]:
    """Run the sweep and write ``results.json``, ``table.md``, ``image_error.png``,
    ``trajectories.png`` (and ``tracks/``) into ``out_dir``.

    The trials run in this process or, with ``config.workers`` > 1 or
    ``config.cluster``, on worker processes or a Dask cluster
    (:mod:`ovs_jax.experiments.dispatch`); this process alone writes the files, each
    trial's row as soon as it is back (:class:`~ovs_jax.experiments.results.ResultStore`).
    A trial that raises is recorded with its traceback in ``results.json``'s
    ``"errors"`` and the sweep goes on (resuming runs it again).

    Args:
      config: :class:`SweepConfig`.
      out_dir: output folder (created).
      resume: keep the trials already in ``out_dir/results.json`` and run the rest.
      overwrite: replace an existing ``results.json`` (without ``resume``; without
        either, an existing file is an error).
      progress: print a progress bar on stderr.
      recorder: optional Rerun recorder (:class:`ovs_jax.experiments.recording.SweepRecorder`);
        the re-plans' camera views are recorded only when the trials run in this process.
      on_trial: called with each trial's result dict after it is written.
      execution: how the run is executed (recorded in ``results.json``'s
        ``"execution"``; default :meth:`SweepConfig.execution`).

    Returns:
      The list of trial dicts of ``results.json`` (sorted like :meth:`SweepConfig.trials`).

    The output folder is claimed first (:func:`~ovs_jax.experiments.folders.claim_result_folder`):
    a folder holding a result set is written into only with ``overwrite`` (which
    removes that set's files) or ``resume`` (the same kind of set, the same
    settings and planned trials). With ``config.scenario == "moving"`` the moving
    platform's trials run the same way (:meth:`SweepConfig.moving_scenario`; rows
    keyed by speed: :func:`~ovs_jax.experiments.results.moving_row`; its figure is
    ``paths.png``, and ``recorder`` a ``.rrd`` path or a recorder whose path is used:
    :func:`~ovs_jax.experiments.recording.write_moving_recording`).

    Raises:
      ValueError: ``out_dir`` is a file; it holds a result set without ``resume`` or
        ``overwrite``; its ``results.json`` is damaged or hand-edited, or of another
        kind or other settings.
      OSError: ``out_dir`` cannot be written.
      TrialsRaised: some trials raised (after every other trial ran and the files
        were written; its ``rows`` are the trials that ran, its ``errors`` the
        entries of ``results.json``'s ``"errors"``).
    """
    settings = sweep_settings(config)
    moving = config.scenario == "moving"
    kind = "moving-sweep" if moving else "sweep"
    claim = claim_result_folder(
        out_dir, kind, settings, resume=resume, overwrite=overwrite, check=load_results_file
    )
    out = claim.out
    execution = config.execution() if execution is None else dict(execution)
    fid, mode = config.fidelity, config.mode
    store = ResultStore(
        out / "results.json",
        config.trials(),
        fid,
        mode,
        settings,
        resume=claim.resumed,
        overwrite=False,
        kind=kind,
        execution=execution,
    )
    axis = axis_of(kind)
    if not moving:
        _scene(_scene_path(config), config.allow_paths)  # a bad scene fails first (loaded once)
    todo = store.todo()
    (out / "tracks").mkdir(parents=True, exist_ok=True)
    bar = SweepProgress(len(todo), progress)
    if progress and len(todo) < len(config.trials()):
        bar.note(f"resuming: {len(config.trials()) - len(todo)} trials already done")
    if store.errors:
        bar.note(f"running again {len(store.errors)} trials that raised before")
    rerun_path = None
    if moving:  # the moving sweep's recording is written from its tracks at the end
        rerun_path = getattr(recorder, "path", recorder)
        if recorder is not None and hasattr(recorder, "close"):
            recorder.close()
        recorder, st = None, None
    else:
        bar.note("rendering the goal view and its landmarks (compiles the renderer) ...")
        st = _setting(config)
    remote = config.workers > 1 or config.cluster is not None
    if recorder is not None and remote and fid == "rendered":
        bar.note("recording without camera views: those are logged only with one worker")

    def finish(rec: TrialRecord):
        row = moving_row(rec) if moving else {**rec.metrics(), "mode": mode}
        value = row[axis]
        save_track(out / "tracks" / track_file_name(rec.method, value, rec.seed, axis), rec)
        store.add(row)
        if recorder is not None:
            recorder.log_trial(rec, st.scenario, st.landmarks, st.goal_view.bgr, scene=st.scene)
        if on_trial is not None:
            on_trial(row)
        bar.update(1, f"{rec.method} {axis}={value:g} seed {rec.seed}", failed=rec.failed)

    batched = fid == "ideal"
    if batched and moving:  # one batch per speed and method (one compiled shape)
        groups: dict = {}
        for tr in todo:
            groups.setdefault((tr[1], tr[0]), []).append(tr)
        tasks = [tuple(g) for g in groups.values()]
        what = "the moving target's ideal closed loop"
    elif batched:
        n_dev = jax.device_count() if config.devices == "all" else int(config.devices)
        bs = config.batch_size or min(len(todo), IDEAL_CHUNK * n_dev)
        config = dataclasses.replace(config, batch_size=max(bs, 1))
        tasks = [tuple(todo[lo : lo + bs]) for lo in range(0, len(todo), max(bs, 1))]
        what = f"the ideal closed loop for batches of {bs} trials"
    else:
        tasks = [(tr,) for tr in todo]
        what = "the planner and the front end (during the first trial)"
    if tasks:
        where = (
            f"on the Dask cluster {config.cluster!r}"
            if config.cluster is not None
            else f"in each of {config.workers} worker processes"
            if config.workers > 1
            else "once"
        )
        bar.note(f"compiling {what} {where} (minutes on a busy machine) ...")
    observers = None if recorder is None or remote else recorder.observer
    fn = functools.partial(run_sweep_task, config, observers=observers)
    outcomes = run_tasks(
        fn, tasks, workers=config.workers, cluster=config.cluster, setup=prepare_worker
    )
    try:
        for outcome in outcomes:
            if outcome.ok:
                for rec in outcome.value:
                    finish(rec)
                continue
            for method, value, seed in outcome.task:
                store.add_error(method, value, seed, outcome.error)
                bar.update(1, f"{method} {axis}={value:g} seed {seed}: ERROR", error=True)
            first_line = outcome.error.strip().splitlines()[-1]
            bar.note(f"\na task of {len(outcome.task)} trials raised: {first_line}")
    finally:
        close = getattr(outcomes, "close", None)
        if close is not None:
            close()
    rows = store.rows()
    store.finish()
    if rows:
        write_table(out / "table.md", rows, config)
        if moving:
            paths = moving_paths(out, config)
            write_moving_paths(out / "paths.png", paths, config)
            if rerun_path is not None:
                write_moving_recording(rerun_path, paths, config, config.options.control_period)
        else:
            write_figures(out, rows, st.scenario, st.landmarks)
    if store.errors:
        raise TrialsRaised(rows, list(store.errors.values()), store.path)
    return rows
