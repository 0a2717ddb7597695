"""Tables and figures of a sweep (an edge module: matplotlib and file output).

``table.md`` is laid out like the paper's Tables I–II (and III for the tracking
mode): one row per t_f, OVS, PBVS (and IBVS) side by side, ``mean ± std`` over seeds,
"Failure" where every seed failed and "k/n failed" where some did (their
statistics then cover the trials that did not fail). ``image_error.png`` shows
the error tracks (the paper's Figs. 5/6b), ``trajectories.png`` the flown paths
(Fig. 6a; in 3D, or from above for a ground vehicle).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from .committed import CLEARANCE, CLEARANCE_MARKERS, HEADLINE, README_MARKERS
from .provenance import provenance_line
from .results import load_track
from .scenarios import MOVING_METHOD_LABELS, moving_methods

__all__ = [
    "METHOD_STYLES",
    "PAPER_IMAGE_WEIGHT",
    "format_table",
    "headline_table",
    "mean_and_std",
    "moving_paths",
    "moving_table",
    "write_moving_paths",
    "pixel_error_definition",
    "readme_with_headline",
    "save_figure",
    "success_rate",
    "write_figures",
    "write_study_figures",
    "write_table",
]

PAPER_IMAGE_WEIGHT = 0.01
"""The authors' H (docs/design.md §4), marked in the trade-off figures."""
METHOD_STYLES = {"ovs": "-", "pbvs": "--", "pbvs-fov": "-.", "ibvs": ":"}
"""The line style of each method in every figure."""

_COLUMNS_MPC = (
    ("Avg. pixel error (px)", "avg_pixel_error", 1),
    ("Max pixel error (px)", "max_pixel_error", 1),
    ("Avg. GT pixel error (px)", "avg_gt_pixel_error", 1),
    ("Max GT pixel error (px)", "max_gt_pixel_error", 1),
)
_EFFORT_COLUMNS = (
    ("RMS torque (N·m)", "rms_torque", 4),
    ("RMS thrust (N)", "rms_thrust", 2),
    ("RMS speed (m/s)", "rms_speed", 2),
    ("RMS steering (rad)", "rms_steering", 3),
)
"""The effort columns, shown for the fields the rows have (the vehicle's ``effort_metrics``)."""
_COLUMNS_TRACK = (
    ("Avg. pixel error (px)", "avg_pixel_error", 1),
    ("Avg. GT pixel error (px)", "avg_gt_pixel_error", 1),
    ("Final position error (m)", "final_position_error", 2),
)


def save_figure(fig, path) -> None:
    """Lay out ``fig``, write it to ``path`` (PNG, 110 dpi) and close it.

    matplotlib warns when placing a ``loc="best"`` legend takes over a second, which
    depends on the machine's load only; that warning is silenced here (the figure is
    the same either way)."""
    import warnings

    import matplotlib.pyplot as plt

    fig.tight_layout()
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message='Creating legend with loc="best"')
        fig.savefig(path, dpi=110)
    plt.close(fig)


def _cell(rows: list[dict], field: str, digits: int) -> str:
    if not rows:
        return "–"
    failed = [r for r in rows if r["failed"]]
    ok = [r[field] for r in rows if not r["failed"] and r[field] is not None]
    if len(failed) == len(rows):
        return "Failure"
    vals = np.asarray(ok, float)
    text = (
        f"{vals.mean():.{digits}f}"
        if vals.size == 1
        else (f"{vals.mean():.{digits}f} ± {vals.std(ddof=1):.{digits}f}")
    )
    if failed:
        text += f" ({len(failed)}/{len(rows)} failed)"
    return text


