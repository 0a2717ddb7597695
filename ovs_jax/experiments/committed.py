"""The result folders the repository commits under ``docs/``, the ``ovs`` command that
produced each, and the README's headline table drawn from them.

``ovs regenerate`` (:func:`ovs_jax.commands.regenerate`) runs every command of
:data:`RESULT_SETS` into its folder and rewrites the README's headline table
(between :data:`README_MARKERS`, :func:`ovs_jax.experiments.figures.readme_with_headline`)
from ``docs/sweep/results.json``; each
``results.json`` and ``table.md`` names the package version and git commit that
wrote it (:mod:`.provenance`). The test suite re-runs one cheap trial of each
committed rendered result and checks the README's table against the file
(``tests/test_committed_results.py``), so a change that moves the results cannot
land without regenerating them.

Standard library only (the command line reads the names before JAX loads).
"""

from __future__ import annotations

import re
from pathlib import Path

__all__ = [
    "CLEARANCE",
    "CLEARANCE_MARKERS",
    "HEADLINE",
    "README_MARKERS",
    "page_with_tables",
    "RESULT_SETS",
    "command",
]

_MOVING_SWEEP = ("sweep", "--scenario", "moving", "--fidelity", "ideal", "--seeds", "32")
_MOVING_SWEEP += ("--methods", "ovs", "pbvs", "ibvs")
_FOV_TUNING = ("tune", "--closed-loop", "--gradient", "unrolled", "--workers", "2")
_FOV_TUNING += ("--methods", "ovs", "pbvs-fov", "--tuners", "search", "cma")
_PAPER_TF = ("4.0", "3.8", "3.6", "3.4", "3.2", "3.0", "2.8")

RESULT_SETS: dict[str, tuple[str, ...]] = {
    "sweep": ("sweep",),
    "sweep_clearance": ("sweep", "--clearance", "0.5"),
    "sweep_fov": (
        "sweep",
        "--fidelity",
        "ideal",
        "--seeds",
        "32",
        "--methods",
        "ovs",
        "pbvs",
        "pbvs-fov",
    ),  # fmt: skip
    "sweep_track": ("sweep", "--mode", "track"),
    "sweep_car": (
        "sweep",
        "--vehicle",
        "car",
        "--fidelity",
        "ideal",
        "--seeds",
        "8",
        "--control-bounds",
    ),
    "sweep_car_rendered": ("sweep", "--vehicle", "car", "--tf", "5", "3", "--control-bounds"),
    "iterations/k1": ("sweep", "--seeds", "4", "--iterations", "1"),
    "iterations/k2": ("sweep", "--seeds", "4", "--iterations", "2"),
    "iterations/k3": ("sweep", "--seeds", "4", "--iterations", "3"),
    "iterations/converge": ("sweep", "--seeds", "4", "--iterations", "converge"),
    "studies/noise": ("study", "noise"),
    "studies/depth": ("study", "depth"),
    "studies/calibration": ("study", "calibration"),
    "studies/tradeoff": ("study", "tradeoff"),
    "studies/tradeoff_clearance": ("study", "tradeoff", "--clearance", "0.5"),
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
    "sweep_moving": _MOVING_SWEEP,
    "sweep_moving_curve": (*_MOVING_SWEEP, "--yaw-rate", "0.2"),
    "sweep_moving_rendered": (
        "sweep",
        "--scenario",
        "moving",
        "--fidelity",
        "rendered",
        "--seeds",
        "8",
        "--methods",
        "ovs",
        "pbvs",
        "ibvs",
    ),  # fmt: skip
    "tuning": ("tune", "--closed-loop", "--workers", "2"),
    "tuning_fov": (
        *_FOV_TUNING,
        "--tf",
        "4.0",
        "3.4",
        "2.8",
        "--training-seeds",
        "100",
        "101",
        "--trials",
        "96",
    ),
    "tuning_fov_clearance": (
        *_FOV_TUNING,
        "--clearance",
        "0.5",
        "--training-seeds",
        "100",
        "101",
        "102",
        "103",
        "--tf",
        *_PAPER_TF,
        "--trials",
        "224",
    ),
    "tuning_minibatch": (
        "tune",
        "--closed-loop",
        "--gradient",
        "unrolled",
        "--workers",
        "2",
        "--methods",
        "ovs",
        "pbvs",
        "ibvs",
        "--tuners",
        "gradient",
        "search",
        "cma",
        "--tf",
        *_PAPER_TF,
        "--training-seeds",
        *(str(s) for s in range(100, 132)),
        "--minibatch",
        "8",
        "--trials",
        "2808",
        "--tuner-trials",
        "gradient=128",
        "--batching",
        "map",
    ),
    "studies/noise_tuned": ("study", "noise", "--tuned", "docs/tuning_minibatch/parameters.json"),
    "studies/calibration_tuned": (
        "study",
        "calibration",
        "--tuned",
        "docs/tuning_minibatch/parameters.json",
    ),  # fmt: skip
}
"""Each committed folder (under ``docs/``) and the ``ovs`` arguments that produce it
(without ``--out``). ``iterations/*``: the rendered sweep with 4 seeds for each
warm re-plan budget, the evidence for the rendered loop's default
(``benchmarks/replan_iterations.py`` tabulates them). ``sweep_clearance`` and
``studies/tradeoff_clearance``: the default sweep and the trade-off study with a hard
0.5 m ground clearance in every plan, beside the paper's unconstrained ones.
``sweep_fov``: the ideal sweep with 32 seeds of OVS, PBVS and PBVS with a hard
field-of-view constraint (``pbvs-fov``). The car's
sweeps plan within its steering limit (``--control-bounds``). ``sweep_moving`` and
``sweep_moving_curve``: the moving-target sweep on the straight road and on the
0.2 rad/s turn; ``sweep_moving_rendered``: the straight road in rendered fidelity,
8 seeds per cell. ``tuning``: OVS, PBVS and IBVS tuned on closed-loop trials with one
budget (``parameters.json``), and the held-out ideal sweeps with their default and
tuned parameters; ``tuning_fov``: OVS against PBVS with the hard field of view,
each tuned on the loop as flown (unrolled, 2 real-time iterations per re-plan) by the
(1+1)-ES and CMA-ES, and their held-out sweeps; ``tuning_fov_clearance``: the same
with a hard 0.5 m ground clearance in every plan, trained on 4 seeds at all seven
speeds; ``tuning_minibatch``: OVS, PBVS and IBVS trained on the loop as flown over
32 seeds at all seven speeds in minibatches of 8, the gradient, the (1+1)-ES and
CMA-ES each with a budget by its cost (comparable wall times); ``studies/noise_tuned``
and ``studies/calibration_tuned``: the noise and calibration studies flying them
(after ``tuning_minibatch``, whose file they read)."""

