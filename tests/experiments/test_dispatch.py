"""Tasks on worker processes (ovs_jax.experiments.dispatch) and the one-writer results
file (ResultStore): outcomes come back once each, a task that raises or kills its
worker is reported and the rest go on, and a driver killed at random moments loses and
repeats nothing when resumed. The tasks are cheap stand-ins for trials
(dispatch_tasks.py); the real sweep on workers is in test_sweep.py."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from dispatch_tasks import square, trial_row

from ovs_jax.experiments.dispatch import WORKER_DIED, run_tasks
from ovs_jax.experiments.results import ResultStore, load_results_file

HERE = Path(__file__).parent


@pytest.mark.parametrize("workers", [1, 2])
def test_every_task_comes_back_once_and_errors_are_reported(workers):
    tasks = [0, 1, 2, 3, 4] + ([5, 6, 7] if workers > 1 else [6])  # 5 kills its process
    outcomes = list(run_tasks(square, tasks, workers=workers))
    assert sorted(o.task for o in outcomes) == sorted(tasks)
    by_task = {o.task: o for o in outcomes}
    for t in tasks:
        if t == 3:
            assert not by_task[t].ok and "RuntimeError: task 3 is bad" in by_task[t].error
            assert "Traceback" in by_task[t].error
        elif t == 5:
            assert not by_task[t].ok and by_task[t].error == WORKER_DIED
        else:
            assert by_task[t].ok and by_task[t].value == t * t


def test_workers_are_pinned_to_their_own_cores():
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < 2:
        pytest.skip("needs 2 CPUs")
    outcomes = list(run_tasks(_affinity, range(6), workers=2, setup=_pin))
    seen = {tuple(o.value) for o in outcomes}
    assert all(len(s) == 1 for s in seen), seen
    assert seen <= {(c,) for c in cpus[:2]}


def _affinity(_):
    time.sleep(0.05)
    return sorted(os.sched_getaffinity(0))


def _pin(cpu):
    os.sched_setaffinity(0, {cpu})


def _trials(n):
    return [("ovs", 3.0, s) for s in range(n)]


def _store(path, n, **kw):
    kw.setdefault("resume", False)
    kw.setdefault("overwrite", False)
    return ResultStore(path, _trials(n), "ideal", "mpc", {"toy": 1}, **kw)


def test_an_existing_results_file_is_never_replaced_silently(tmp_path):
    path = tmp_path / "results.json"
    store = _store(path, 2)
    store.add(trial_row(("ovs", 3.0, 0)))
    before = path.read_bytes()
    with pytest.raises(ValueError, match="--resume.*--overwrite"):
        _store(path, 2)
    with pytest.raises(ValueError, match="other settings.*toy"):
        ResultStore(path, _trials(2), "ideal", "mpc", {"toy": 2}, resume=True, overwrite=False)
    assert path.read_bytes() == before
    assert [t[2] for t in _store(path, 2, resume=True).todo()] == [1]
    assert _store(path, 2, overwrite=True).todo() == _trials(2)


@pytest.mark.parametrize(
    "edit",
    [
        lambda text: text[: len(text) // 2],  # truncated
        lambda text: text.replace('"avg_pixel_error": 0.0', '"avg_pixel_error": 0.1'),
        lambda text: text.replace('"seed": 1', '"seed": 7'),
    ],
    ids=["truncated", "value-edited", "seed-edited"],
)
def test_a_damaged_or_edited_results_file_is_refused_and_kept(tmp_path, edit):
    path = tmp_path / "results.json"
    store = _store(path, 3)
    for s in range(2):
        store.add(trial_row(("ovs", 3.0, s)))
    text = path.read_text()
    edited = edit(text)
    assert edited != text
    path.write_text(edited)
    with pytest.raises(ValueError, match=str(path)):
        _store(path, 3, resume=True)
    assert path.read_text() == edited


def test_errors_are_kept_with_their_traceback_and_run_again_on_resume(tmp_path):
    path = tmp_path / "results.json"
    store = _store(path, 2)
    store.add(trial_row(("ovs", 3.0, 0)))
    store.add_error("ovs", 3.0, 1, "Traceback ...\nRuntimeError: boom")
    loaded = load_results_file(path)
    (entry,) = loaded.errors.values()
    assert entry["error"].endswith("RuntimeError: boom") and entry["seed"] == 1
    resumed = _store(path, 2, resume=True)
    assert [t[2] for t in resumed.todo()] == [1]
    resumed.add(trial_row(("ovs", 3.0, 1)))
    assert not load_results_file(path).errors


def test_killed_driver_resumes_without_losing_or_repeating_a_trial(tmp_path):
    """SIGKILL the driver (2 workers) at 20 random moments, each followed by a resume;
    the next run must start none of the trials the file held at the kill, the file is
    always loadable, and in the end every trial is there exactly once."""
    rng = np.random.default_rng(0)
    n, runs = 40, 0
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(HERE), *sys.path])}
    kills = sweeps = 0
    out = None
    while True:
        if out is None:  # a new sweep
            sweeps += 1
            out = tmp_path / f"sweep{sweeps}"
            out.mkdir()
            done_at_kill: set = set()
        path = out / "results.json"
        runs += 1  # each run its own log: a killed run's orphaned workers may still write
        log, err = tmp_path / f"started{runs}.log", tmp_path / f"stderr{runs}.txt"
        log.write_text("")
        cmd = [sys.executable, str(HERE / "dispatch_driver.py"), str(out), str(log), str(n), "2"]
        with open(err, "w") as stderr:
            proc = subprocess.Popen(cmd, env=env, stderr=stderr)
            try:
                proc.wait(timeout=None if kills >= 20 else float(rng.uniform(0.2, 1.2)))
            except subprocess.TimeoutExpired:
                proc.send_signal(signal.SIGKILL)
                proc.wait()
        started = [int(line.split()[1]) for line in log.read_text().splitlines()]
        assert not set(started) & done_at_kill, "a finished trial was run again"
        if proc.returncode == 0:
            rows = json.loads(path.read_text())["trials"]
            assert [r["seed"] for r in rows] == list(range(n))  # each once, none lost
            assert all(r == trial_row(("ovs", 3.0, r["seed"])) for r in rows)
            assert sorted(k[2] for k in load_results_file(path).done) == list(range(n))
            if kills >= 20:
                break
            out = None
            continue
        assert proc.returncode == -signal.SIGKILL, err.read_text()
        kills += 1
        done_at_kill = {k[2] for k in load_results_file(path).done} if path.exists() else set()


def test_the_dispatcher_and_the_results_file_import_no_jax():
    """A worker process unpickles its task function from these modules: they must not
    pull in JAX (the worker pins its core first, then prepares JAX itself)."""
    code = (
        "import sys, ovs_jax.experiments.dispatch, ovs_jax.experiments.results; "
        "assert 'jax' not in sys.modules"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