def format_table(rows: list[dict], mode: str = "mpc") -> str:
    """Markdown tables of a sweep's trial dicts (see module doc)."""
    effort = tuple(c for c in _EFFORT_COLUMNS if rows and c[1] in rows[0])
    columns = _COLUMNS_TRACK if mode == "track" else _COLUMNS_MPC + effort
    methods = [m for m in METHOD_STYLES if any(r["method"] == m for r in rows)]
    tfs = sorted({r["t_f"] for r in rows}, reverse=True)
    lines = []
    groups = [columns[:2], columns[2:4], columns[4:]] if mode != "track" else [columns]
    for group in groups:
        head = ["t_f (s)", "s_nom (m/s)"]
        for title, _, _ in group:
            head += [f"{title} {m.upper()}" for m in methods]
        lines.append("| " + " | ".join(head) + " |")
        lines.append("|" + "---|" * len(head))
        for tf in tfs:
            sel = [r for r in rows if r["t_f"] == tf]
            cells = [f"{tf:.1f}", f"{sel[0]['s_nom']:.2f}"]
            for _, field, digits in group:
                for m in methods:
                    cells.append(_cell([r for r in sel if r["method"] == m], field, digits))
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def pixel_error_definition(fidelity: str) -> str:
    """What the measured ("pixel error") columns of a table of ``fidelity`` are."""
    if fidelity == "rendered":
        return (
            "the authors' definition, the mean pixel distance of the matched feature "
            "pairs the RANSAC kept for the pose"
        )
    return (
        "the measured error, the mean distance of the measured pixels of the landmarks "
        "in view (with the trial's pixel noise) to their goal pixels"
    )


def write_table(path, rows: list[dict], config) -> None:
    """Write ``table.md`` for a sweep (header states fidelity, mode and seeds; a
    moving-target sweep's: :func:`moving_table`)."""
    if config.scenario == "moving":
        Path(path).write_text(moving_table(rows, config) + "\n")
        return
    fails = [r for r in rows if r["failed"]]
    counted = "RANSAC inliers" if config.fidelity == "rendered" else "landmarks in view"
    head = (
        f"# Sweep results ({config.fidelity} fidelity, {config.mode} mode, "
        f"{config.seeds} seed(s) per cell)\n\n"
        f"Pixel error: {pixel_error_definition(config.fidelity)}; GT: goal-image landmarks "
        "projected into the true camera. Mean ± std over seeds; *Failure*: every seed "
        "failed "
        + (
            "(ground hit; in track mode nothing is re-planned, so losing the features "
            "does not stop the vehicle).\n\n"
            if config.mode == "track"
            else f"(fewer than {config.options.min_features} {counted}, or ground hit).\n\n"
        )
    )
    if fails:
        times = ", ".join(
            f"{r['method'].upper()} t_f={r['t_f']:g} s seed {r['seed']} "
            f"at {r['failure_time']:.1f} s"
            for r in fails
        )
        head += f"Failures: {times}.\n\n"
    head += provenance_line() + "\n\n"
    Path(path).write_text(head + format_table(rows, config.mode))


