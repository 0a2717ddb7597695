"""The speed sweep of the paper's Tables I–II (an edge module: file I/O, progress).

:func:`run_sweep` runs OVS and PBVS closed-loop trials over final times and seeds
(:mod:`ovs_jax.simulation`), writes ``results.json`` after every finished trial
(or batch of ideal trials) so an interrupted sweep keeps its work and
``resume=True`` continues it, keeps each trial's tracks in ``tracks/*.npz`` and
at the end writes ``table.md``, ``image_error.png`` and ``trajectories.png``.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np

from ..geometry.rotations import yaw_rotation
from ..perception.features import DETECTORS, check_max_features, describe_image
from ..perception.landmarks import goal_landmarks
from ..simulation.ideal import records_from_ideal, run_ideal_trials
from ..simulation.rendered import run_rendered_trial
from ..simulation.tracking import run_tracking_trial
from ..simulation.types import MPCOptions, Scenario, TrialRecord
from ..world.render import Renderer
from ..world.scene import load_scene
from .figures import write_figures, write_table
from .results import (
    load_results,
    ordered_rows,
    save_track,
    track_file_name,
    trial_key,
    write_json_atomic,
)

__all__ = [
    "FIDELITIES",
    "IDEAL_CHUNK",
    "METHODS",
    "MODES",
    "PAPER_FINAL_TIMES",
    "TRACK_FINAL_TIMES",
    "SweepConfig",
    "run_sweep",
]

PAPER_FINAL_TIMES = (4.0, 3.8, 3.6, 3.4, 3.2, 3.0, 2.8)
"""The seven t_f of the paper's Tables I–II [s]."""
TRACK_FINAL_TIMES = (6.0, 5.0, 4.0, 3.5)
"""The four t_f of the paper's Table III (§IV, plan once and track) [s]."""
METHODS = ("ovs", "pbvs")
FIDELITIES = ("rendered", "ideal")
MODES = ("mpc", "track")


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """What :func:`run_sweep` runs.

    Attributes:
      fidelity: ``"rendered"`` (images, OpenCV, RANSAC) or ``"ideal"`` (jitted,
        ground-truth landmark projections).
      mode: ``"mpc"`` (re-plan at 10 Hz, paper §III) or ``"track"`` (plan once,
        track with a velocity controller with position feedback, paper §IV).
      final_times: t_f values [s]; ``s_nom = |Δp| / t_f``.
      methods: subset of ``("ovs", "pbvs")``.
      seeds: number of force-noise seeds per (method, t_f) (seeds 0..n-1).
      scene: scene JSON path (None: the default scene).
      detector, max_features: feature front end (rendered fidelity).
      options: :class:`~ovs_jax.MPCOptions`.
      devices: ideal fidelity: 1, a count or ``"all"`` (shard trials over devices).
      batch_size: ideal fidelity: trials per jitted call (None: :data:`IDEAL_CHUNK`
        per device); results are written after each call.
      num_landmarks: goal-image landmarks (ground-truth error; ideal features).
      allow_paths: folders the scene's ``"file"`` textures may also come from
        (:func:`ovs_jax.load_scene`).
    """

    fidelity: str = "rendered"
    mode: str = "mpc"
    final_times: tuple[float, ...] = PAPER_FINAL_TIMES
    methods: tuple[str, ...] = METHODS
    seeds: int = 1
    scene: str | None = None
    detector: str = "sift"
    max_features: int | None = 1000
    options: MPCOptions = dataclasses.field(default_factory=MPCOptions)
    devices: int | str = 1
    batch_size: int | None = None
    num_landmarks: int = 100
    allow_paths: tuple[str, ...] = ()

    def __post_init__(self):
        if self.fidelity not in FIDELITIES:
            raise ValueError(f"fidelity must be one of {FIDELITIES}, got {self.fidelity!r}")
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        bad = [m for m in self.methods if m not in METHODS]
        if bad or not self.methods:
            raise ValueError(f"methods must be a non-empty subset of {METHODS}, got {self.methods}")
        tfs = tuple(float(t) for t in self.final_times)
        if not tfs or not all(math.isfinite(t) and t > 0 for t in tfs):
            raise ValueError(f"final_times must be finite and > 0, got {self.final_times}")
        object.__setattr__(self, "final_times", tfs)
        object.__setattr__(self, "methods", tuple(self.methods))
        if int(self.seeds) < 1:
            raise ValueError(f"seeds must be >= 1, got {self.seeds}")
        if self.batch_size is not None and int(self.batch_size) < 1:
            raise ValueError(f"batch_size must be >= 1 or None, got {self.batch_size}")
        if self.detector not in DETECTORS:
            raise ValueError(f"detector must be one of {DETECTORS}, got {self.detector!r}")
        check_max_features(self.max_features)
        if self.devices != "all" and (
            isinstance(self.devices, bool)
            or not isinstance(self.devices, int)
            or not 1 <= self.devices <= jax.device_count()
        ):
            raise ValueError(
                f"devices must be 'all' or a count in 1..{jax.device_count()} (the JAX "
                f"devices here), got {self.devices!r}"
            )
        if int(self.num_landmarks) < 1:
            raise ValueError(f"num_landmarks must be >= 1, got {self.num_landmarks}")
        object.__setattr__(self, "allow_paths", tuple(str(p) for p in self.allow_paths))

    def trials(self) -> list[tuple[str, float, int]]:
        """All (method, t_f, seed) of the sweep, in run order."""
        return [
            (m, t, s) for t in self.final_times for m in self.methods for s in range(self.seeds)
        ]


