"""Sweep results on disk: ``results.json`` (one row per trial, written atomically) and
``tracks/*.npz`` (each trial's tracks, for the figures)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

__all__ = [
    "RESULT_FIELDS",
    "load_results",
    "load_track",
    "ordered_rows",
    "save_track",
    "track_file_name",
    "trial_key",
    "write_json_atomic",
]

RESULT_FIELDS = (
    "method",
    "t_f",
    "s_nom",
    "seed",
    "fidelity",
    "failed",
    "failure_time",
    "avg_pixel_error",
    "max_pixel_error",
    "avg_gt_pixel_error",
    "max_gt_pixel_error",
    "rms_thrust",
    "rms_torque",
    "final_position_error",
)
"""The documented per-trial fields of ``results.json`` (extra fields may follow)."""


def trial_key(method, t_f, seed, fidelity, mode) -> tuple:
    """The identity of a trial in ``results.json`` (t_f rounded to 1e-6 s)."""
    return (method, round(float(t_f), 6), int(seed), fidelity, mode)


def track_file_name(method, t_f, seed) -> str:
    """The ``tracks/`` file name of a trial."""
    return f"{method}_tf{float(t_f):.3f}_seed{int(seed)}.npz"


def write_json_atomic(path: Path, obj) -> None:
    """Write ``obj`` as JSON to a temporary file, then rename it over ``path``: a
    reader (or a crash) never sees a half-written file."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1, allow_nan=False))
    os.replace(tmp, path)


def save_track(path: Path, rec) -> None:
    """A :class:`~ovs_jax.simulation.TrialRecord`'s per-re-plan and flown tracks as ``.npz``."""
    np.savez_compressed(
        path,
        replan_times=rec.replan_times,
        pixel_error=rec.pixel_error,
        gt_pixel_error=rec.gt_pixel_error,
        num_inliers=rec.num_inliers,
        num_visible=rec.num_visible,
        times=rec.times,
        positions=rec.positions,
    )


def ordered_rows(trials, done: dict, fid: str, mode: str) -> list[dict]:
    """The finished trials (``done``: key → row) in the run order of ``trials``
    (``(method, t_f, seed)`` tuples), then any others kept from a resumed file."""
    keys = [trial_key(*tr, fid, mode) for tr in trials]
    rows = [done[k] for k in keys if k in done]
    own = set(keys)
    rows += [v for k, v in done.items() if k not in own]
    return rows


def load_track(out_dir, method: str, t_f: float, seed: int) -> dict | None:
    """A trial's saved tracks (``tracks/*.npz``) as a dict of arrays, or None."""
    path = Path(out_dir) / "tracks" / track_file_name(method, t_f, seed)
    if not path.exists():
        return None
    with np.load(path) as data:
        return {k: data[k] for k in data.files}


def load_results(path) -> dict[tuple, dict]:
    """The trials of a ``results.json`` keyed by :func:`trial_key`."""
    done = {}
    for t in json.loads(Path(path).read_text())["trials"]:
        done[trial_key(t["method"], t["t_f"], t["seed"], t["fidelity"], t.get("mode", "mpc"))] = t
    return done