def write_figures(out_dir, rows: list[dict], scenario, landmarks) -> None:
    """``image_error.png`` (error tracks, seed 0, failures as red ×) and
    ``trajectories.png`` (flown paths, seed 0, start/goal marked: in 3D, or from
    above for a ground vehicle). A moving-target sweep's figure is
    :func:`write_moving_paths`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    tfs = sorted({r["t_f"] for r in rows}, reverse=True)
    shown = tfs if len(tfs) <= 4 else [tfs[0], tfs[len(tfs) // 3], tfs[2 * len(tfs) // 3], tfs[-1]]
    cmap = plt.get_cmap("viridis")
    colors = {tf: cmap(i / max(len(shown) - 1, 1)) for i, tf in enumerate(shown)}
    style = METHOD_STYLES
    shown_tracks = [
        (r, tr)
        for r in rows
        if r["seed"] == 0 and r["t_f"] in colors
        for tr in [load_track(out, r["method"], r["t_f"], 0)]
        if tr is not None
    ]

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5), sharey=True)
    for ax, key, title in (
        (axes[0], "pixel_error", "image error (matched pairs)"),
        (axes[1], "gt_pixel_error", "ground-truth image error (landmarks)"),
    ):
        for r, tr in shown_tracks:
            ax.plot(
                tr["replan_times"],
                tr[key],
                style[r["method"]],
                color=colors[r["t_f"]],
                label=f"{r['method'].upper()} t_f={r['t_f']:g} s ({r['s_nom']:.2f} m/s)",
            )
            if r["failed"]:
                finite = np.isfinite(tr[key])
                y = tr[key][finite][-1] if finite.any() else 0.0
                ax.plot([r["failure_time"]], [y], "x", color="red", ms=12, mew=3)
        ax.set_title(title)
        ax.set_xlabel("time (s)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("mean pixel error (px)")
    axes[0].legend(fontsize=7, ncol=2)
    fig.suptitle("OVS (solid), PBVS (dashed), IBVS (dotted); red × = failure")
    save_figure(fig, out / "image_error.png")

    # A ground vehicle (every path at one height) is drawn from above, in x and y.
    heights = [tr["positions"][:, 2] for _, tr in shown_tracks]
    planar = bool(heights) and max(np.ptp(z) for z in heights) < 1e-6
    dims = 2 if planar else 3
    fig = plt.figure(figsize=(8, 6))
    ax = fig.add_subplot() if planar else fig.add_subplot(projection="3d")
    for r, tr in shown_tracks:
        p = tr["positions"]
        ax.plot(
            *p[:, :dims].T,
            style[r["method"]],
            color=colors[r["t_f"]],
            label=f"{r['method'].upper()} {r['s_nom']:.2f} m/s",
        )
        if r["failed"]:
            ax.scatter(*p[-1, :dims], marker="x", color="red", s=80)
    s, g = np.asarray(scenario.start.position), np.asarray(scenario.goal.position)
    ax.scatter(*s[:dims], color="black", s=40, label="start")
    ax.scatter(*g[:dims], color="green", marker="*", s=120, label="goal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    if planar:
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
    else:
        ax.set_zlabel("z (m)")
    ax.legend(fontsize=7)
    ax.set_title("flown paths (seed 0): OVS solid, PBVS dashed, IBVS dotted")
    save_figure(fig, out / "trajectories.png")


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
    methods = [m for m in METHOD_STYLES if any(r["method"] == m for r in rows)]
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


def clearance_table(paper_json, clearance_json) -> str:
    """The README's side-by-side table (Markdown): per final time, OVS in the paper's
    configuration (``paper_json``, the default sweep) and with the hard ground
    clearance (``clearance_json``): average image error, the lowest flown altitude and
    the RMS thrust (mean over seeds; *Failure* where every seed failed; the torques are
    in the sets' ``table.md``)."""
    docs = [json.loads(Path(p).read_text(encoding="utf-8")) for p in (paper_json, clearance_json)]
    height = docs[1]["settings"]["options"]["constraints"][0]["height"]
    names = ("paper", f"{height:g} m floor")
    columns = (
        ("avg px", "avg_pixel_error", 1),
        ("lowest z (m)", "min_altitude", 2),
        ("RMS T (N)", "rms_thrust", 3),
    )
    head = ["t_f (s)", "s_nom (m/s)"] + [f"{t}, {n}" for t, _, _ in columns for n in names]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    ovs = [[r for r in d["trials"] if r["method"] == "ovs"] for d in docs]
    for t_f in sorted({r["t_f"] for r in ovs[1]}, reverse=True):
        sel = [[r for r in rows if math.isclose(r["t_f"], t_f)] for rows in ovs]
        cells = [f"{t_f:.1f}", f"{sel[1][0]['s_nom']:.2f}"]
        for _, field, digits in columns:
            cells += [_cell(rows, field, digits) for rows in sel]
        lines.append("| " + " | ".join(cells) + " |")
    commits = [((d.get("provenance") or {}).get("commit") or "")[:7] for d in docs]
    lines.append("")
    lines.append(
        f"<sub>OVS. From `docs/{HEADLINE}` ({commits[0]}) and `docs/{CLEARANCE}` "
        f"({commits[1]}), written by `ovs regenerate`.</sub>"
    )
    return "\n".join(lines)


def _replace_block(text: str, markers, table: str) -> str:
    start, end = markers
    i, j = text.find(start), text.find(end)
    if i < 0 or j < i:
        raise ValueError(f"the README has no {start} ... {end} block for its table")
    return text[: i + len(start)] + "\n" + table + "\n" + text[j:]


def readme_with_headline(readme_text: str, results_json, clearance_json=None) -> str:
    """``readme_text`` with the lines between :data:`README_MARKERS` replaced by
    :func:`headline_table` of ``results_json`` and, with ``clearance_json``, those
    between :data:`CLEARANCE_MARKERS` by :func:`clearance_table`.

    Raises:
      ValueError: the README lacks the markers (or has them out of order).
    """
    text = _replace_block(readme_text, README_MARKERS, headline_table(results_json))
    if clearance_json is not None:
        text = _replace_block(
            text, CLEARANCE_MARKERS, clearance_table(results_json, clearance_json)
        )
    return text


def success_rate(rows) -> float:
    """The fraction of ``rows`` (trial dicts) that did not fail (NaN for none)."""
    return float(np.mean([not r["failed"] for r in rows])) if rows else float("nan")


def mean_and_std(rows, field):
    """``(mean, sample std)`` of ``field`` over the ``rows`` that did not fail and have
    it (NaN, NaN for none; std 0 for one)."""
    vals = np.asarray([r[field] for r in rows if not r["failed"] and r[field] is not None], float)
    if vals.size == 0:
        return float("nan"), float("nan")
    return float(vals.mean()), float(vals.std(ddof=1)) if vals.size > 1 else 0.0


def write_study_figures(out_dir, name, rows, levels, methods) -> None:
    """The study's figures (module doc)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    speeds = sorted({r["s_nom"] for r in rows})
    cmap = plt.get_cmap("viridis")
    color = {lv.key: cmap(i / max(len(levels) - 1, 1)) for i, lv in enumerate(levels)}

    def cells(m, lv):
        return [
            [r for r in rows if r["method"] == m and r["level"] == lv.key and r["s_nom"] == s]
            for s in speeds
        ]

    fig, axes = plt.subplots(
        1, len(methods), figsize=(4.5 * len(methods), 3.8), squeeze=False, sharex=True
    )
    for ax, m in zip(axes[0], methods, strict=True):
        for lv in levels:
            ax.plot(
                speeds,
                [100 * success_rate(c) for c in cells(m, lv)],
                METHOD_STYLES[m],
                marker="o",
                color=color[lv.key],
                label=lv.label,
            )
        ax.set_title(m.upper())
        ax.set_xlabel("nominal speed (m/s)")
        ax.set_ylim(-5, 105)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("success rate (%)")
    axes[0][-1].legend(fontsize=7)
    fig.suptitle(f"{name} study: trials that kept the features and reached the end")
    save_figure(fig, out / "success_rate.png")

    fig, axes = plt.subplots(
        2, len(methods), figsize=(4.5 * len(methods), 7), squeeze=False, sharex=True, sharey="row"
    )
    for j, m in enumerate(methods):
        for i, field in enumerate(("avg_gt_pixel_error", "max_gt_pixel_error")):
            ax = axes[i][j]
            for lv in levels:
                st = np.asarray([mean_and_std(c, field) for c in cells(m, lv)])
                ax.errorbar(
                    speeds,
                    st[:, 0],
                    yerr=st[:, 1],
                    fmt=METHOD_STYLES[m],
                    marker="o",
                    ms=3,
                    capsize=2,
                    color=color[lv.key],
                    label=lv.label,
                )
            ax.set_title(f"{m.upper()}: {'average' if i == 0 else 'maximum'} GT image error")
            ax.set_xlabel("nominal speed (m/s)")
            ax.grid(alpha=0.3)
        axes[0][j].set_ylabel("px (mean ± std, trials that did not fail)")
    axes[0][-1].legend(fontsize=7)
    save_figure(fig, out / "image_error.png")
    if name == "tradeoff":
        for effort, title in (("rms_thrust", "RMS thrust (N)"), ("rms_torque", "RMS torque (N·m)")):
            _pareto(plt, out / f"pareto_{effort.split('_')[1]}.png", rows, levels, effort, title)


def _pareto(plt, path, rows, levels, effort, title) -> None:
    """Average and maximum image error against ``effort``, one panel per speed, one
    point per H (the paper's H starred)."""
    tfs = sorted({r["t_f"] for r in rows}, reverse=True)
    cols = min(4, len(tfs))
    nrow = math.ceil(len(tfs) / cols)
    fig, axes = plt.subplots(nrow, cols, figsize=(4 * cols, 3.4 * nrow), squeeze=False)
    for ax, t in zip(axes.flat, tfs, strict=False):
        for field, marker, label in (
            ("avg_gt_pixel_error", "o", "average"),
            ("max_gt_pixel_error", "^", "maximum"),
        ):
            pts = []
            for lv in levels:
                sel = [r for r in rows if r["t_f"] == t and r["level"] == lv.key]
                pts.append((mean_and_std(sel, effort)[0], mean_and_std(sel, field)[0], lv.value))
            pts = np.asarray(pts)
            ax.plot(pts[:, 0], pts[:, 1], "-", marker=marker, ms=4, label=f"{label} error")
            for x, y, h in pts:
                ax.annotate(f"{h:g}", (x, y), fontsize=6, xytext=(2, 2), textcoords="offset points")
                if np.isclose(h, PAPER_IMAGE_WEIGHT):
                    ax.plot([x], [y], "*", color="red", ms=12)
        s_nom = next(r["s_nom"] for r in rows if r["t_f"] == t)
        ax.set_title(f"t_f = {t:g} s ({s_nom:.2f} m/s)")
        ax.set_xlabel(title)
        ax.grid(alpha=0.3)
    for ax in axes.flat[len(tfs) :]:
        ax.axis("off")
    axes[0][0].set_ylabel("GT image error (px)")
    axes[0][0].legend(fontsize=7)
    fig.suptitle("OVS effort against visibility; labels: H; red star: the paper's H = 0.01")
    save_figure(fig, path)


_MOVING_STYLES = {**METHOD_STYLES, "ovs_paper": "-."}


def _moving_cell(values, digits: int = 3) -> str:
    values = [v for v in values if v is not None]
    if not values:
        return "—"
    return f"{np.mean(values):.{digits}f} ± {np.std(values):.{digits}f}"


def moving_table(rows: list[dict], config) -> str:
    """The sweep's Markdown table: one row per method and speed, ``mean ± std`` over
    the seeds that did not fail before t_f; successes (no failure in the whole
    trial), the meeting errors, the time to meet, the following error, the fewest
    landmarks in view and the rms thrust. ``config``: the sweep's
    :class:`~ovs_jax.experiments.experiment.SweepConfig` (its speeds, methods
    (:func:`~ovs_jax.experiments.experiment.moving_methods`), yaw rate, seeds,
    fidelity, follow time)."""
    head = (
        "| method | speed (m/s) | success | position error at t_f (m) | velocity error "
        "at t_f (m/s) | time to meet (s) | following rms (m) | fewest features | "
        "rms thrust (N) |\n|---|---|---|---|---|---|---|---|---|"
    )
    lines = [head]
    meeting = config.moving_scenario(config.speeds[0])
    for method in moving_methods(config.methods):
        for speed in config.speeds:
            cell = [r for r in rows if r["method"] == method and r["speed"] == float(speed)]
            ok = sum(not r["failed"] for r in cell)
            lines.append(
                f"| {MOVING_METHOD_LABELS[method]} | {speed:g} | {ok}/{len(cell)} | "
                f"{_moving_cell([r['position'] for r in cell])} | "
                f"{_moving_cell([r['velocity'] for r in cell])} | "
                f"{_moving_cell([r['time_to_meet'] for r in cell], 2)} | "
                f"{_moving_cell([r['follow_position'] for r in cell])} | "
                f"{min(r['min_features'] for r in cell)} | "
                f"{_moving_cell([r['rms_thrust'] for r in cell], 2)} |"
            )
    road = "straight road" if config.yaw_rate == 0 else f"constant turn, {config.yaw_rate:g} rad/s"
    lines.append(
        f"\n{config.fidelity.capitalize()} fidelity, {road}, t_f = {meeting.meet_time:g} s, "
        f"{config.seeds} seeds per cell, then {meeting.follow_time:g} s of following. "
        f"{provenance_line()}"
    )
    return "\n".join(lines)


def moving_paths(out_dir, config) -> dict:
    """Seed 0's flown positions ``(K, 3)`` (at the control period) of each
    ``(method, speed)`` of a moving-target sweep, from its ``tracks/`` (those saved)."""
    paths = {}
    for speed in config.speeds:
        for method in moving_methods(config.methods):
            track = load_track(out_dir, method, speed, 0, "speed")
            if track is not None:
                paths[(method, speed)] = track["positions"]
    return paths


def write_moving_paths(path: Path, paths: dict, config) -> None:
    """``paths.png``: from above, seed 0's flown path of each method and speed
    (``paths``: :func:`moving_paths`) beside the platform's."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 5))
    cmap = plt.get_cmap("viridis")
    for i, speed in enumerate(config.speeds):
        color = cmap(i / max(len(config.speeds) - 1, 1))
        scenario = config.moving_scenario(speed)
        target = scenario.target_path(np.linspace(0.0, scenario.duration, 200))
        ax.plot(target[:, 0], target[:, 1], color=color, lw=4, alpha=0.3)
        for method in moving_methods(config.methods):
            if (method, speed) not in paths:
                continue
            p = paths[(method, speed)]
            ax.plot(
                p[:, 0], p[:, 1], _MOVING_STYLES[method], color=color, label=f"{method} {speed:g}"
            )
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal")
    ax.set_title("vehicle (lines) and platform (wide) paths, seed 0")
    ax.legend(fontsize=7, ncol=2)
    save_figure(fig, path)