IDEAL_CHUNK = 32
"""Ideal fidelity without ``batch_size``: trials per jitted call and device (results are
written after each call). The trials run in order of final time, so a chunk holds
trials of one or two final times and its loop stops soon after its last trial does."""


class _Progress:
    """A one-line progress bar on stderr (no dependency)."""

    def __init__(self, total: int, enabled: bool):
        self.total, self.done, self.enabled, self.start = total, 0, enabled, time.time()

    def note(self, text: str) -> None:
        """A line of its own (e.g. "compiling ..."), when enabled."""
        if self.enabled:
            sys.stderr.write(text + "\n")
            sys.stderr.flush()

    def update(self, n: int, label: str) -> None:
        self.done += n
        if not self.enabled:
            return
        width = 28
        fill = int(width * self.done / max(self.total, 1))
        elapsed = time.time() - self.start
        sys.stderr.write(
            f"\r[{'#' * fill}{'-' * (width - fill)}] {self.done}/{self.total} "
            f"{label:<34} {elapsed:6.0f} s"
        )
        if self.done >= self.total:
            sys.stderr.write("\n")
        sys.stderr.flush()


def run_sweep(
    config: SweepConfig,
    out_dir,
    *,
    resume: bool = False,
    progress: bool = True,
    recorder=None,
    on_trial: Callable[[dict], None] | None = None,
) -> list[dict]:
    """Run the sweep and write ``results.json``, ``table.md``, ``image_error.png``,
    ``trajectories.png`` (and ``tracks/``) into ``out_dir``.

    Args:
      config: :class:`SweepConfig`.
      out_dir: output folder (created).
      resume: keep the trials already in ``out_dir/results.json`` and run the rest;
        without it an existing ``results.json`` is replaced.
      progress: print a progress bar on stderr.
      recorder: optional Rerun recorder (:class:`ovs_jax.experiments.recording.SweepRecorder`).
      on_trial: called with each trial's result dict after it is written.

    Returns:
      The list of trial dicts of ``results.json`` (sorted like :meth:`SweepConfig.trials`).
    """
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"the output folder {out} is a file")
    results_path = out / "results.json"
    done: dict[tuple, dict] = {}
    if resume and results_path.exists():
        done.update(load_results(results_path))  # a damaged file raises, changing nothing
    fid, mode = config.fidelity, config.mode
    todo = [tr for tr in config.trials() if trial_key(*tr, fid, mode) not in done]
    scenario = Scenario.default()
    scene = load_scene(config.scene, allow_paths=config.allow_paths)
    (out / "tracks").mkdir(parents=True, exist_ok=True)
    bar = _Progress(len(todo), progress)
    bar.note("rendering the goal view and its landmarks (compiles the renderer) ...")
    renderer = Renderer(scene, scenario.camera)
    goal_rotation = np.asarray(yaw_rotation(float(scenario.goal.yaw)))
    goal_view = renderer(np.asarray(scenario.goal.position), goal_rotation)
    landmarks = goal_landmarks(
        goal_view.bgr,
        goal_view.depth,
        scenario.camera,
        scenario.goal,
        max_landmarks=config.num_landmarks,
    )
    ovs_weights = scenario.vehicle.default_weights()
    weights = {"ovs": ovs_weights, "pbvs": dataclasses.replace(ovs_weights, image=0.0)}
    if progress and len(todo) < len(config.trials()):
        sys.stderr.write(f"resuming: {len(config.trials()) - len(todo)} trials already done\n")

    def finish(rec: TrialRecord):
        row = {**rec.metrics(), "mode": mode}
        save_track(out / "tracks" / track_file_name(rec.method, rec.t_f, rec.seed), rec)
        done[trial_key(rec.method, rec.t_f, rec.seed, fid, mode)] = row
        write_json_atomic(results_path, {"trials": ordered_rows(config.trials(), done, fid, mode)})
        if recorder is not None:
            recorder.log_trial(rec, scenario, landmarks, goal_view.bgr, scene=scene)
        if on_trial is not None:
            on_trial(row)

    if fid == "ideal" and mode == "mpc":
        opts = config.options
        num_replans = opts.num_replans(max(config.final_times))
        n_dev = jax.device_count() if config.devices == "all" else int(config.devices)
        bs = config.batch_size or min(len(todo), IDEAL_CHUNK * n_dev)
        if todo:
            bar.note(
                f"compiling the ideal closed loop for batches of {bs} trials (once; "
                "minutes on a busy machine) ..."
            )
        for lo in range(0, len(todo), max(bs, 1)):
            chunk = todo[lo : lo + bs]
            padded = chunk + [chunk[-1]] * (bs - len(chunk))  # fixed shapes: one compile
            trace = run_ideal_trials(
                scenario,
                landmarks,
                [t for _, t, _ in padded],
                [weights[m] for m, _, _ in padded],
                [s for _, _, s in padded],
                options=opts,
                devices=config.devices,
                num_replans=num_replans,
            )
            recs = records_from_ideal(  # one record per real (unpadded) trial
                trace,
                [m for m, _, _ in chunk],
                [t for _, t, _ in chunk],
                [s for _, _, s in chunk],
                scenario,
                opts,
            )
            for rec in recs:
                finish(rec)
            bar.update(len(chunk), f"ideal batch of {len(chunk)}")
    else:
        goal_features = describe_image(
            goal_view.bgr, detector=config.detector, max_features=config.max_features
        )
        front_end = dict(
            options=config.options, detector=config.detector, max_features=config.max_features
        )
        if todo:
            bar.note("compiling the planner and the front end (during the first trial) ...")
        for method, t_f, seed in todo:
            args = (scenario, renderer, goal_features, landmarks, t_f, weights[method], seed)
            if mode == "track":
                rec = run_tracking_trial(*args, fidelity=fid, method=method, **front_end)
            else:
                observer = None if recorder is None else recorder.observer(method, t_f, seed)
                rec = run_rendered_trial(*args, method=method, observer=observer, **front_end)
            finish(rec)
            bar.update(1, f"{method} t_f={t_f:g} seed {seed}")
    rows = ordered_rows(config.trials(), done, fid, mode)
    write_json_atomic(results_path, {"trials": rows})
    write_table(out / "table.md", rows, config)
    write_figures(out, rows, scenario, landmarks)
    return rows
