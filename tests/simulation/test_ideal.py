"""The ideal fidelity of the closed loop (ovs_jax.simulation.ideal): jitted batches of
trials on ground-truth features."""

import dataclasses
import json
import os
import subprocess
import sys

import numpy as np
import pytest
from problems import facade_features

import ovs_jax as ov


def test_trial_that_loses_every_feature_fails_instead_of_raising():
    sc = ov.Scenario.default()
    lm = ov.perception.Landmarks(
        np.array([[-30.0, y, z] for y in np.linspace(-3, 3, 10) for z in (1, 2, 3, 4, 5)] * 2),
        np.full((100, 2), 300.0),
    )  # 100 landmarks, all behind the camera
    opts = ov.MPCOptions()
    trace = ov.simulation.run_ideal_trials(
        sc, lm, [3.0] * 4, [ov.Weights()] * 4, [0, 1, 2, 3], num_replans=opts.num_replans(3.0)
    )
    assert np.all(trace.failed) and np.all(trace.failure_time == 0.0)
    recs = ov.simulation.records_from_ideal(trace, ["ovs"] * 4, [3.0] * 4, [0, 1, 2, 3], sc, opts)
    m = recs[0].metrics()
    assert m["failed"] and m["failure_time"] == 0.0 and m["avg_gt_pixel_error"] is None
    json.dumps(m, allow_nan=False)  # None, not NaN


def test_bad_trial_configuration_is_rejected():
    with pytest.raises(ValueError, match="control_period"):
        ov.MPCOptions(control_period=0.003)
    with pytest.raises(ValueError, match="same length"):
        ov.simulation.run_ideal_trials(
            ov.Scenario.default(),
            ov.perception.Landmarks(np.zeros((8, 3)), np.zeros((8, 2))),
            [3.0],
            [ov.Weights(), ov.Weights()],
            [0],
        )
    lm = ov.perception.Landmarks(np.zeros((8, 3)), np.zeros((8, 2)))
    with pytest.raises(TypeError, match="weights"):
        ov.simulation.run_ideal_trials(ov.Scenario.default(), lm, [3.0], [{"image": 0.01}], [0])
    with pytest.raises(ValueError, match="landmarks.goal_pixels"):
        ov.simulation.run_ideal_trials(
            ov.Scenario.default(),
            ov.perception.Landmarks(np.zeros((8, 3)), np.zeros((7, 2))),
            [3.0],
            [ov.Weights()],
            [0],
        )
    with pytest.raises(ValueError, match="t_f"):
        ov.simulation.run_ideal_trials(ov.Scenario.default(), lm, [np.nan], [ov.Weights()], [0])
    with pytest.raises(ValueError, match="one per trial"):
        ov.simulation.run_ideal_trials(
            ov.Scenario.default(), lm, [3.0], [ov.Weights()], [0], errors=[ov.SensorErrors()] * 2
        )
    with pytest.raises(ValueError, match="controller"):
        ov.simulation.run_ideal_trials(
            ov.Scenario.default(), lm, [3.0], [ov.Weights()], [0], controller="lqr"
        )
    with pytest.raises(TypeError, match="single_precision"):
        ov.simulation.run_ideal_trials(
            ov.Scenario.default(), lm, [3.0], [ov.Weights()], [0], single_precision="yes"
        )


def test_batch_with_one_start_plans_it_once_and_flies_the_same_trials():
    """A batch of one speed and method (one frame-0 carry) plans its cold start once;
    its trials equal those of a batch that plans it per trial (a different last trial),
    to 1e-6 (the cold plan computed without a batch dim changes XLA's floating-point
    order)."""
    sc, opts = ov.Scenario.default(), ov.MPCOptions()
    lm = ov.perception.Landmarks(*facade_features(100))  # in the default goal view
    w, nr = [ov.Weights()] * 4, opts.num_replans(3.0)
    shared = ov.simulation.run_ideal_trials(sc, lm, [3.0] * 4, w, [0, 1, 2, 3], num_replans=nr)
    mixed = ov.simulation.run_ideal_trials(
        sc, lm, [3.0, 3.0, 3.0, 2.8], w, [0, 1, 2, 3], num_replans=nr
    )
    assert not np.any(shared.failed[:3]) and np.all(shared.rows.flying[:3, 5])  # real flights
    np.testing.assert_array_equal(shared.failed[:3], mixed.failed[:3])
    for f in ("positions", "controls", "error", "gt_error"):
        np.testing.assert_allclose(
            getattr(shared.rows, f)[:3], getattr(mixed.rows, f)[:3], rtol=1e-6, atol=1e-6
        )
    assert not np.allclose(shared.rows.positions[0], shared.rows.positions[1])  # seeds differ
    # every flown frame records its re-plan's solver status and whether it was flown
    seeds = [0, 1, 2, 3]
    rec = ov.simulation.records_from_ideal(shared, ["ovs"] * 4, [3.0] * 4, seeds, sc, opts)[0]
    assert rec.replan_status.shape == rec.replan_ok.shape == (len(rec.plan_positions),)
    assert set(rec.replan_status.tolist()) <= {int(s) for s in ov.planning.SolverStatus}
    assert sum(rec.refused_replans().values()) == rec.replan_failures
    # the loop's rules are data of the compiled program: stricter ones apply (every
    # trial now lacks features at frame 0) without compiling it again
    from ovs_jax.simulation import ideal

    compiled = len(ideal._EXECUTABLES)
    strict = opts.replace(min_features=101, goal_tolerance=0.2, ground_clearance=0.1)
    lost = ov.simulation.run_ideal_trials(
        sc, lm, [3.0] * 4, w, seeds, num_replans=nr, options=strict
    )
    assert np.all(lost.failed) and np.all(lost.failure_time == 0.0)
    assert len(ideal._EXECUTABLES) == compiled


