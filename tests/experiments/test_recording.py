"""Rerun recordings of trials (ovs_jax.experiments.recording), read back with
rerun-sdk's own reader.

The ideal sweep here has the batch size, scan length and options of test_sweep's
sweep, so it reuses that compilation (JAX's persistent cache, set up in conftest).
"""

import numpy as np
import pytest

import ovs_jax as ov
from ovs_jax.cli import main
from ovs_jax.experiments.recording import SweepRecorder, recorded_entities, trial_name


@pytest.fixture(scope="module")
def sweep_rrd(tmp_path_factory):
    out = tmp_path_factory.mktemp("rr")
    rrd = out / "sweep.rrd"
    args = ["sweep", "--fidelity", "ideal", "--tf", "3.0", "2.8", "--batch-size", "4"]
    assert main([*args, "--out", str(out), "--rerun", str(rrd), "--no-progress"]) == 0
    return rrd


def test_sweep_recording_has_every_trial(sweep_rrd):
    import rerun.chunk as rrc

    assert rrc.RrdReader(str(sweep_rrd)).blueprints(), "no default blueprint in the file"
    ent = recorded_entities(sweep_rrd)
    assert "/goal_image" in ent and "/world/landmarks" in ent
    assert any(k.startswith("/world/scene/") for k in ent)
    for method in ("ovs", "pbvs"):
        for tf in (3.0, 2.8):
            name = trial_name(method, tf, 0)
            assert f"/world/{name}/flown" in ent
            assert f"/world/{name}/vehicle/camera" in ent
            for series in ("gt_pixel_error", "inliers", "matches", "thrust", "torque_norm"):
                assert f"/plots/{series}/{name}" in ent, (series, name)
            times = ent[f"/world/{name}/vehicle"]
            assert times[0] == 0.0
            assert np.allclose(np.diff(times), 0.1)  # one pose per re-plan
            # a plan per flown re-plan interval (PBVS at 2.8 s fails after ~0.5 s)
            assert len(ent[f"/world/{name}/plan"]) >= (20 if method == "ovs" else 3)
    # PBVS at t_f = 2.8 s loses its features in the ideal sweep: its failure is marked
    assert f"/world/{trial_name('pbvs', 2.8, 0)}/failure" in ent
    assert f"/world/{trial_name('ovs', 3.0, 0)}/failure" not in ent


def test_observer_logs_camera_view_and_matches(tmp_path):
    sc = ov.Scenario.default()
    renderer = ov.world.Renderer(ov.load_scene(), sc.camera)
    goal = renderer(np.asarray(sc.goal.position), np.eye(3))
    start = renderer(np.asarray(sc.start.position), np.eye(3))
    pose = ov.estimate_goal_pose(start.bgr, start.depth, goal.bgr, sc.camera)
    assert pose.ok
    rrd = tmp_path / "one.rrd"
    recorder = SweepRecorder(rrd)
    log = recorder.observer("ovs", 3.0, 0)
    for i, t in enumerate((0.0, 0.1, 0.2)):
        log(ov.simulation.ReplanEvent(i, t, sc.start, start.bgr, pose, None, 100.0, None))
    recorder.close()
    ent = recorded_entities(rrd)
    base = f"/world/{trial_name('ovs', 3.0, 0)}/vehicle/camera/image"
    assert ent[base] == pytest.approx([0.0, 0.1, 0.2])
    for child in ("matches", "goal_pixels", "errors"):
        assert ent[f"{base}/{child}"] == pytest.approx([0.0, 0.1, 0.2])


def test_trial_that_stops_at_the_start_is_recorded(tmp_path):
    """A trial that fails at its first re-plan (nothing flown) still logs its pose and
    failure marker (this used to raise an IndexError)."""
    sc = ov.Scenario.default()
    rec = ov.simulation.TrialRecord(
        "ovs",
        "ideal",
        3.0,
        2.75,
        0,
        np.zeros(1),
        np.array([np.nan]),
        np.array([np.nan]),
        np.zeros(1, int),
        np.zeros(1, int),
        np.zeros(1, int),
        np.zeros((0, 65, 3)),
        np.zeros(1),
        np.array([[0.0, 0.0, 2.0]]),
        np.zeros((0, 4)),
        True,
        0.0,
        0,
        np.array([8.0, 2.0, 2.0]),
        np.eye(3)[None],
        {"rms_thrust": None, "rms_torque": None},
    )
    recorder = SweepRecorder(tmp_path / "t0.rrd")
    lm = ov.perception.Landmarks(np.zeros((8, 3)), np.zeros((8, 2)))
    recorder.log_trial(rec, sc, lm, np.zeros((480, 640, 3), np.uint8))
    recorder.close()
    ent = recorded_entities(tmp_path / "t0.rrd")
    assert ent[f"/world/{trial_name('ovs', 3.0, 0)}/vehicle"] == [0.0]
    assert ent[f"/world/{trial_name('ovs', 3.0, 0)}/failure"] == [0.0]
