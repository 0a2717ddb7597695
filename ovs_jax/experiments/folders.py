"""Result folders: what a folder holds, and who may write into it (an edge module).

Every command that writes results (``ovs sweep``, ``ovs study``, ``ovs tune
--closed-loop``, ``ovs regenerate``) claims its output folder *before its first
trial*, through :func:`claim_result_folder`:

- the folder must be creatable and writable (checked by creating and removing a
  probe file), and not a file;
- a folder that holds a result set (its ``results.json`` or ``parameters.json``) is
  identified by its **kind** (``"sweep"``, ``"moving-sweep"``, ``"study"``,
  ``"tuning"``) and its **settings** (everything its results depend on, the planned
  trials included). Without ``overwrite`` or ``resume`` it is never written into;
  ``resume`` continues only a result set of the same kind and settings (the
  differing settings are named); ``overwrite`` replaces it, removing the files the
  earlier set wrote (:data:`ARTEFACTS`), so that no figure or track of another run is
  left beside the new one.

A result file that is being written says so (``"complete": false``) until its run has
finished; ``--resume`` continues such a file.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from pathlib import Path

__all__ = [
    "ARTEFACTS",
    "KINDS",
    "FolderClaim",
    "check_writable_folder",
    "claim_result_folder",
    "kind_of",
    "settings_difference",
]

KINDS = ("sweep", "moving-sweep", "study", "tuning")
"""The kinds of result set a folder can hold."""

ARTEFACTS = {
    "sweep": ("results.json", "table.md", "image_error.png", "trajectories.png", "tracks"),
    "moving-sweep": ("results.json", "table.md", "paths.png", "tracks"),
    "study": (
        "results.json",
        "table.md",
        "success_rate.png",
        "image_error.png",
        "pareto_thrust.png",
        "pareto_torque.png",
        "levels",
    ),
    "tuning": ("parameters.json", "table.md", "curves.png", "default", "tuned"),
}
"""The files and folders each kind of result set writes: what ``overwrite`` removes
of the set it replaces (nothing else in the folder is touched)."""

_STUDY_FORMAT = "ovs_jax.study-results/1"


def kind_of(document: dict) -> str | None:
    """The kind of a result document (``results.json`` or ``parameters.json``): its
    ``"kind"``, or for files written before kinds were recorded, read from its format
    and settings (a moving sweep's settings hold ``"speeds"``)."""
    kind = document.get("kind")
    if isinstance(kind, str):
        return kind
    fmt = document.get("format")
    if fmt == _STUDY_FORMAT:
        return "study"
    if "version" in document and "methods" in document:
        return "tuning"
    settings = document.get("settings")
    if isinstance(settings, dict):
        return "moving-sweep" if "speeds" in settings else "sweep"
    return None


def settings_difference(old: dict, new: dict) -> str:
    """``""`` when ``old == new``, else the differing keys with both values, one line:
    ``"seeds: 2 there, 1 here; ..."``. A ``"plan"`` (the planned trials) that ``old``
    lacks (a file written before plans were recorded) is not compared."""
    keys = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
    if "plan" not in old:
        keys = [k for k in keys if k != "plan"]
    return "; ".join(f"{k}: {old.get(k)!r} there, {new.get(k)!r} here" for k in keys)


def check_writable_folder(path, option: str = "--out", *, keep: bool = False) -> Path:
    """Check, before any work, that ``path`` is (or can be made) a writable folder:
    create it (with its parents) and a probe file in it, then remove the probe and —
    unless ``keep`` (the run starts now) — the folders it made.

    Raises:
      ValueError: ``path`` is a file.
      OSError: the folder cannot be created or written (one line naming ``option``).
    """
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise ValueError(f"{option} {out}: is a file, not a folder")
    made = []
    probe = None
    try:
        missing = [p for p in (out, *out.parents) if not p.exists()]
        for p in reversed(missing):
            p.mkdir()
            made.append(p)
        probe = out / f".ovs-write-probe-{os.getpid()}"
        probe.write_bytes(b"")
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise OSError(f"{option} {out}: cannot write there ({reason})") from None
    finally:
        if probe is not None and probe.exists():
            probe.unlink()
        for p in [] if keep else reversed(made):
            try:
                p.rmdir()
            except OSError:  # pragma: no cover - something else wrote into it meanwhile
                break
    return out


@dataclasses.dataclass(frozen=True)
class FolderClaim:
    """What :func:`claim_result_folder` found: ``out`` (the folder) and ``resumed`` (an
    earlier set of the same experiment is continued)."""

    out: Path
    resumed: bool


def _read(path: Path) -> dict:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise ValueError(f"{path}: not a readable results file ({exc})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: not a result file (expected a JSON object)")
    return data


def claim_result_folder(
    out,
    kind: str,
    settings: dict,
    *,
    resume: bool,
    overwrite: bool,
    result_file: str = "results.json",
    option: str = "--out",
    check=None,
) -> FolderClaim:
    """Claim ``out`` for a result set of ``kind`` and ``settings`` (JSON-able; what the
    results depend on, the planned trials included), before any work.

    Args:
      out: the output folder.
      kind: one of :data:`KINDS`.
      settings: compared with an existing set's ``"settings"`` on ``resume``.
      resume: continue an existing set of the same kind and settings.
      overwrite: replace an existing set (the :data:`ARTEFACTS` of its kind are
        removed).
      result_file: the set's result file in ``out``.
      option: the option that named ``out`` (in messages).
      check: called with the result file's path before it is resumed (it raises on a
        damaged file, e.g. :func:`~ovs_jax.experiments.results.load_results_file`).

    Returns:
      A :class:`FolderClaim` (the folder exists from here on).

    Raises:
      ValueError: ``resume`` and ``overwrite`` both; ``out`` is a file; it holds a
        result set and neither flag is given; ``resume`` of a set of another kind or
        other settings (named).
      OSError: ``out`` cannot be created or written.
    """
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    if resume and overwrite:
        raise ValueError("--resume and --overwrite exclude each other")
    out = check_writable_folder(out, option, keep=True)  # the run starts now
    path = out / result_file
    others = [p for p in (out / name for name in ("results.json", "parameters.json")) if p.exists()]
    if not others:
        return FolderClaim(out, False)
    existing = path if path.exists() else others[0]
    if overwrite:
        try:
            there = kind_of(_read(existing))
        except ValueError:  # a damaged file: replaced, the rest left as it is
            there = None
        remove_artefacts(out, there)
        existing.unlink(missing_ok=True)
        return FolderClaim(out, False)
    doc = _read(existing)
    there = kind_of(doc)
    if resume and check is not None and there in (kind, None) and existing == path:
        check(existing)  # e.g. load_results_file: damaged, edited, incomplete
    if not resume:
        raise ValueError(
            f"{existing} exists: resume that {there or 'earlier'} run (--resume) or replace "
            "it (--overwrite), or choose another output folder"
        )
    if there != kind or existing != path:
        raise ValueError(
            f"{existing}: the folder holds a {there or 'foreign'} result set, not a {kind}: "
            "--resume continues only the same experiment; choose another output folder "
            "or pass --overwrite"
        )
    old = doc.get("settings")
    if old is None and kind == "tuning" and isinstance(doc.get("tuning"), dict):
        old = {k: doc["tuning"].get(k) for k in settings}  # written before "settings"
    if not isinstance(old, dict):
        raise ValueError(f'{existing}: not a result file ("settings" missing)')
    diff = settings_difference(old, json.loads(json.dumps(settings, allow_nan=False)))
    if diff:
        raise ValueError(
            f"{existing}: written by a {kind} with other settings ({diff}); --resume "
            "continues only the same experiment: use the same settings or another folder"
        )
    return FolderClaim(out, True)


def remove_artefacts(out: Path, kind: str | None) -> None:
    """Remove the files and folders a result set of ``kind`` writes
    (:data:`ARTEFACTS`) from ``out``, nothing else (None: nothing)."""
    for name in ARTEFACTS.get(kind, ()):
        p = Path(out) / name
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        elif p.exists() or p.is_symlink():
            p.unlink()
