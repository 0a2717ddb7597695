"""Sweep results on disk: ``results.json`` (one row per trial, written atomically by
one writer, :class:`ResultStore`) and ``tracks/*.npz`` (each trial's tracks, for the
figures).

``results.json`` holds ``{"format", "settings", "provenance", "trials", "errors",
"checksum"}``: the sweep's settings (what a resumed sweep must share), the package
version and git commit that wrote it (:mod:`.provenance`), one row per finished trial,
one entry per trial that raised (with its traceback; a resumed sweep runs it again),
and a SHA-256 checksum of the rest, so that a truncated, damaged or hand-edited file
is refused rather than resumed and overwritten.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path

import numpy as np

from .folders import kind_of, settings_difference
from .provenance import provenance

__all__ = [
    "RESULTS_FORMAT",
    "RESULT_FIELDS",
    "ResultStore",
    "ResultsFile",
    "TrialsRaised",
    "load_results",
    "load_results_file",
    "results_document",
    "load_track",
    "MOVING_FIELDS",
    "axis_of",
    "moving_row",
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
    "final_position_error",
)
"""The per-trial fields of ``results.json`` every vehicle writes. The vehicle's
control-effort figures follow (its ``effort_metrics``: the quadrotor's ``rms_thrust``
and ``rms_torque``, the car's ``rms_speed`` and ``rms_steering``), then extra fields."""


MOVING_FIELDS = (
    "method",
    "speed",
    "yaw_rate",
    "seed",
    "failed",
    "failure_time",
    "min_features",
    "refused_replans",
    "position",
    "velocity",
    "follow_position",
    "time_to_meet",
)
"""The per-trial fields of a moving-target sweep's ``results.json`` (the platform's
speed in place of t_f: :func:`axis_of`), then the vehicle's effort figures."""

RESULTS_FORMAT = "ovs_jax.sweep-results/1"
"""The ``"format"`` of the ``results.json`` files this version writes and resumes."""

ERROR_FIELDS = ("method", "t_f", "seed", "fidelity", "mode", "error")
"""The fields of an error entry (a moving sweep's: ``"speed"`` in place of ``"t_f"``)."""

_AXES = {"sweep": "t_f", "moving-sweep": "speed"}
_TRACK_TAGS = {"t_f": "tf", "speed": "v"}


def axis_of(kind: str) -> str:
    """The row field that, with method and seed, names a trial of a result set of
    ``kind``: ``"t_f"`` (the final time; a sweep's, a study's) or ``"speed"`` (the
    platform's speed; a moving-target sweep's)."""
    return _AXES.get(kind, "t_f")


def trial_key(method, value, seed, fidelity, mode) -> tuple:
    """The identity of a trial in ``results.json``: method, its sweep's axis value
    (t_f [s] or the platform's speed [m/s]: :func:`axis_of`, rounded to 1e-6), seed,
    fidelity and mode."""
    return (method, round(float(value), 6), int(seed), fidelity, mode)


def track_file_name(method, value, seed, axis: str = "t_f") -> str:
    """The ``tracks/`` file name of a trial (``ovs_tf3.000_seed0.npz``,
    ``ovs_v2.000_seed0.npz`` for a moving sweep's)."""
    return f"{method}_{_TRACK_TAGS[axis]}{float(value):.3f}_seed{int(seed)}.npz"


def moving_row(rec) -> dict:
    """A moving-target trial's ``results.json`` row (:data:`MOVING_FIELDS`) from its
    :class:`~ovs_jax.simulation.TrialRecord` (whose ``extra`` holds the platform's
    speed and yaw rate and the meeting errors): method, speed, yaw rate, seed,
    failure, the fewest features counted, the re-plans not flown, the meeting errors
    and the effort."""
    counts = np.asarray(rec.num_inliers)
    extra = dict(rec.extra)
    return {
        "method": rec.method,
        "speed": extra.pop("speed"),
        "yaw_rate": extra.pop("yaw_rate"),
        "seed": int(rec.seed),
        "failed": bool(rec.failed),
        "failure_time": rec.failure_time,
        "min_features": int(counts.min()) if counts.size else 0,
        "refused_replans": int(rec.replan_failures),
        **extra,
        **rec.effort,
    }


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
    (with each flown re-plan's solver status and whether it was flown, where the record
    has them; written to a temporary file, then renamed: an interrupt never leaves half a file)."""
    tracks = dict(
        replan_times=rec.replan_times,
        pixel_error=rec.pixel_error,
        gt_pixel_error=rec.gt_pixel_error,
        num_inliers=rec.num_inliers,
        num_visible=rec.num_visible,
        times=rec.times,
        positions=rec.positions,
    )
    if rec.replan_status is not None:
        tracks.update(replan_status=rec.replan_status, replan_ok=rec.replan_ok)
    _replace_atomically(path, lambda fh: np.savez_compressed(fh, **tracks))


def ordered_rows(trials, done: dict, fid: str, mode: str) -> list[dict]:
    """The finished trials (``done``: key → row) in the run order of ``trials``
    (``(method, t_f, seed)`` tuples), then any others kept from a resumed file."""
    keys = [trial_key(*tr, fid, mode) for tr in trials]
    rows = [done[k] for k in keys if k in done]
    own = set(keys)
    rows += [v for k, v in done.items() if k not in own]
    return rows


def load_track(out_dir, method: str, value: float, seed: int, axis: str = "t_f") -> dict | None:
    """A trial's saved tracks (``tracks/*.npz``) as a dict of arrays, or None."""
    path = Path(out_dir) / "tracks" / track_file_name(method, value, seed, axis)
    if not path.exists():
        return None
    with np.load(path) as data:
        return {k: data[k] for k in data.files}


def _checksum(body: dict) -> str:
    fields = (
        "format",
        "kind",
        "complete",
        "settings",
        "execution",
        "provenance",
        "trials",
        "errors",
    )
    canonical = json.dumps(
        {k: body[k] for k in fields if k in body},
        sort_keys=True,
        allow_nan=False,
        separators=(",", ":"),
    )
    return "sha256:" + hashlib.sha256(canonical.encode()).hexdigest()


def results_document(
    trials,
    errors=(),
    settings=None,
    *,
    kind: str = "sweep",
    complete: bool = True,
    execution: dict | None = None,
) -> dict:
    """The JSON object of a ``results.json``: ``trials`` (rows), ``errors`` (entries
    with :data:`ERROR_FIELDS`), ``settings`` (a JSON-able dict), the result set's
    ``kind`` (:data:`~ovs_jax.experiments.folders.KINDS`), whether its run has
    finished (``complete``; False while it is written trial by trial), how it was
    executed (``execution``: workers, devices, ...; not compared on resume), the
    :func:`~ovs_jax.experiments.provenance.provenance` of this process and their
    checksum."""
    body = {
        "format": RESULTS_FORMAT,
        "kind": kind,
        "complete": bool(complete),
        "settings": {} if settings is None else settings,
        **({} if execution is None else {"execution": execution}),
        "provenance": provenance(),
        "trials": list(trials),
        "errors": list(errors),
    }
    body["checksum"] = _checksum(body)
    return body


@dataclasses.dataclass(frozen=True)
class ResultsFile:
    """A loaded ``results.json``: ``settings``, ``done`` (trial key → row),
    ``errors`` (trial key → error entry), its ``kind`` and whether its run finished
    (``complete``; files written before these were recorded: their kind from the
    settings, complete)."""

    settings: dict
    done: dict
    errors: dict
    kind: str = "sweep"
    complete: bool = True


def load_results_file(path) -> ResultsFile:
    """A ``results.json`` read and checked.

    Raises:
      ValueError: the file is not valid JSON (e.g. truncated), not an object with a
        ``"trials"`` list, not of :data:`RESULTS_FORMAT`, its checksum does not match
        (edited or damaged since it was written), or a trial lacks a documented field,
        has one of the wrong type or repeats another; the message names the file
        (which is left as it is).
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise ValueError(f"{path}: not a readable results file ({exc})") from exc
    if not isinstance(data, dict) or not isinstance(data.get("trials"), list):
        raise ValueError(f'{path}: not a results file (expected {{"trials": [...]}})')
    if data.get("format") != RESULTS_FORMAT:
        raise ValueError(
            f"{path}: not a results file of this version (format {data.get('format')!r}, "
            f"expected {RESULTS_FORMAT!r}); move it away to start the sweep over"
        )
    errors_list, settings = data.get("errors"), data.get("settings")
    if not isinstance(errors_list, list) or not isinstance(settings, dict):
        raise ValueError(f'{path}: not a results file ("errors" and "settings" missing)')
    try:
        intact = data.get("checksum") == _checksum(data)
    except (TypeError, ValueError):  # e.g. a NaN edited in
        intact = False
    if not intact:
        raise ValueError(
            f"{path}: changed since the sweep wrote it (its checksum does not match): a "
            "hand-edited or damaged results file is not resumed or overwritten; restore "
            "it, or move it away to start the sweep over"
        )
    kind = kind_of(data)
    axis = axis_of(kind)
    moving = axis == "speed"
    # a moving sweep's rows name the platform's speed; its fidelity is the set's
    fields = MOVING_FIELDS if moving else RESULT_FIELDS
    error_fields = tuple(axis if f == "t_f" else f for f in ERROR_FIELDS)
    shared = {"fidelity": settings.get("fidelity"), "mode": "mpc"} if moving else {}
    done = {}
    for i, t in enumerate(data["trials"]):
        missing = [f for f in fields if not isinstance(t, dict) or f not in t]
        if missing:
            raise ValueError(f"{path}: trial {i} is incomplete: missing {missing}")
        key = _key_of({**shared, **t}, axis, path, f"trial {i}")
        if key in done:
            raise ValueError(f"{path}: trial {i} repeats {key[:3]}")
        done[key] = t
    errors = {}
    for i, t in enumerate(errors_list):
        missing = [f for f in error_fields if not isinstance(t, dict) or f not in t]
        if missing:
            raise ValueError(f"{path}: error entry {i} is incomplete: missing {missing}")
        key = _key_of(t, axis, path, f"error entry {i}")
        if key in done or key in errors:
            raise ValueError(f"{path}: error entry {i} repeats {key[:3]}")
        errors[key] = t
    return ResultsFile(settings, done, errors, kind, bool(data.get("complete", True)))


def _key_of(entry: dict, axis: str, path: Path, what: str) -> tuple:
    try:
        return trial_key(
            entry["method"], entry[axis], entry["seed"], entry["fidelity"], entry["mode"]
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{path}: {what} has a field of the wrong type ({exc})") from exc


def load_results(path) -> dict[tuple, dict]:
    """The finished trials of a ``results.json`` keyed by :func:`trial_key`
    (:func:`load_results_file`, which raises ``ValueError`` on a damaged file)."""
    return load_results_file(path).done


class TrialsRaised(RuntimeError):
    """Trials of a run raised (each recorded with its traceback in ``results.json``'s
    ``"errors"``; ``--resume`` runs them again). Raised after the run has written its
    files: ``rows`` are the trials that ran, ``errors`` the error entries
    (:data:`ERROR_FIELDS`), :meth:`lines` each error's last line."""

    def __init__(self, rows, errors, path=None):
        self.rows, self.errors, self.path = list(rows), list(errors), path
        where = f' (tracebacks in {path}, "errors")' if path is not None else ""
        super().__init__(
            f"{len(self.errors)} trial(s) raised{where}; --resume runs them again: "
            + "; ".join(self.lines()[:3])
        )

    def lines(self) -> list[str]:
        """``"method t_f=... seed N: <the exception's line>"`` (a moving sweep's:
        ``speed=...``) per error."""
        out = []
        for e in self.errors:
            text = str(e.get("error", "")).strip().splitlines()
            last = text[-1] if text else "error"
            axis = "speed" if "speed" in e else "t_f"
            out.append(f"{e.get('method')} {axis}={e.get(axis)} seed {e.get('seed')}: {last}")
        return out


class ResultStore:
    """The ``results.json`` of one sweep, written by one writer (the sweep's driver):
    after every finished trial the whole file is written to a temporary name and
    renamed over the old one, so a kill at any instant leaves either the file before
    or the file after that trial, never a mix, a loss or a duplicate.

    Args:
      path: the ``results.json``.
      trials: the sweep's ``(method, value, seed)`` in run order (value: t_f, or a
        moving sweep's platform speed: :func:`axis_of` of ``kind``).
      fidelity: the sweep's fidelity (part of each trial's key).
      mode: the sweep's mode (part of each trial's key).
      settings: a JSON-able dict of what the trials' results depend on besides
        ``(method, t_f, seed)``; a resumed file must hold the same.
      resume: keep the file's finished trials (its errors are run again).
      overwrite: replace an existing file (without ``resume``).
      kind: the result set's kind (recorded; a resumed file must be of it).
      execution: how the run is executed (recorded, not compared).

    Raises:
      ValueError: the file exists and neither ``resume`` nor ``overwrite`` is set; it
        is damaged (:func:`load_results_file`); or its settings differ (named).
    """

    def __init__(
        self,
        path,
        trials,
        fidelity,
        mode,
        settings,
        *,
        resume,
        overwrite,
        kind="sweep",
        execution=None,
    ):
        self.path = Path(path)
        self.kind, self.axis = kind, axis_of(kind)
        self.execution = None if execution is None else json.loads(json.dumps(execution))
        self.complete = False
        self.trials, self.fidelity, self.mode = list(trials), fidelity, mode
        self.settings = json.loads(json.dumps(settings, allow_nan=False))
        self.done: dict = {}
        self.errors: dict = {}
        if self.path.exists():
            if resume:
                old = load_results_file(self.path)
                if old.kind != kind:
                    raise ValueError(
                        f"{self.path}: holds a {old.kind} result set, not a {kind}: resume "
                        "continues only the same experiment"
                    )
                differ = settings_difference(old.settings, self.settings)
                if differ:
                    raise ValueError(
                        f"{self.path}: written by a sweep with other settings ({differ}); "
                        "resume it with the same settings or use another output folder"
                    )
                self.done.update(old.done)
                self.errors.update(old.errors)
            elif not overwrite:
                raise ValueError(
                    f"{self.path} exists: resume that sweep (--resume) or replace it "
                    "(--overwrite), or choose another output folder"
                )

    def key(self, method, t_f, seed) -> tuple:
        """A trial's :func:`trial_key` in this sweep."""
        return trial_key(method, t_f, seed, self.fidelity, self.mode)

    def todo(self) -> list[tuple]:
        """The sweep's trials not finished yet (those that raised included)."""
        return [tr for tr in self.trials if self.key(*tr) not in self.done]

    def add(self, row: dict) -> None:
        """Record a finished trial's row and write the file."""
        key = self.key(row["method"], row[self.axis], row["seed"])
        self.done[key] = row
        self.errors.pop(key, None)
        self.save()

    def add_error(self, method, value, seed, error: str) -> None:
        """Record that a trial raised (``error``: its traceback) and write the file."""
        key = self.key(method, value, seed)
        self.errors[key] = {
            "method": method,
            self.axis: float(value),
            "seed": int(seed),
            "fidelity": self.fidelity,
            "mode": self.mode,
            "error": error,
        }
        self.save()

    def rows(self) -> list[dict]:
        """The finished trials' rows in run order (:func:`ordered_rows`)."""
        return ordered_rows(self.trials, self.done, self.fidelity, self.mode)

    def save(self) -> None:
        """Write the file (whole, atomically)."""
        keys = [self.key(*tr) for tr in self.trials]
        own = set(keys)
        errors = [self.errors[k] for k in keys if k in self.errors]
        errors += [v for k, v in self.errors.items() if k not in own]
        doc = results_document(
            self.rows(),
            errors,
            self.settings,
            kind=self.kind,
            complete=self.complete,
            execution=self.execution,
        )
        write_json_atomic(self.path, doc)

    def finish(self) -> None:
        """Mark the set complete (its run has ended) and write the file."""
        self.complete = True
        self.save()
