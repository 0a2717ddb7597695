"""The committed results stay true: the README's main job (rendered OVS and PBVS MPC
trials: render, features, RANSAC, goal pose, the compiled loop step, flight) does what
the README says of it, every committed rendered result reproduces one of its trials,
and the README's headline table is the committed sweep's.

The trials run as ``ovs sweep`` runs them, in worker processes each pinned to one
core before its first JAX computation: a rendered trial's last digits depend on the
size of XLA's thread pool (its partitioned reductions), and the closed loop amplifies
them over a flight, so a trial reproduces under the conditions its file was written
in. A re-run trial is compared with its stored row to 1e-6 relative — except an OVS
trial's, whose warm re-plans sum the image term in float32: XLA's float32 reductions
round differently on another x86-64 CPU and the closed loop amplifies that (measured
between two CPUs, same packages: PBVS's rendered 4 s trial equal to 1e-10, OVS's
1.6 % apart in average pixel error, one frame in duration, 8 mm in final position;
under the 0.5 m floor, OVS's RMS torque — a few torque transients of a constrained
flight — 67 % apart), so an OVS trial is held to :data:`OVS_TOLERANCE` (its outcome
exact, its RMS torque not compared). A change that
moves the results beyond these fails here until ``ovs regenerate`` has written them
again.
"""

import dataclasses
import json
import math
import re
from pathlib import Path

import pytest

from ovs_jax.experiments.committed import (
    CLEARANCE,
    CLEARANCE_MARKERS,
    HEADLINE,
    README_MARKERS,
)
from ovs_jax.experiments.figures import clearance_table, headline_table
from ovs_jax.experiments.parameters import load_parameters
from ovs_jax.experiments.sweep import SweepConfig, config_from_settings, run_sweep
from ovs_jax.experiments.tuning_report import held_out_table
from ovs_jax.runtime import available_cpus
from ovs_jax.simulation import SensorErrors

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
RENDERED_SETS = ("sweep", "sweep_track", "sweep_car_rendered", "studies/noise_rendered")
COMPARED = (
    "avg_pixel_error",
    "max_pixel_error",
    "avg_gt_pixel_error",
    "max_gt_pixel_error",
    "final_position_error",
    "duration",
    "failure_time",
)
RTOL = 1e-6
OVS_TOLERANCE = {"relative": 0.05, "position_m": 0.02, "time_s": 0.1 + 1e-9}
"""An OVS trial's re-run against its stored row (module doc): pixel errors and RMS
thrust to 5 % relative, the final position error to 2 cm, duration and failure
time to one re-plan period; whether it failed, exactly."""


def _load(name):
    return json.loads((DOCS / name / "results.json").read_text(encoding="utf-8"))


def _same_trial(row, stored):
    """``row`` (a re-run) agrees with ``stored`` (its committed row): to :data:`RTOL`,
    an OVS trial to :data:`OVS_TOLERANCE` (module doc)."""
    assert row["failed"] == stored["failed"], (row, stored)
    loose = stored["method"] == "ovs"
    rms = [k for k in stored if k.startswith("rms_") and not (loose and k == "rms_torque")]
    for field in (*COMPARED, *rms):
        a, b = row[field], stored[field]
        assert (a is None) == (b is None), field
        if a is None:
            continue
        if not loose:
            assert math.isclose(a, b, rel_tol=RTOL, abs_tol=1e-9), (field, a, b)
        elif field in ("duration", "failure_time"):
            assert abs(a - b) <= OVS_TOLERANCE["time_s"], (field, a, b)
        elif field == "final_position_error":
            assert abs(a - b) <= OVS_TOLERANCE["position_m"], (field, a, b)
        else:
            assert math.isclose(a, b, rel_tol=OVS_TOLERANCE["relative"]), (field, a, b)


def _run(config, out):
    """The trials of ``config`` as ``ovs sweep`` runs them (two worker processes, each
    pinned to a core; in this process on a one-core machine): their result rows by
    ``(method, t_f, seed)``."""
    config = dataclasses.replace(config, workers=min(2, len(available_cpus())))
    rows = run_sweep(config, out, progress=False)
    return {(r["method"], r["t_f"], r["seed"]): r for r in rows}


def _cheapest(rows):
    """The trial that flies the fewest frames (an early failure, or the shortest)."""
    return min(rows, key=lambda r: (r["duration"], r["method"], r["t_f"], r["seed"]))


def _config(name, doc, row):
    """The sweep configuration of one committed trial (a sweep's or a study's)."""
    trial = dict(final_times=(row["t_f"],), methods=(row["method"],), seeds=row["seed"] + 1)
    if name.startswith("studies/"):
        errors = SensorErrors(
            **{k: row[k] for k in ("pixel_noise", "depth_noise", "focal_error", "principal_error")}
        )
        return SweepConfig(
            fidelity=doc["settings"]["fidelity"],
            errors=errors,
            image_weight=row["image_weight"],
            **trial,
        )
    return config_from_settings(doc["settings"], **trial)


def _readme_block(markers) -> str:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    start, end = markers
    return text[text.index(start) + len(start) : text.index(end)].strip()


def test_the_readme_headline_table_is_the_committed_sweep():
    assert _readme_block(README_MARKERS) == headline_table(DOCS / HEADLINE / "results.json")


def test_the_readme_clearance_table_is_the_committed_sweeps():
    want = clearance_table(DOCS / HEADLINE / "results.json", DOCS / CLEARANCE / "results.json")
    assert _readme_block(CLEARANCE_MARKERS) == want