def test_refused_replans_name_why():
    rec = ov.simulation.TrialRecord(
        *("ovs", "ideal", 3.0, 2.75, 0),
        *([np.zeros(4)] * 3 + [np.zeros(4, int)] * 3),
        *(np.zeros((4, 65, 3)), np.zeros(1), np.zeros((1, 3)), np.zeros((0, 4))),
        *(False, None, 3, np.zeros(3), np.zeros((4, 3, 3)), {}),
        replan_status=np.array([5, 1, 5, 0, -1]),
        replan_ok=np.array([False, True, False, False, False]),
    )
    assert rec.refused_replans() == {"INFEASIBLE": 2, "NO_POSE": 1, "NO_SOLVE": 1}
    bare = dataclasses.replace(rec, replan_status=None, replan_ok=None)
    assert bare.refused_replans() == {}  # a record built without statuses


def test_which_batches_share_their_start():
    from ovs_jax.simulation.ideal import shared_start

    w, e = [ov.Weights()] * 3, [ov.SensorErrors()] * 3
    assert shared_start([3.0] * 3, w, [0, 1, 2], e)
    assert not shared_start([3.0, 3.0, 2.8], w, [0, 1, 2], e)
    assert not shared_start([3.0] * 3, [ov.Weights(), ov.Weights.pbvs(), ov.Weights()], [0] * 3, e)
    calibrated = [ov.SensorErrors(focal_error=0.05)] * 3  # no noise: the seed does not matter
    assert shared_start([3.0] * 3, w, [0, 1, 2], calibrated)
    noisy = [ov.SensorErrors(pixel_noise=1.0)] * 3  # frame 0 measured with each seed's noise
    assert not shared_start([3.0] * 3, w, [0, 1, 2], noisy)
    assert shared_start([3.0] * 3, w, [7, 7, 7], noisy)
    assert not shared_start([3.0] * 2, w[:2], [0, 0], [ov.SensorErrors(), noisy[0]])


# The sharded test reuses the program compiled for the mixed batch above (same shapes:
# 4 trials, 100 landmarks, default options, the re-plans of t_f = 3 s, a cold plan per
# trial), so that only the sharded program compiles in its subprocess.
SHARDED_TRIALS = dict(t_f=[3.0, 3.0, 2.8, 2.8], seeds=[0, 0, 1, 1], methods=["ovs", "pbvs"] * 2)
SHARDED_CALL = """
import sys, jax
jax.config.update("jax_enable_x64", True)
import numpy as np, ovs_jax as ov
assert jax.device_count() == 3
sc, opts = ov.Scenario.default(), ov.MPCOptions()
data = np.load(sys.argv[1])
trials = dict(t_f=[3.0, 3.0, 2.8, 2.8], seeds=[0, 0, 1, 1], methods=["ovs", "pbvs"] * 2)
weights = [ov.Weights() if m == "ovs" else ov.Weights.pbvs() for m in trials["methods"]]
trace = ov.simulation.run_ideal_trials(
    sc, ov.perception.Landmarks(data["points"], data["pixels"]), trials["t_f"], weights,
    trials["seeds"], num_replans=opts.num_replans(3.0), devices="all")
recs = ov.simulation.records_from_ideal(
    trace, trials["methods"], trials["t_f"], trials["seeds"], sc, opts)
np.savez(sys.argv[2], **{f"{f}{i}": getattr(r, f) for i, r in enumerate(recs)
                          for f in ("positions", "controls", "gt_pixel_error")},
         failed=[r.failed for r in recs])
"""


@pytest.mark.slow
def test_sharded_sweep_equals_single_device(tmp_path):
    """3 host devices (XLA_FLAGS; 4 trials padded to 6) give the same trials as one
    device, to 1e-6: the per-device batch differs (2 vs 4), which changes XLA's
    floating-point order."""
    sc, opts = ov.Scenario.default(), ov.MPCOptions()
    pts, pix = facade_features(100)  # in the default goal view
    np.savez(tmp_path / "landmarks.npz", points=pts, pixels=pix)
    t_f, seeds, methods = (SHARDED_TRIALS[k] for k in ("t_f", "seeds", "methods"))
    weights = [ov.Weights() if m == "ovs" else ov.Weights.pbvs() for m in methods]
    trace = ov.simulation.run_ideal_trials(
        sc, ov.perception.Landmarks(pts, pix), t_f, weights, seeds,
        num_replans=opts.num_replans(3.0),
    )  # fmt: skip
    one = ov.simulation.records_from_ideal(trace, methods, t_f, seeds, sc, opts)
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=3"}
    out = subprocess.run(
        [sys.executable, "-c", SHARDED_CALL, tmp_path / "landmarks.npz", tmp_path / "out.npz"],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    sharded = np.load(tmp_path / "out.npz")
    assert list(sharded["failed"]) == [r.failed for r in one]
    assert not all(r.failed for r in one)  # real flights, not trials lost at t = 0
    for i, rec in enumerate(one):
        for f in ("positions", "controls", "gt_pixel_error"):
            np.testing.assert_allclose(getattr(rec, f), sharded[f"{f}{i}"], rtol=1e-6, atol=1e-6)