HEADLINE = "sweep"
"""The result set whose table the README shows."""
README_MARKERS = ("<!-- results:sweep -->", "<!-- /results:sweep -->")
"""The README lines between which the headline table is written
(:func:`ovs_jax.experiments.figures.readme_with_headline`)."""


CLEARANCE = "sweep_clearance"
"""The result set beside :data:`HEADLINE` in the README's clearance table."""
CLEARANCE_MARKERS = ("<!-- results:clearance -->", "<!-- /results:clearance -->")
"""The README lines between which the side-by-side clearance table is written."""


def command(name: str, root="docs") -> list[str]:
    """The ``ovs`` arguments that regenerate result set ``name`` into ``root/name``
    (replacing what is there)."""
    if name not in RESULT_SETS:
        raise ValueError(f"no committed result set {name!r}; the sets: {sorted(RESULT_SETS)}")
    return [*RESULT_SETS[name], "--out", str(Path(root) / name), "--overwrite"]


_TABLE_SECTION = re.compile(
    r"(<!-- table:(?P<name>[\w/]+) -->\n)(?P<body>.*?)(<!-- /table:(?P=name) -->)", re.S
)


def page_with_tables(text: str, root) -> str:
    """``text`` (a docs page) with each section between ``<!-- table:SET -->`` and
    ``<!-- /table:SET -->`` replaced by the committed ``root/SET/table.md`` (its
    title line, if any, left out): the page shows the table its results wrote.

    Raises:
      ValueError: a marked set has no ``table.md``.
    """

    def body(match) -> str:
        path = Path(root) / match["name"] / "table.md"
        if not path.exists():
            raise ValueError(f"{path} does not exist (a <!-- table:{match['name']} --> section)")
        lines = path.read_text(encoding="utf-8").splitlines()
        if lines and lines[0].startswith("# "):
            lines = lines[1:]
        return match[1] + "\n".join(lines).strip("\n") + "\n" + match[4]

    return _TABLE_SECTION.sub(body, text)
