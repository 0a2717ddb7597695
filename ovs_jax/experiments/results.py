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


def _replace_atomically(path: Path, write) -> None:
    """``write(file)`` into a temporary file beside ``path``, then rename it over
    ``path``: a reader (or an interrupt) never sees a half-written file."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        write(fh)
    os.replace(tmp, path)


def write_json_atomic(path: Path, obj) -> None:
    """Write ``obj`` as JSON to a temporary file, then rename it over ``path``: a
    reader (or a crash) never sees a half-written file."""
    text = json.dumps(obj, indent=1, allow_nan=False).encode()
    _replace_atomically(path, lambda fh: fh.write(text))


def save_track(path: Path, rec) -> None:
    """A :class:`~ovs_jax.simulation.TrialRecord`'s per-re-plan and flown tracks as ``.npz``
    (written to a temporary file, then renamed: an interrupt never leaves half a file)."""
    tracks = dict(
        replan_times=rec.replan_times,
        pixel_error=rec.pixel_error,
        gt_pixel_error=rec.gt_pixel_error,
        num_inliers=rec.num_inliers,
        num_visible=rec.num_visible,
        times=rec.times,
        positions=rec.positions,
    )
    _replace_atomically(path, lambda fh: np.savez_compressed(fh, **tracks))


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
    """The trials of a ``results.json`` keyed by :func:`trial_key`.

    Raises:
      ValueError: the file is not valid JSON (e.g. truncated), not an object with a
        ``"trials"`` list, or a trial lacks a documented field or has one of the
        wrong type; the message names the file (which is left as it is).
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise ValueError(f"{path}: not a readable results file ({exc})") from exc
    if not isinstance(data, dict) or not isinstance(data.get("trials"), list):
        raise ValueError(f'{path}: not a results file (expected {{"trials": [...]}})')
    done = {}
    for i, t in enumerate(data["trials"]):
        missing = [f for f in RESULT_FIELDS if not isinstance(t, dict) or f not in t]
        if missing:
            raise ValueError(f"{path}: trial {i} is incomplete: missing {missing}")
        try:
            key = trial_key(t["method"], t["t_f"], t["seed"], t["fidelity"], t.get("mode", "mpc"))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{path}: trial {i} has a field of the wrong type ({exc})") from exc
        if key in done:
            raise ValueError(f"{path}: trial {i} repeats {key[:3]}")
        done[key] = t
    return done
