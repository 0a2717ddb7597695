"""Where a result came from: the package version and the git commit of its source
(an edge module: it asks ``git`` in a subprocess).

Every ``results.json`` a sweep or study writes carries :func:`provenance` under
``"provenance"``, and every ``table.md`` a line saying the same (:func:`provenance_line`),
so that a committed result names the code that produced it.
"""

from __future__ import annotations

import functools
import importlib.metadata
import subprocess
from pathlib import Path

__all__ = ["provenance", "provenance_line"]

_SOURCE = Path(__file__).resolve().parents[2]
"""The folder above the package: the repository root in a source checkout."""


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(
            ["git", "-C", str(_SOURCE), *args],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip()


@functools.lru_cache(maxsize=1)
def provenance() -> dict:
    """``{"package", "version", "commit", "dirty"}``: this package's name and installed
    version, and, when it runs from a git checkout, the commit ``HEAD`` (40 hex digits)
    and whether tracked source files differ from it (``dirty``; ``commit`` and
    ``dirty`` are None outside a checkout). Asked once per process."""
    try:
        version = importlib.metadata.version("ovs_jax")
    except importlib.metadata.PackageNotFoundError:  # pragma: no cover - run from a copy
        version = None
    commit = _git("rev-parse", "HEAD") if (_SOURCE / ".git").exists() else None
    dirty = None
    if commit:
        status = _git("status", "--porcelain", "--untracked-files=no", "--", "ovs_jax")
        dirty = None if status is None else bool(status)
    return {"package": "ovs_jax", "version": version, "commit": commit, "dirty": dirty}


def provenance_line(info: dict | None = None) -> str:
    """One Markdown line naming the version and commit of ``info`` (default: this
    process's :func:`provenance`), e.g. ``Produced by ovs_jax 0.1.0 at commit
    0123abc.``"""
    info = provenance() if info is None else info
    at = "outside a git checkout"
    if info.get("commit"):
        at = f"at commit {info['commit'][:7]}" + (
            " with uncommitted changes" if info.get("dirty") else ""
        )
    return f"Produced by ovs_jax {info.get('version')} {at}."
