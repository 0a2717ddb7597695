"""Closed-loop MPC simulation and the `ovs sweep` command (issue 6).

One ideal-fidelity sweep (2 speeds × 2 methods × 2 seeds, batches of 4 trials) is
run once per module and shared: every other ideal test reuses its compiled
function (same batch size, scan length and options).
"""

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from conftest import facade_features

import ovs_jax as ov
from ovs_jax import _closed_loop as cl
from ovs_jax._sweep import RESULT_FIELDS, SweepConfig, run_sweep
from ovs_jax.cli import main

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


def test_trial_that_loses_every_feature_fails_instead_of_raising(sweep_dir):
    sc = cl.Scenario.default()
    lm = cl.Landmarks(
        np.array([[-30.0, y, z] for y in np.linspace(-3, 3, 10) for z in (1, 2, 3, 4, 5)] * 2),
        np.full((100, 2), 300.0),
    )  # 100 landmarks, all behind the camera
    opts = cl.MPCOptions()
    trace = cl.run_ideal_trials(
        sc, lm, [3.0] * 4, [ov.Weights()] * 4, [0, 1, 2, 3], num_replans=opts.num_replans(3.0)
    )
    assert np.all(trace.failed) and np.all(trace.failure_time == 0.0)
    recs = cl.records_from_ideal(trace, ["ovs"] * 4, [3.0] * 4, [0, 1, 2, 3], sc, opts)
    m = recs[0].metrics()
    assert m["failed"] and m["failure_time"] == 0.0 and m["avg_gt_pixel_error"] is None
    json.dumps(m, allow_nan=False)  # None, not NaN


def test_rendered_trial_without_goal_features_records_failure():
    """A goal image with nothing to match (blank): failure at the first re-plan."""
    sc = cl.Scenario.default()
    renderer = cl.Renderer(ov.load_scene(), sc.camera)
    goal = renderer(np.asarray(sc.goal.position), np.eye(3))
    lm = cl.goal_landmarks(goal.bgr, goal.depth, sc)
    blank = np.full_like(goal.bgr, 128)
    rec = cl.run_rendered_trial(sc, renderer, blank, lm, 3.0, ov.Weights(), 0)
    assert rec.failed and rec.failure_time == 0.0
    assert rec.num_inliers[0] == 0 and rec.thrust.size == 0
    m = rec.metrics()
    assert m["avg_pixel_error"] is None and m["avg_gt_pixel_error"] is not None


def test_bad_configuration_is_rejected():
    with pytest.raises(ValueError, match="control_period"):
        cl.MPCOptions(control_period=0.003)
    with pytest.raises(ValueError, match="fidelity"):
        SweepConfig(fidelity="photoreal")
    with pytest.raises(ValueError, match="final_times"):
        SweepConfig(final_times=(3.0, -1.0))
    with pytest.raises(ValueError, match="same length"):
        cl.run_ideal_trials(
            cl.Scenario.default(),
            cl.Landmarks(np.zeros((8, 3)), np.zeros((8, 2))),
            [3.0],
            [ov.Weights(), ov.Weights()],
            [0],
        )
    lm = cl.Landmarks(np.zeros((8, 3)), np.zeros((8, 2)))
    with pytest.raises(TypeError, match="weights"):
        cl.run_ideal_trials(cl.Scenario.default(), lm, [3.0], [{"image": 0.01}], [0])
    with pytest.raises(ValueError, match="landmarks.goal_pixels"):
        cl.run_ideal_trials(
            cl.Scenario.default(),
            cl.Landmarks(np.zeros((8, 3)), np.zeros((7, 2))),
            [3.0],
            [ov.Weights()],
            [0],
        )
    with pytest.raises(ValueError, match="t_f"):
        cl.run_ideal_trials(cl.Scenario.default(), lm, [np.nan], [ov.Weights()], [0])
    assert main(["sweep", "--seeds", "0", "--out", "unused"]) == 2


