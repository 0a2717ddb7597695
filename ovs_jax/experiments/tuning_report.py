"""The report of a closed-loop tuning (``ovs tune --closed-loop``, an edge module:
matplotlib, Markdown): the held-out table that puts each method's tuned row beside
its default row (``table.md``) and the tuners' curves, training objective against
wall time (``curves.png``), both from what ``parameters.json`` holds under
``"tuning"`` and the held-out sweeps' rows."""

from __future__ import annotations

import numpy as np

from .figures import save_figure

__all__ = ["held_out_table", "write_tuning_curves"]


def write_tuning_curves(path, summary: dict) -> None:
    """The tuners' curves as a PNG: per method (a panel each) every tuner's training
    objective J at each evaluation against the wall time it had spent (seconds since
    the tuner began, its compile included; against the evaluation's number for a
    summary written before times were recorded), on a log scale (a failed trial adds
    its penalty), and each tuner's result (its ``best``: with minibatches re-scored on
    the whole pool) as a star at its end. ``summary``: what ``parameters.json`` holds
    under ``"tuning"``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    methods = list(summary["methods"])
    fig, axes = plt.subplots(1, len(methods), figsize=(4.5 * len(methods), 3.6), squeeze=False)
    for ax, method in zip(axes[0], methods, strict=True):
        runs = summary["methods"][method]["tuners"]
        timed = all(run.get("times_s") for run in runs.values())
        for tuner, run in runs.items():
            x = run["times_s"] if timed else list(range(1, len(run["history"]) + 1))
            (line,) = ax.plot(x, run["history"], ".-", lw=0.8, label=tuner)
            ax.plot([x[-1]], [run["best"]], "*", ms=11, color=line.get_color())
        ax.set_yscale("log")
        ax.yaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
        ax.yaxis.set_minor_formatter(matplotlib.ticker.ScalarFormatter())
        ax.set_title(method)
        ax.set_xlabel("wall time [s]" if timed else "evaluation")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("training J (per evaluation)")
    axes[0][-1].legend()
    save_figure(fig, path)


def _seeds(seeds: list) -> str:
    """Training seeds as the table names them: the list, or ``a–b (n seeds)`` for a
    run of more than four consecutive ones."""
    if len(seeds) > 4 and list(seeds) == list(range(seeds[0], seeds[0] + len(seeds))):
        return f"{seeds[0]}–{seeds[-1]} ({len(seeds)} seeds)"
    return str(list(seeds))


_DIGITS = {"avg_gt_pixel_error": 1, "final_position_error": 2, "rms_thrust": 2, "rms_torque": 3}


def _cell(rows, key):
    vals = [r[key] for r in rows if not r["failed"] and r.get(key) is not None]
    if not vals:
        return "–"
    d = _DIGITS[key]
    return f"{np.mean(vals):.{d}f} ± {np.std(vals):.{d}f}"


def held_out_table(default: list, tuned: list, summary: dict) -> str:
    """The held-out comparison as Markdown: per method its default and its tuned row
    at every speed: success [%], the trials' average ground-truth image error [px],
    final position error [m], RMS thrust [N] and RMS torque [N·m] (mean ± std over
    the trials that did not fail)."""
    speeds = sorted({r["s_nom"] for r in default})
    head = "| method | parameters | " + " | ".join(f"{s:.2f}" for s in speeds) + " |"
    own = summary.get("tuner_budgets")  # tuners with budgets of their own: wall times shown
    budget = f"{summary['budget']} trial evaluations per method and tuner"
    if own:
        each = {t: own.get(t, summary["budget"]) for t in summary["tuners"]}
        budget = "trial evaluations per method: " + ", ".join(f"{t} {n}" for t, n in each.items())
    if summary.get("minibatch"):
        budget += f", {summary['minibatch']} training trials each"
    lines = [
        "Held-out ideal sweep (seeds 0–"
        f"{max(r['seed'] for r in default)}), default against tuned parameters; "
        f"training: seeds {_seeds(summary['training_seeds'])}, "
        f"t_f {summary['training_final_times']} s, {budget}.",
        "",
    ]
    for key, title in (
        ("success", "success (%)"),
        ("avg_gt_pixel_error", "avg image error (px)"),
        ("final_position_error", "final position error (m)"),
        ("rms_thrust", "RMS thrust (N)"),
        ("rms_torque", "RMS torque (N·m)"),
    ):
        lines += [f"**{title}** (columns: s_nom, m/s)", "", head, "|" + "---|" * (len(speeds) + 2)]
        for method in summary["methods"]:
            for name, rows in (("default", default), ("tuned", tuned)):
                cells = []
                for s in speeds:
                    cell = [r for r in rows if r["method"] == method and r["s_nom"] == s]
                    if key == "success":
                        ok = sum(not r["failed"] for r in cell)
                        cells.append(f"{100 * ok / max(len(cell), 1):.0f}")
                    else:
                        cells.append(_cell(cell, key))
                lines.append(f"| {method} | {name} | " + " | ".join(cells) + " |")
        lines.append("")
    lines.append("| method | tuner chosen | training J, default → tuned | evaluations |")
    lines.append("|---|---|---|---|")
    for method, m in summary["methods"].items():
        runs = m["tuners"]
        best = runs[m["chosen"]]
        evals = " / ".join(
            f"{t} {r['evaluations']}" + (f" ({r['wall_s']:.0f} s)" if own else "")
            for t, r in runs.items()
        )
        lines.append(
            f"| {method} | {m['chosen']} | {m['default_objective']:.2f} → {best['best']:.2f} | "
            f"{evals} |"
        )
    return "\n".join(lines) + "\n"