def test_the_committed_clearance_sweep_keeps_its_floor(tmp_path):
    """Every flown path of the constrained sweep stays above the 0.5 m floor (less 1 cm
    of tracking error under the force noise), and its slowest OVS trial, where the
    floor is active, reproduces."""
    doc = _load(CLEARANCE)
    height = doc["settings"]["options"]["constraints"][0]["height"]
    assert height >= 0.5
    flown = [r for r in doc["trials"] if not r["failed"]]
    assert flown and min(r["min_altitude"] for r in flown) >= height - 0.01
    stored = {(r["method"], r["t_f"]): r for r in doc["trials"]}
    free = {(r["method"], r["t_f"]): r for r in _load(HEADLINE)["trials"]}
    assert free["ovs", 4.0]["min_altitude"] < height  # without it, OVS dips below
    config = config_from_settings(doc["settings"], final_times=(4.0,), methods=("ovs",), seeds=1)
    row = _run(config, tmp_path / "clearance")["ovs", 4.0, 0]
    assert row["min_altitude"] >= height - 0.01
    _same_trial(row, stored["ovs", 4.0])


@pytest.mark.parametrize(
    "name", ("sweep", "sweep_clearance", "sweep_track", "sweep_car", "sweep_car_rendered")
)
def test_committed_results_name_the_code_that_wrote_them(name):
    info = _load(name)["provenance"]
    assert info["package"] == "ovs_jax" and info["version"]
    assert re.fullmatch(r"[0-9a-f]{40}", info["commit"]) and info["dirty"] is False
    assert f"at commit {info['commit'][:7]}." in (DOCS / name / "table.md").read_text()


def test_the_main_run_flies_as_the_readme_says(tmp_path):
    """Rendered MPC trials of the default sweep (the README's main job): at 2.06 m/s
    both methods reach the goal and OVS's image error is below PBVS's; at 2.95 m/s PBVS
    loses its features and fails while OVS arrives. Each trial is the committed one."""
    doc = _load("sweep")
    stored = {(r["method"], r["t_f"]): r for r in doc["trials"] if r["seed"] == 0}
    config = config_from_settings(doc["settings"], final_times=(4.0, 2.8), seeds=1)
    rows = {key[:2]: row for key, row in _run(config, tmp_path / "sweep").items()}
    assert set(rows) == {(m, t) for m in ("ovs", "pbvs") for t in (4.0, 2.8)}
    for key in (("ovs", 4.0), ("pbvs", 4.0), ("ovs", 2.8)):
        assert not rows[key]["failed"]
        assert rows[key]["final_position_error"] < config.options.goal_tolerance + 0.05
    assert rows["ovs", 4.0]["avg_pixel_error"] < rows["pbvs", 4.0]["avg_pixel_error"]
    assert rows["ovs", 4.0]["max_pixel_error"] < rows["pbvs", 4.0]["max_pixel_error"]
    assert rows["pbvs", 2.8]["failed"] and rows["pbvs", 2.8]["failure_time"] < 1.0
    for key, row in rows.items():
        _same_trial(row, stored[key])


@pytest.mark.parametrize("name", [n for n in RENDERED_SETS if n != "sweep"])
def test_a_committed_rendered_trial_reproduces(name, tmp_path):
    doc = _load(name)
    stored = _cheapest(doc["trials"])
    config = _config(name, doc, stored)
    assert config.fidelity == "rendered"
    rows = _run(config, tmp_path / "trial")
    _same_trial(rows[stored["method"], stored["t_f"], stored["seed"]], stored)


@pytest.mark.parametrize(
    "name, methods",
    [
        ("tuning", {"ovs", "pbvs", "ibvs"}),
        ("tuning_fov", {"ovs", "pbvs-fov"}),
        ("tuning_fov_clearance", {"ovs", "pbvs-fov"}),
        ("tuning_minibatch", {"ovs", "pbvs", "ibvs"}),
    ],
)
def test_the_committed_tuning_is_its_results_with_one_budget(name, methods):
    """The committed tunings: the table is the held-out sweeps' results, every
    method and tuner spent its stated budget (the (1+1)-ES, two evaluations a step,
    within one step of it; with minibatches each tuner also scored θ = 0 and its
    result on the whole pool), the training seeds are not held-out seeds, and the
    tuned sweep flew the file's parameters."""
    root = DOCS / name
    doc = json.loads((root / "parameters.json").read_text(encoding="utf-8"))
    summary = doc["tuning"]
    default, tuned = _load(f"{name}/default")["trials"], _load(f"{name}/tuned")["trials"]
    assert (root / "table.md").read_text(encoding="utf-8") == held_out_table(
        default, tuned, summary
    )
    pool = len(summary["training_final_times"]) * len(summary["training_seeds"])
    size = summary.get("minibatch") or pool
    rescored = 2 * pool if summary.get("minibatch") else 0
    own = summary.get("tuner_budgets", {})
    for entry in summary["methods"].values():
        for tuner, run in entry["tuners"].items():
            budget = own.get(tuner, summary["budget"])
            assert budget - 2 * size < run["evaluations"] - rescored <= budget, (tuner, run)
    held_out = {r["seed"] for r in default}
    assert held_out == set(range(32)) and not held_out & set(summary["training_seeds"])
    params = load_parameters(root / "parameters.json")
    assert set(params) == methods
    assert _load(f"{name}/tuned")["settings"]["tuned_parameters"] == doc["methods"]