def test_sharded_sweep_equals_single_device(tmp_path):
    """4 host devices (XLA_FLAGS) give the same trials as one device, to 1e-6: the
    per-device batch differs (2 vs 5), which changes XLA's floating-point order."""
    code = textwrap.dedent(
        """
        import jax
        jax.config.update("jax_enable_x64", True)
        import numpy as np, ovs_jax as ov
        from ovs_jax import _closed_loop as cl
        assert jax.device_count() == 4
        sc = cl.Scenario.default()
        rng = np.random.default_rng(0)
        pts = np.stack([np.full(40, 18.0), rng.uniform(-2, 6, 40), rng.uniform(0.2, 5, 40)], 1)
        pix = np.asarray(ov.project_points(sc.camera, pts, sc.goal.position, np.eye(3)).pixels)
        opts = cl.MPCOptions(num_control_points=12, num_segments=16, margin=0.0,
                             cold_iterations=10, warm_iterations=3)
        args = (sc, cl.Landmarks(pts, pix), [2.5, 2.5, 2.0, 2.0, 2.5],
                [ov.Weights(), ov.Weights.pbvs()] * 2 + [ov.Weights()], [0, 0, 1, 1, 2])
        rest = (["ovs", "pbvs"] * 2 + ["ovs"], args[2], args[4], sc, opts)
        one = cl.records_from_ideal(cl.run_ideal_trials(*args, options=opts), *rest)
        four = cl.records_from_ideal(
            cl.run_ideal_trials(*args, options=opts, devices="all"), *rest
        )
        for a, b in zip(one, four):
            assert a.metrics().keys() == b.metrics().keys()
            for k, v in a.metrics().items():
                if isinstance(v, float):
                    np.testing.assert_allclose(v, b.metrics()[k], rtol=1e-6, atol=1e-9)
                else:
                    assert v == b.metrics()[k], k
            for f in ("positions", "thrust", "torque", "gt_pixel_error"):
                np.testing.assert_allclose(getattr(a, f), getattr(b, f), rtol=1e-6, atol=1e-6)
        print("OK", len(one))
        """
    )
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=4"}
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert "OK 5" in out.stdout


def test_tracking_mode_reaches_the_goal(tmp_path):
    """`--mode track` (plan once, velocity controller with position feedback)."""
    assert (
        main(
            [
                "sweep",
                "--mode",
                "track",
                "--fidelity",
                "ideal",
                "--tf",
                "4.0",
                "--methods",
                "ovs",
                "--out",
                str(tmp_path),
                "--no-progress",
            ]
        )
        == 0
    )
    (row,) = json.loads((tmp_path / "results.json").read_text())["trials"]
    assert row["mode"] == "track" and not row["failed"]
    assert row["final_position_error"] < 0.3
    assert row["avg_gt_pixel_error"] < 150.0


def test_warm_started_replans_continue_the_flown_plan():
    """Noise-free re-plans along the flown plan: each warm start costs no more than the
    plan it continues (regression: the yaw acceleration/jerk at the start and the
    previous plan's last sample must carry over; either bug made it cost 6x more)."""
    import jax
    import jax.numpy as jnp

    sc = cl.Scenario.default()
    pts, pix = facade_features(100)
    opts = cl.MPCOptions(force_noise_std=0.0)
    state = jax.tree_util.tree_map(jnp.asarray, sc.start)
    args = (sc.goal.position, 0.0, pts, pix, np.ones(100), sc.camera)
    plan = cl.plan_from_host(state, *args, 3.0, ov.Weights(), sc.params, None, 0.0, opts)
    for i in range(4):
        state = cl.execute_plan(state, plan, 0.0, jax.random.PRNGKey(0), opts).state
        new = cl.plan_from_host(
            state, *args, 3.0 - 0.1 * (i + 1), ov.Weights(), sc.params, plan, 0.1, opts
        )
        assert float(new.info.initial_cost) < float(plan.info.cost), i
        assert int(new.info.status) != ov.SolverStatus.NONFINITE
        plan = new
