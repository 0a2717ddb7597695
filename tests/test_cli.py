import importlib.metadata
import json
import os
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest

from ovs_jax.cli import build_parser, main
from ovs_jax.experiments.results import results_document


def test_ovs_render_writes_view_and_depth(tmp_path):
    out = tmp_path / "view.png"
    assert main(["render", "--position", "8", "2", "2", "--yaw", "0", "--out", str(out)]) == 0
    img = cv2.imread(str(out))
    assert img.shape == (480, 640, 3) and img.std() > 10
    assert (tmp_path / "view_depth.png").is_file()
    depth = np.load(tmp_path / "view_depth.npy")
    assert depth.shape == (480, 640) and np.isfinite(depth).mean() > 0.9


def test_ovs_demo_prints_both_plans(capsys):
    assert main(["demo", "--rows", "3"]) == 0
    out = capsys.readouterr().out
    assert "OVS: CONVERGED" in out and "PBVS: CONVERGED" in out


def test_ovs_version(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--version"])
    assert exit_info.value.code == 0
    assert capsys.readouterr().out.strip() == f"ovs {importlib.metadata.version('ovs_jax')}"


def _one_line_error(capsys, argv, match):
    """``ovs argv`` fails with exit status 2 and one ``ovs: error:`` line, no traceback."""
    try:
        status = main(argv)
    except SystemExit as exc:  # argparse's usage errors
        status = exc.code
    err = capsys.readouterr().err
    assert status == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("ovs: error: "), err
    assert match in lines[0], lines[0]
    return lines[0]


@pytest.mark.parametrize(
    "argv, match",
    [
        (["demo", "--tf", "-1"], "--tf"),
        (["demo", "--features", "0"], "--features"),
        (["sweep", "--seeds", "0"], "--seeds"),
        (["sweep", "--devices", "two"], "--devices"),
        (["sweep", "--devices", "0"], "--devices"),
        (["sweep", "--devices", "64"], "devices must be"),
        (["sweep", "--max-features", "-1"], "--max-features"),
        (["sweep", "--noise", "-1"], "force_noise_std"),
        (["sweep", "--tf", "nan"], "--tf"),
        (["sweep", "--scenario", "moving", "--vehicle", "car"], "flies the quadrotor"),
        (["sweep", "--scenario", "moving", "--speeds", "40"], "leaves the scene"),
        (["sweep", "--speeds", "1"], "belong to --scenario moving"),
        (["sweep", "--tuned", "absent.json", "--fidelity", "ideal"], "no tuned-parameters file"),
        (["sweep", "--tuned", "absent.json"], "ideal mpc sweep"),
        (["sweep", "--scenario", "moving", "--tuned", "absent.json"], "--tuned"),
        (["tune", "--closed-loop", "--training-seeds", "3"], "overlap the held-out"),
        (["tune", "--closed-loop", "--trials", "3"], "multiple of the 2 training trials"),
        (["tune", "--closed-loop", "--minibatch", "3"], "must divide the 2 training trials"),
        (["tune", "--closed-loop", "--methods", "lqr"], "invalid choice: 'lqr'"),
        (["tune", "--closed-loop", "--tuners", "cma", "cma"], "tuners must be distinct"),
        (["tune", "--closed-loop", "--tuner-trials", "cma=32"], "tuners that run"),
        (["tune", "--closed-loop", "--tuner-trials", "search=3"], "search's budget (3) must"),
        (["tune", "--closed-loop", "--tuner-trials", "search"], "TUNER=N"),
        (["tune", "--tuners", "cma"], "--tuners"),
        (["fly", "--mavlink", "udpout:127.0.0.1:1", "--clearance", "3"], "goal is at z = 2"),
        (["render", "--out", "view.xyz"], "cannot write this image format"),
        (["render", "--scene", "absent.json"], "scene file not found"),
        ([], "COMMAND"),
    ],
)
def test_bad_arguments_get_one_line(capsys, tmp_path, monkeypatch, argv, match):
    monkeypatch.chdir(tmp_path)
    _one_line_error(capsys, argv + (["--out", "out"] if argv[:1] == ["sweep"] else []), match)


def test_scene_and_output_errors_get_one_line(capsys, tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"textures": {"t": {"file": "/etc/hostname"}}, "quads": []}))
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    for argv, match in (
        (["render", "--scene", str(bad)], "the scene has no 'quads'"),
        (["sweep", "--scene", str(bad), "--out", str(tmp_path / "s")], "the scene has no"),
        (["sweep", "--out", str(a_file)], "is a file"),
        (["render", "--out", str(a_file / "view.png")], "cannot create its folder"),
    ):
        _one_line_error(capsys, argv, match)
    with pytest.raises(ValueError, match="is a file"):  # --debug: the exception itself
        main(["--debug", "sweep", "--out", str(a_file)])


