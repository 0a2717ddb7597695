"""No result lost, no failure called success: result folders are claimed before any
work (ovs_jax.experiments.folders), trials that raised make the command exit 1, and the
remaining bad inputs get one line. No trial flies here (the runners are stubbed where a
run is needed)."""

import json
import sys
import time

import numpy as np
import pytest

from ovs_jax.cli import main
from ovs_jax.experiments import sweep as sweep_module
from ovs_jax.experiments.folders import check_writable_folder, claim_result_folder
from ovs_jax.experiments.parameters import check_tuned_sweep
from ovs_jax.experiments.results import ResultStore, load_results_file, results_document
from ovs_jax.vehicles.loading import load_vehicle


def _write(path, doc):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc))


def _error_line(capsys, argv, status=2):
    code = main(argv)
    err = capsys.readouterr().err
    assert code == status, err
    assert "Traceback" not in err, err
    return err.strip().splitlines()


def test_a_folder_of_another_kind_is_refused_and_left_as_it_is(tmp_path, capsys):
    """A moving sweep into a paper sweep's folder, with and without --resume."""
    sweep_dir = tmp_path / "sweep"
    doc = results_document([], settings={"vehicle": "quadrotor", "plan": {}})
    _write(sweep_dir / "results.json", doc)
    (sweep_dir / "trajectories.png").write_bytes(b"png")
    before = sorted(p.name for p in sweep_dir.iterdir())
    base = ["sweep", "--scenario", "moving", "--fidelity", "ideal", "--out", str(sweep_dir)]
    (line,) = _error_line(capsys, base)
    assert "exists: resume" in line
    (line,) = _error_line(capsys, [*base, "--resume"])
    assert "not a moving-sweep" in line
    assert sorted(p.name for p in sweep_dir.iterdir()) == before


def test_resume_continues_only_the_same_experiment(tmp_path):
    """A study of another name or another seed count is not resumed into."""
    settings = {"study": "noise", "seeds": 2, "plan": {"seeds": 2}}
    _write(tmp_path / "results.json", {"format": "ovs_jax.study-results/1", "settings": settings})
    claim = claim_result_folder(tmp_path, "study", settings, resume=True, overwrite=False)
    assert claim.resumed
    for other in ({**settings, "study": "depth"}, {**settings, "seeds": 1}):
        with pytest.raises(ValueError, match="other settings") as info:
            claim_result_folder(tmp_path, "study", other, resume=True, overwrite=False)
        assert "there" in str(info.value) and "here" in str(info.value)
    with pytest.raises(ValueError, match="not a sweep"):
        claim_result_folder(tmp_path, "sweep", settings, resume=True, overwrite=False)


