"""The rendered sweep's image errors and failures for each warm re-plan budget
(k = 1, 2, 3 real-time iterations and re-plans to convergence), 4 seeds each, from the
committed result sets ``docs/iterations/*`` (``ovs regenerate iterations/k1 ...``
writes them): the evidence for the rendered loop's default
(``MPCOptions.for_fidelity("rendered")``: to convergence).

    python benchmarks/replan_iterations.py [--root docs]
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

from report import report

VARIANTS = (("k = 1", "k1"), ("k = 2", "k2"), ("k = 3", "k3"), ("converged", "converge"))


def _cell(values, failed, total):
    text = "–"
    if values:
        text = f"{statistics.fmean(values):.1f}"
        if len(values) > 1:
            text += f" ± {statistics.stdev(values):.1f}"
    return text + (f" ({failed}/{total} failed)" if failed else "")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", default="docs", help="the folder of the result sets")
    args = parser.parse_args(argv)
    data = {}
    for label, name in VARIANTS:
        path = Path(args.root) / "iterations" / name / "results.json"
        data[label] = json.loads(path.read_text(encoding="utf-8"))["trials"]
    tfs = sorted({r["t_f"] for r in next(iter(data.values()))}, reverse=True)
    for method in ("ovs", "pbvs"):
        for field, what in (("avg_pixel_error", "average"), ("max_pixel_error", "maximum")):
            print(f"\n{method.upper()}, {what} image error (px), mean ± std over the seeds")
            print("\n| t_f (s) | " + " | ".join(label for label, _ in VARIANTS) + " |")
            print("|---|" + "---|" * len(VARIANTS))
            for t in tfs:
                cells = []
                for label, _ in VARIANTS:
                    rows = [r for r in data[label] if r["method"] == method and r["t_f"] == t]
                    ok = [r[field] for r in rows if not r["failed"]]
                    cells.append(_cell(ok, sum(r["failed"] for r in rows), len(rows)))
                print(f"| {t:.1f} | " + " | ".join(cells) + " |")
    print("\n| | " + " | ".join(label for label, _ in VARIANTS) + " |")
    print("|---|" + "---|" * len(VARIANTS))
    means, fails = [], []
    for label, _ in VARIANTS:
        rows = data[label]
        ovs = [r["avg_pixel_error"] for r in rows if r["method"] == "ovs" and not r["failed"]]
        means.append(f"{statistics.fmean(ovs):.1f}")
        fails.append(" / ".join(str(sum(r["failed"] for r in rows if r["method"] == m))
                                for m in ("ovs", "pbvs")))  # fmt: skip
    print("| OVS average image error over all trials (px) | " + " | ".join(means) + " |")
    print("| failed trials, OVS / PBVS | " + " | ".join(fails) + " |")
    return 0


if __name__ == "__main__":
    with report("replan_iterations"):
        status = main()
    raise SystemExit(status)
