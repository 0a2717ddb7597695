"""The result folders the repository commits under ``docs/``, the ``ovs`` command that
produced each, and the README's headline table drawn from them.

``ovs regenerate`` (:func:`ovs_jax.commands.regenerate`) runs every command of
:data:`RESULT_SETS` into its folder and rewrites the README's headline table
(between :data:`README_MARKERS`) from ``docs/sweep/results.json``; each
``results.json`` and ``table.md`` names the package version and git commit that
wrote it (:mod:`.provenance`). The test suite re-runs one cheap trial of each
committed rendered result and checks the README's table against the file
(``tests/test_committed_results.py``), so a change that moves the results cannot
land without regenerating them.

Standard library only (the command line reads the names before JAX loads).
"""

from __future__ import annotations

import json
import math
import statistics
from pathlib import Path

__all__ = [
    "HEADLINE",
    "README_MARKERS",
    "RESULT_SETS",
    "command",
    "headline_table",
    "readme_with_headline",
]

RESULT_SETS: dict[str, tuple[str, ...]] = {
    "sweep": ("sweep",),
    "sweep_track": ("sweep", "--mode", "track"),
    "sweep_car": ("sweep", "--vehicle", "car", "--fidelity", "ideal", "--seeds", "8"),
    "sweep_car_rendered": ("sweep", "--vehicle", "car", "--tf", "5", "3"),
    "iterations/k1": ("sweep", "--seeds", "4", "--iterations", "1"),
    "iterations/k2": ("sweep", "--seeds", "4", "--iterations", "2"),
    "iterations/k3": ("sweep", "--seeds", "4", "--iterations", "3"),
    "iterations/converge": ("sweep", "--seeds", "4", "--iterations", "converge"),
    "studies/noise": ("study", "noise"),
    "studies/depth": ("study", "depth"),
    "studies/calibration": ("study", "calibration"),
    "studies/tradeoff": ("study", "tradeoff"),
    "studies/noise_rendered": (
        "study",
        "noise",
        "--fidelity",
        "rendered",
        "--tf",
        "3.6",
        "3.0",
        "--seeds",
        "1",
        "--levels",
        "0",
        "2",
    ),  # fmt: skip
}
"""Each committed folder (under ``docs/``) and the ``ovs`` arguments that produce it
(without ``--out``). ``iterations/*``: the rendered sweep with 4 seeds for each
warm re-plan budget, the evidence for the rendered loop's default
(``benchmarks/replan_iterations.py`` tabulates them)."""

HEADLINE = "sweep"
"""The result set whose table the README shows."""
README_MARKERS = ("<!-- results:sweep -->", "<!-- /results:sweep -->")
"""The README lines between which :func:`readme_with_headline` writes the table."""


def command(name: str, root="docs") -> list[str]:
    """The ``ovs`` arguments that regenerate result set ``name`` into ``root/name``
    (replacing what is there)."""
    if name not in RESULT_SETS:
        raise ValueError(f"no committed result set {name!r}; the sets: {sorted(RESULT_SETS)}")
    return [*RESULT_SETS[name], "--out", str(Path(root) / name), "--overwrite"]


def _cell(rows, field, digits):
    if not rows:
        return "–"
    ok = [r[field] for r in rows if not r["failed"] and r.get(field) is not None]
    if not ok:
        return "Failure"
    text = f"{statistics.fmean(ok):.{digits}f}"
    if len(ok) > 1:
        text += f" ± {statistics.stdev(ok):.{digits}f}"
    failed = sum(r["failed"] for r in rows)
    return text + (f" ({failed}/{len(rows)} failed)" if failed else "")


_HEADLINE_COLUMNS = (
    ("avg px", "avg_pixel_error", 1, ""),
    ("max px", "max_pixel_error", 1, ""),
    ("RMS τ", "rms_torque", 4, " (N·m)"),
    ("RMS T", "rms_thrust", 2, " (N)"),
)


def headline_table(results_json) -> str:
    """The README's headline table (Markdown) from a quadrotor sweep's
    ``results.json``: per final time, OVS and PBVS average and maximum image error (the
    authors' definition), RMS torque and thrust, mean ± std over seeds; *Failure* where
    every seed failed."""
    doc = json.loads(Path(results_json).read_text(encoding="utf-8"))
    rows = doc["trials"]
    methods = [m for m in ("ovs", "pbvs", "ibvs") if any(r["method"] == m for r in rows)]
    head = ["t_f (s)", "s_nom (m/s)"]
    for title, _, _, unit in _HEADLINE_COLUMNS:
        head += [f"{title} {m.upper()}{unit if i == 0 else ''}" for i, m in enumerate(methods)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for t_f in sorted({r["t_f"] for r in rows}, reverse=True):
        sel = [r for r in rows if math.isclose(r["t_f"], t_f)]
        cells = [f"{t_f:.1f}", f"{sel[0]['s_nom']:.2f}"]
        for _, field, digits, _ in _HEADLINE_COLUMNS:
            cells += [_cell([r for r in sel if r["method"] == m], field, digits) for m in methods]
        lines.append("| " + " | ".join(cells) + " |")
    info = doc.get("provenance") or {}
    commit = (info.get("commit") or "")[:7]
    lines.append("")
    lines.append(
        f"<sub>From `docs/{HEADLINE}/results.json` (ovs_jax {info.get('version')}"
        + (f", commit {commit}" if commit else "")
        + "), written by `ovs regenerate`.</sub>"
    )
    return "\n".join(lines)


def readme_with_headline(readme_text: str, results_json) -> str:
    """``readme_text`` with the lines between :data:`README_MARKERS` replaced by
    :func:`headline_table` of ``results_json``.

    Raises:
      ValueError: the README lacks the markers (or has them out of order).
    """
    start, end = README_MARKERS
    i, j = readme_text.find(start), readme_text.find(end)
    if i < 0 or j < i:
        raise ValueError(f"the README has no {start} ... {end} block for the headline table")
    table = headline_table(results_json)
    return readme_text[: i + len(start)] + "\n" + table + "\n" + readme_text[j:]