def test_overwrite_removes_the_earlier_sets_files_and_nothing_else(tmp_path):
    _write(tmp_path / "results.json", results_document([], settings={"plan": {}}))
    for name in ("table.md", "trajectories.png", "notes.txt"):
        (tmp_path / name).write_text("x")
    for folder in ("tracks", "default"):  # the sweep's tracks; a folder of the user's
        (tmp_path / folder).mkdir()
        (tmp_path / folder / "a.npz").write_bytes(b"")
    claim_result_folder(tmp_path, "moving-sweep", {}, resume=False, overwrite=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["default", "notes.txt"]


def test_an_unwritable_output_is_refused_before_any_work(tmp_path, capsys):
    with pytest.raises(OSError, match="--out /proc/nope: cannot write"):
        check_writable_folder("/proc/nope")
    assert not (tmp_path / "x").exists()
    check_writable_folder(tmp_path / "x" / "y")
    assert not (tmp_path / "x").exists()  # the probe leaves nothing behind
    started = time.perf_counter()
    (line,) = _error_line(capsys, ["tune", "--closed-loop", "--out", "/proc/nope"])
    assert "cannot write" in line and time.perf_counter() - started < 10


def test_a_store_records_its_kind_and_completion(tmp_path):
    store = ResultStore(
        tmp_path / "results.json", [("ovs", 3.0, 0)], "ideal", "mpc", {"x": 1},
        resume=False, overwrite=False, kind="sweep", execution={"workers": 2},
    )  # fmt: skip
    store.save()
    loaded = load_results_file(tmp_path / "results.json")
    assert loaded.kind == "sweep" and not loaded.complete
    store.finish()
    assert load_results_file(tmp_path / "results.json").complete
    doc = json.loads((tmp_path / "results.json").read_text())
    assert doc["execution"] == {"workers": 2}


def test_trials_that_raised_exit_1_with_each_error_on_stderr(tmp_path, capsys, monkeypatch):
    """The trials' errors, not a success: exit status 1, each error's line on stderr,
    no table or figures for a run without any finished trial, the errors kept in
    results.json for --resume."""

    def failing(config, trials, observers=None):
        raise RuntimeError("MinAltitude needs a vehicle with an altitude flat output")

    monkeypatch.setattr(sweep_module, "run_sweep_task", failing)
    monkeypatch.setattr(sweep_module, "_setting", lambda config: None)
    out = tmp_path / "s"
    argv = ["sweep", "--fidelity", "ideal", "--tf", "3", "--no-progress", "--out", str(out)]
    lines = _error_line(capsys, argv, status=1)
    failed = [ln for ln in lines if ln.startswith("ovs: trial failed: ")]
    assert len(failed) == 2 and all("altitude flat output" in ln for ln in failed)
    assert sorted(p.name for p in out.iterdir()) == ["results.json", "tracks"]
    assert len(load_results_file(out / "results.json").errors) == 2


def test_an_empty_final_time_is_one_line():
    from ovs_jax.experiments.problems import facade_problem
    from ovs_jax.planning.optimize import optimize_trajectory

    args = facade_problem(10, 0).arguments()
    with pytest.raises(ValueError, match="t_f is empty"):
        optimize_trajectory(*args[:5], np.array([]))


def test_field_of_view_above_the_feature_count_is_refused():
    from ovs_jax.experiments.problems import facade_problem
    from ovs_jax.planning.field_of_view import FieldOfView
    from ovs_jax.planning.optimize import plan_arguments, prepare

    args = facade_problem(20, 0).arguments()
    with pytest.raises(ValueError, match="min_features = 1000 but the problem has 20"):
        prepare(*plan_arguments(*args, constraints=(FieldOfView(min_features=1000),)))


@pytest.mark.parametrize(
    "doc, match",
    [
        ([1, 2], "version-1"),
        ({"version": 1, "methods": [1]}, '"methods" must be an object'),
        ({"version": 1, "methods": {"ovs": 3}}, "neither weights nor gains"),
        ({"version": 1, "methods": {"ovs": {"gains": {}}}}, "needs weights"),
        ({"version": 1, "methods": {"ovs": {"weights": {"nope": 1}}}}, "bad weights"),
        ({"version": 1, "methods": {}, "tuning": {"vehicle": "car"}}, "tuned for vehicle"),
        ({"version": 1, "methods": {}}, "no tuned parameters for ovs"),
    ],
)
def test_a_tuned_file_of_the_wrong_shape_is_one_line(tmp_path, doc, match):
    path = tmp_path / "parameters.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=match):
        check_tuned_sweep(path, "quadrotor", "ideal", "mpc", ("ovs",))


@pytest.mark.parametrize(
    "source, spec, match",
    [
        ("def broken(:\n", "m_syntax:V", "syntax error at .*m_syntax.py, line 1"),
        ("import not_a_module_anywhere\n", "m_import:V", "ModuleNotFoundError"),
        ("V = 3\n", "m_int:V", "is a int, not a class"),
        ("\n", "m_none:V", "has no class 'V'"),
    ],
)
def test_a_vehicle_module_that_does_not_load_is_one_line(
    tmp_path, monkeypatch, source, spec, match
):
    module = spec.partition(":")[0]
    (tmp_path / f"{module}.py").write_text(source)
    monkeypatch.syspath_prepend(str(tmp_path))
    sys.modules.pop(module, None)
    with pytest.raises(ValueError, match=match) as info:
        load_vehicle(spec)
    assert "\n" not in str(info.value)


def test_a_study_resumes_only_itself_through_the_command_line(tmp_path, capsys):
    """``ovs study depth --resume`` into a noise study's folder, and ``--seeds 1`` into
    a 2-seed study, are refused before any trial and leave the file as it is."""
    from ovs_jax.cli import build_parser
    from ovs_jax.experiments.plans import plan

    out = tmp_path / "noise"
    noise = plan(build_parser().parse_args(["study", "noise", "--seeds", "2"]))
    _write(out / "results.json", {"format": "ovs_jax.study-results/1", "kind": "study",
                                  "settings": noise.settings, "trials": []})  # fmt: skip
    before = (out / "results.json").read_text()
    for argv, differing in (
        (["study", "depth", "--seeds", "2"], "study: 'noise' there, 'depth' here"),
        (["study", "noise", "--seeds", "1"], "seeds: 2 there, 1 here"),
    ):
        (line,) = _error_line(capsys, [*argv, "--resume", "--out", str(out)])
        assert differing in line, line
    assert (out / "results.json").read_text() == before
