"""The Monte Carlo studies and `ovs study` (ovs_jax.experiments.studies).

Each study runs once at a tiny size (2 speeds, 2 seeds, one to three levels) in
batches of 4 trials with the options of the sweep tests, so that the compiled ideal
loop is shared with them (persistent compilation cache)."""

import json

import numpy as np
import pytest

from ovs_jax.cli import main
from ovs_jax.experiments.results import RESULT_FIELDS
from ovs_jax.experiments.studies import run_study, study_levels
from ovs_jax.experiments.sweep import SweepConfig
from ovs_jax.simulation.sensing import SensorErrors

STUDY_ARGS = ["--seeds", "2", "--tf", "3.0", "2.8", "--batch-size", "4", "--no-progress"]
STUDIES = {
    "noise": (["--levels", "0", "2"], 2, ("ovs", "pbvs", "ibvs")),
    "depth": (["--levels", "10"], 1, ("ovs", "pbvs", "ibvs")),
    "calibration": (
        ["--focal-errors", "5", "--principal-errors", "0", "--methods", "ovs", "ibvs"],
        3,
        ("ovs", "ibvs"),
    ),
    "tradeoff": (["--levels", "0", "0.01"], 2, ("ovs",)),
}
"""Per study: its extra arguments, number of levels and methods (small: every OVS or
PBVS batch of 4 trials runs ~40 re-plans)."""


@pytest.fixture(scope="module")
def study_dirs(tmp_path_factory):
    out = {}
    for name, (extra, _, _) in STUDIES.items():
        folder = tmp_path_factory.mktemp(name)
        assert main(["study", name, *STUDY_ARGS, *extra, "--out", str(folder)]) == 0
        out[name] = folder
    return out


@pytest.mark.parametrize("name", list(STUDIES))
def test_each_study_writes_its_files_and_fields(study_dirs, name):
    _, num_levels, methods = STUDIES[name]
    folder = study_dirs[name]
    figures = ["success_rate.png", "image_error.png"]
    if name == "tradeoff":
        figures += ["pareto_thrust.png", "pareto_torque.png"]
    for file in ["results.json", "table.md", *figures]:
        assert (folder / file).stat().st_size > 0, file
    doc = json.loads((folder / "results.json").read_text())
    assert doc["format"] == "ovs_jax.study-results/1" and doc["settings"]["study"] == name
    rows = doc["trials"]
    assert len(rows) == num_levels * 2 * len(methods) * 2
    assert {r["method"] for r in rows} == set(methods)
    assert len({r["level"] for r in rows}) == num_levels == len(doc["seconds"])
    for row in rows:
        assert set(RESULT_FIELDS) <= set(row)
        assert {"level", "level_value", "pixel_noise", "depth_noise", "focal_error"} <= set(row)
        assert row["t_f"] in (3.0, 2.8) and row["seed"] in (0, 1)
    table = (folder / "table.md").read_text()
    assert f"# {name} study" in table and "## Success rate, OVS" in table


def test_study_levels_carry_their_errors(study_dirs):
    rows = json.loads((study_dirs["calibration"] / "results.json").read_text())["trials"]
    assert {r["focal_error"] for r in rows} == {0.0, 0.05, -0.05}
    rows = json.loads((study_dirs["tradeoff"] / "results.json").read_text())["trials"]
    assert {r["image_weight"] for r in rows} == {0.0, 0.01}
    # H = 0 is PBVS: at t_f = 3 s the image term lowers the maximum error (Table I)
    for seed in (0, 1):
        pick = {
            r["image_weight"]: r["max_gt_pixel_error"]
            for r in rows
            if r["t_f"] == 3.0 and r["seed"] == seed
        }
        assert pick[0.01] < pick[0.0]


def test_zero_noise_changes_nothing_but_noise_does(study_dirs):
    rows = json.loads((study_dirs["noise"] / "results.json").read_text())["trials"]
    zero = {(r["method"], r["t_f"], r["seed"]): r for r in rows if r["pixel_noise"] == 0.0}
    noisy = {(r["method"], r["t_f"], r["seed"]): r for r in rows if r["pixel_noise"] == 2.0}
    diffs = [
        abs(zero[k]["avg_gt_pixel_error"] - noisy[k]["avg_gt_pixel_error"])
        for k in zero
        if not (zero[k]["failed"] or noisy[k]["failed"])
    ]
    assert diffs and max(diffs) > 1e-6  # the noise reaches the controllers


def test_a_study_resumes_and_refuses_to_overwrite_silently(study_dirs, capsys):
    folder = study_dirs["tradeoff"]
    args = ["study", "tradeoff", *STUDY_ARGS, "--levels", "0", "0.01", "--out", str(folder)]
    before = json.loads((folder / "results.json").read_text())["trials"]
    assert main(args) == 2
    assert "--resume" in capsys.readouterr().err
    assert main([*args, "--resume"]) == 0
    after = json.loads((folder / "results.json").read_text())["trials"]
    assert after == before


@pytest.mark.parametrize(
    "argv, message",
    [
        (["noise", "--levels", "-1"], ">= 0"),
        (["noise", "--levels", "nan"], "finite"),
        (["depth", "--levels", "inf"], "finite"),
        (["calibration", "--focal-errors", "100"], "invalid"),
        (["noise", "--focal-errors", "5"], "calibration"),
        (["tradeoff", "--methods", "pbvs"], "OVS only"),
    ],
)
def test_bad_levels_are_refused_before_any_trial(tmp_path, capsys, argv, message):
    out = tmp_path / "study"
    assert main(["study", *argv, "--out", str(out)]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_unknown_studies_are_refused():
    with pytest.raises(SystemExit) as exc:
        main(["study", "bogus"])
    assert exc.value.code == 2
    with pytest.raises(ValueError, match="unknown study"):
        run_study("bogus", "x")


def test_default_levels_are_the_documented_ones():
    assert [lv.value for lv in study_levels("noise")] == [0.0, 0.5, 1.0, 2.0, 4.0]
    assert [lv.value for lv in study_levels("depth")] == [0.0, 2.0, 5.0, 10.0]
    calib = [lv.key for lv in study_levels("calibration")]
    assert calib[0] == "exact" and len(calib) == 1 + 6 + 4
    tradeoff = [lv.value for lv in study_levels("tradeoff")]
    nonzero = [h for h in tradeoff if h > 0]
    assert len(tradeoff) >= 6 and max(nonzero) / min(nonzero) >= 1000
    assert np.isclose(tradeoff, 0.01).any()  # the paper's H


def test_ibvs_runs_for_the_quadrotor_in_mpc_mode_only():
    SweepConfig(fidelity="ideal", methods=("ovs", "pbvs", "ibvs"))
    for bad in ({"vehicle": "car"}, {"mode": "track"}):
        with pytest.raises(ValueError, match="ibvs runs for the quadrotor in mpc mode"):
            SweepConfig(methods=("ibvs",), **bad)
    with pytest.raises(ValueError, match="mpc mode"):
        SweepConfig(mode="track", errors=SensorErrors(pixel_noise=1.0))
    with pytest.raises(ValueError, match="image_weight"):
        SweepConfig(image_weight=-1.0)