@pytest.mark.parametrize(
    "content, match",
    [
        ('{"trials": [{"method": "ovs"', "not a readable results file"),
        (json.dumps(results_document([{"method": "ovs", "t_f": 3.0}])), "trial 0 is incomplete"),
        ('{"rows": []}', "not a results file"),
        ('{"trials": []}', "not a results file of this version"),
    ],
)
def test_resume_refuses_a_damaged_results_file_and_changes_nothing(
    capsys, tmp_path, content, match
):
    (tmp_path / "results.json").write_text(content)
    line = _one_line_error(capsys, ["sweep", "--resume", "--out", str(tmp_path)], match)
    assert "results.json" in line
    assert (tmp_path / "results.json").read_text() == content
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results.json"]


def test_a_sweep_refuses_to_replace_results_without_resume_or_overwrite(capsys, tmp_path):
    content = json.dumps(results_document([]))
    (tmp_path / "results.json").write_text(content)
    _one_line_error(capsys, ["sweep", "--out", str(tmp_path)], "exists: resume")
    assert (tmp_path / "results.json").read_text() == content


def test_render_with_nothing_in_view(capsys, tmp_path):
    """``ovs render --pitch -80`` wrote its files, then failed on an empty reduction."""
    out = tmp_path / "sky.png"
    assert main(["render", "--pitch", "-80", "--out", str(out)]) == 0
    assert "nothing in view" in capsys.readouterr().out
    assert np.isinf(np.load(tmp_path / "sky_depth.npy")).all()


def test_every_option_has_help():
    parser = build_parser()
    subparsers = next(a for a in parser._actions if a.dest == "command").choices
    missing = [
        f"{name} {'/'.join(action.option_strings)}"
        for name, sub in [("ovs", parser), *subparsers.items()]
        for action in sub._actions
        if action.option_strings and not action.help
    ]
    assert not missing, missing


@pytest.mark.parametrize("delay", [1.5, 6.0])  # after the handler is in, while JAX loads; later
def test_ctrl_c_exits_130_at_once_while_loading_or_compiling(tmp_path, delay):
    """SIGINT while a sweep compiled took ~1 minute to act, then the process died with
    SIGSEGV; one while JAX imported was swallowed (the sweep ran to its end)."""
    cmd = [sys.executable, "-m", "ovs_jax.cli", "sweep", "--fidelity", "ideal"]
    cmd += ["--tf", "3", "--seeds", "1", "--out", str(tmp_path)]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True, env={**os.environ})
    time.sleep(delay)
    sent = time.monotonic()
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert time.monotonic() - sent < 5.0
    assert proc.returncode == 130, err[-2000:]
    assert "ovs: interrupted" in err and "Traceback" not in err


@pytest.mark.parametrize(
    "argv, trials, expected",
    [
        (["--workers", "3"], 14, 3),
        ([], 1, 1),  # one trial: no worker process
        (["--fidelity", "ideal"], 14, 1),
        (["--rerun", "x.rrd"], 14, 1),
        ([], 14, min(len(os.sched_getaffinity(0)), 14)),
    ],
)
def test_workers_auto_is_one_per_core_for_rendered_trials(argv, trials, expected):
    from ovs_jax.experiments.plans import sweep_workers as _sweep_workers

    assert _sweep_workers(build_parser().parse_args(["sweep", *argv]), trials) == expected


def test_bad_workers_and_cluster_get_one_line(capsys, tmp_path):
    _one_line_error(capsys, ["sweep", "--workers", "0", "--out", str(tmp_path)], "--workers")
    _one_line_error(capsys, ["sweep", "--workers", "many", "--out", str(tmp_path)], "--workers")
    _one_line_error(capsys, ["sweep", "--cluster", " ", "--out", str(tmp_path)], "cluster")
