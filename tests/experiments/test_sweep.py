"""The speed sweep and the `ovs sweep` command (ovs_jax.experiments.sweep).

One ideal-fidelity sweep (2 speeds × 2 methods × 2 seeds, batches of 4 trials) is
run once per module and shared; the resumed sweep reuses its compiled function
(same batch size, scan length and options).
"""

import dataclasses
import json

import numpy as np
import pytest

from ovs_jax.cli import main
from ovs_jax.experiments.results import RESULT_FIELDS
from ovs_jax.experiments.sweep import SweepConfig, run_sweep

SWEEP_ARGS = ["--fidelity", "ideal", "--seeds", "2", "--tf", "3.0", "2.8", "--batch-size", "4"]


@pytest.fixture(scope="module")
def sweep_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep")
    assert main(["sweep", *SWEEP_ARGS, "--out", str(out), "--no-progress"]) == 0
    return out


@pytest.fixture(scope="module")
def sweep_rows(sweep_dir):
    return json.loads((sweep_dir / "results.json").read_text())["trials"]


def _config():
    return SweepConfig(fidelity="ideal", final_times=(3.0, 2.8), seeds=2, batch_size=4)


def test_sweep_writes_all_files_with_documented_fields(sweep_dir, sweep_rows):
    for name in ("results.json", "table.md", "image_error.png", "trajectories.png"):
        assert (sweep_dir / name).stat().st_size > 0, name
    assert len(sweep_rows) == 8
    for row in sweep_rows:
        assert set(RESULT_FIELDS) <= set(row)
        assert row["fidelity"] == "ideal" and row["method"] in ("ovs", "pbvs")
        assert row["s_nom"] == pytest.approx(np.hypot(8.0, 2.0) / row["t_f"])
        if row["failed"]:
            assert row["failure_time"] is not None and row["failure_time"] >= 0
        else:
            assert row["failure_time"] is None
            assert row["final_position_error"] < 0.3
    assert {(r["method"], r["t_f"], r["seed"]) for r in sweep_rows} == {
        (m, t, s) for m in ("ovs", "pbvs") for t in (3.0, 2.8) for s in (0, 1)
    }
    table = (sweep_dir / "table.md").read_text()
    assert "| 3.0 | 2.75 |" in table and "OVS" in table and "PBVS" in table


def test_ovs_keeps_features_closer_than_pbvs(sweep_rows):
    """Integration: at t_f = 3 s both complete, OVS's max ground-truth error is lower
    (and it spends more thrust, as in the paper's Table II)."""
    for seed in (0, 1):
        ovs, pbvs = (
            next(r for r in sweep_rows if (r["method"], r["t_f"], r["seed"]) == (m, 3.0, seed))
            for m in ("ovs", "pbvs")
        )
        assert not ovs["failed"] and not pbvs["failed"]
        assert ovs["max_gt_pixel_error"] < pbvs["max_gt_pixel_error"]
        assert ovs["avg_gt_pixel_error"] < pbvs["avg_gt_pixel_error"]
        assert ovs["rms_thrust"] > pbvs["rms_thrust"]


def test_killed_then_resumed_sweep_matches_uninterrupted(tmp_path, sweep_rows):
    seen = []

    def interrupt(row):
        seen.append(row)
        if len(seen) == 4:  # the first batch is written; die before the second
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_sweep(_config(), tmp_path, progress=False, on_trial=interrupt)
    partial = json.loads((tmp_path / "results.json").read_text())["trials"]
    assert len(partial) == 4
    rows = run_sweep(_config(), tmp_path, resume=True, progress=False)
    assert len(rows) == 8
    key = lambda r: (r["method"], r["t_f"], r["seed"])  # noqa: E731
    ref = {key(r): r for r in sweep_rows}
    for row in rows:
        for field in RESULT_FIELDS:
            a, b = row[field], ref[key(row)][field]
            if isinstance(a, float):
                assert a == pytest.approx(b, rel=1e-9, abs=1e-12), field
            else:
                assert a == b, field


def test_trials_on_a_local_dask_cluster_match_the_serial_sweep(tmp_path, sweep_rows):
    """The same trials on a local Dask cluster of 2 worker processes (one batch each)
    give the same rows as in one process (each trial depends on its seed only); the
    workers load the module sweep's compiled program from the persistent cache. (Local
    worker processes, --workers, run the same task function: test_dispatch tests that
    executor, benchmarks/sweep.py compares rendered sweeps trial by trial.)"""
    config = dataclasses.replace(_config(), workers=2, cluster="local")
    rows = run_sweep(config, tmp_path, progress=False)
    key = lambda r: (r["method"], r["t_f"], r["seed"])  # noqa: E731
    assert sorted(map(key, rows)) == sorted(map(key, sweep_rows))
    ref = {key(r): r for r in sweep_rows}
    for row in rows:
        assert row == ref[key(row)], key(row)
    assert not json.loads((tmp_path / "results.json").read_text())["errors"]


def test_bad_sweep_configuration_is_rejected():
    with pytest.raises(ValueError, match="fidelity"):
        SweepConfig(fidelity="photoreal")
    with pytest.raises(ValueError, match="final_times"):
        SweepConfig(final_times=(3.0, -1.0))
    with pytest.raises(ValueError, match="max_features"):
        SweepConfig(max_features=-1)
    with pytest.raises(ValueError, match="devices"):
        SweepConfig(devices="2")
    with pytest.raises(ValueError, match="workers"):
        SweepConfig(workers=0)
    with pytest.raises(ValueError, match="cluster"):
        SweepConfig(cluster=" ")


def test_a_cluster_without_dask_installed_is_a_clear_error(monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "distributed" else real(name)
    )
    with pytest.raises(ValueError, match=r"pip install 'ovs_jax\[cluster\]'"):
        SweepConfig(cluster="local")
