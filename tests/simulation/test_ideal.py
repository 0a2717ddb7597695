"""The ideal fidelity of the closed loop (ovs_jax.simulation.ideal): jitted batches of
trials on ground-truth features."""

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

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


def test_sharded_sweep_equals_single_device(tmp_path):
    """4 host devices (XLA_FLAGS) give the same trials as one device, to 1e-6: the
    per-device batch differs (2 vs 5), which changes XLA's floating-point order."""
    code = textwrap.dedent(
        """
        import jax
        jax.config.update("jax_enable_x64", True)
        import numpy as np, ovs_jax as ov
        from ovs_jax import simulation as sim
        from ovs_jax.perception import Landmarks
        assert jax.device_count() == 4
        sc = ov.Scenario.default()
        rng = np.random.default_rng(0)
        pts = np.stack([np.full(40, 18.0), rng.uniform(-2, 6, 40), rng.uniform(0.2, 5, 40)], 1)
        proj = ov.geometry.project_points(sc.camera, pts, sc.goal.position, np.eye(3))
        pix = np.asarray(proj.pixels)
        opts = ov.MPCOptions(num_control_points=12, num_segments=16, margin=0.0,
                             cold_iterations=10, warm_iterations=3)
        args = (sc, ov.perception.Landmarks(pts, pix), [2.5, 2.5, 2.0, 2.0, 2.5],
                [ov.Weights(), ov.Weights.pbvs()] * 2 + [ov.Weights()], [0, 0, 1, 1, 2])
        rest = (["ovs", "pbvs"] * 2 + ["ovs"], args[2], args[4], sc, opts)
        one = sim.records_from_ideal(sim.run_ideal_trials(*args, options=opts), *rest)
        sharded = sim.run_ideal_trials(*args, options=opts, devices="all")
        four = sim.records_from_ideal(sharded, *rest)
        for a, b in zip(one, four):
            assert a.metrics().keys() == b.metrics().keys()
            for k, v in a.metrics().items():
                if isinstance(v, float):
                    np.testing.assert_allclose(v, b.metrics()[k], rtol=1e-6, atol=1e-9)
                else:
                    assert v == b.metrics()[k], k
            for f in ("positions", "controls", "gt_pixel_error"):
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
