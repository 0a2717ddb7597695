"""The moving-target scenario (ovs_jax.simulation.moving): its checks, and one short
batch of ideal trials that meets the platform and follows it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ovs_jax.experiments.experiment import SweepConfig
from ovs_jax.experiments.results import moving_row
from ovs_jax.experiments.scenarios import (
    MOVING_IMAGE_WEIGHT,
    moving_loop_options,
    with_image_weight,
)
from ovs_jax.simulation.controllers import MPCController
from ovs_jax.simulation.ideal import records_from_ideal, run_ideal_trials
from ovs_jax.simulation.ideal_loop import measure_frame, scene_at
from ovs_jax.simulation.moving import (
    MovingScenario,
    MovingTarget,
    TargetControllerSpec,
    TargetIBVSController,
    meeting_errors,
    moving_scene,
    platform_landmarks,
)
from ovs_jax.simulation.sensing import SensorErrors
from ovs_jax.vehicles.defaults import default_vehicle


def test_scenario_checks():
    with pytest.raises(ValueError, match="leaves the scene"):
        MovingScenario(speed=15.0)
    with pytest.raises(ValueError, match="steering limit"):
        MovingScenario(speed=0.5, yaw_rate=1.5)
    with pytest.raises(ValueError, match="inside the platform"):
        MovingScenario(offset=(0.0, 0.0, 1.2))
    with pytest.raises(ValueError, match="behind the platform"):
        MovingScenario(offset=(2.0, 0.0, 1.3))
    with pytest.raises(ValueError, match="num_landmarks"):  # a platform without texture
        MovingScenario(num_landmarks=0)
    with pytest.raises(ValueError, match="outside the goal image"):
        moving_scene(MovingScenario(offset=(-0.8, 0.0, 1.3)))
    with pytest.raises(ValueError, match="methods"):
        SweepConfig(scenario="moving", methods=("track",))


def test_landmarks_ride_with_the_target():
    """The landmarks lie on the back face, and the scene at t moves them (and the goal)
    rigidly with the target's true motion."""
    sc = MovingScenario(speed=2.0, yaw_rate=0.1)
    pts = platform_landmarks(sc)
    np.testing.assert_allclose(pts[:, 0], -sc.box[0] / 2)
    fixed = moving_scene(sc)
    moved, goal = scene_at(fixed, 1.5)
    d0 = np.linalg.norm(np.asarray(fixed.points) - np.asarray(fixed.goal.position), axis=-1)
    d1 = np.linalg.norm(np.asarray(moved) - np.asarray(goal.position), axis=-1)
    np.testing.assert_allclose(d1, d0, atol=1e-12)
    np.testing.assert_allclose(float(goal.yaw), 0.15, atol=1e-12)
    centre = sc.target_path([1.5])[0]
    assert np.linalg.norm(centre[:2]) == pytest.approx(2.0 * 1.5, rel=1e-2)


@pytest.fixture(scope="module")
def short_trials():
    """Two ideal trials of OVS (the scenario's H) meeting the platform at 1 m/s after
    3 s, then following it for 0.5 s: one compiled batch for the module."""
    scenario = MovingScenario(speed=1.0, meet_time=3.0, follow_time=0.5)
    options = moving_loop_options(margin=0.5)
    w = with_image_weight(default_vehicle().default_weights(), MOVING_IMAGE_WEIGHT)
    trace = run_ideal_trials(scenario, None, [3.0, 3.0], [w, w], [0, 1], options=options)
    return trace, scenario, options


def test_trials_meet_and_follow_the_platform(short_trials):
    """Each trial meets the platform at t_f (relative position within 0.1 m) and keeps
    the relative pose while following (rms within 0.05 m), with every landmark in
    view at the meeting; it flies the whole trial (the loop never stops at a moving
    goal) without failing."""
    trace, scenario, options = short_trials
    assert not trace.failed.any()
    err = meeting_errors(trace, scenario, options)
    assert np.all(err["position"] < 0.10), err["position"]
    assert np.all(err["velocity"] < 0.3), err["velocity"]
    assert np.all(err["follow_position"] < 0.05), err["follow_position"]
    assert np.all(err["time_to_meet"] <= scenario.meet_time + 1e-9)
    k_meet = int(round(scenario.meet_time / options.replan_period))
    assert np.all(trace.rows.count[:, k_meet] == scenario.num_landmarks)
    assert np.all(trace.rows.flying[:, :-1])
    assert np.all(trace.rows.count >= options.min_features)


def test_the_plan_that_ends_at_the_meeting_flies_to_it(short_trials):
    """The meeting rule "hold": the re-plan 0.3 s before t_f (horizon 0.3 s, ending at
    t_f) flies on through the two frames after it (their 0.3 s re-plans would end
    after t_f), counted ok; at t_f the vehicle re-plans again."""
    trace, scenario, options = short_trials
    k = int(round(scenario.meet_time / options.replan_period))
    plans = trace.rows.plan
    np.testing.assert_array_equal(plans[:, k - 2], plans[:, k - 3])
    np.testing.assert_array_equal(plans[:, k - 1], plans[:, k - 3])
    assert not np.array_equal(plans[:, k], plans[:, k - 1])
    assert trace.rows.ok[:, k - 3 : k].all()
    with pytest.raises(ValueError, match="meeting must be one of"):
        TargetControllerSpec("mpc", scenario.offset, "wait")
    with pytest.raises(ValueError, match="follow_horizon"):
        TargetControllerSpec("mpc", scenario.offset, follow_horizon=-1.0)


def test_no_ground_truth_reaches_the_controllers():
    """The controllers act on a frame and a scene without the target's true motion
    (``fixed.target`` None): traced with :func:`jax.eval_shape`, they never read it."""
    sc = MovingScenario(speed=1.0)
    options = moving_loop_options()
    fixed = moving_scene(sc)
    blind = fixed._replace(target=None)
    frame = measure_frame(
        fixed, SensorErrors(), jax.random.PRNGKey(0), fixed.start, 0, options.replan_period
    )
    w = with_image_weight(default_vehicle().default_weights(), MOVING_IMAGE_WEIGHT)
    key = jax.random.PRNGKey(1)
    for ctl in (
        MPCController(w, options, goal_source=MovingTarget(jnp.asarray(sc.offset))),
        TargetIBVSController(options, MovingTarget(jnp.asarray(sc.offset))),
    ):
        carry = jax.eval_shape(lambda c=ctl: c.start(3.0, frame, blind, fixed.camera, key))
        carry = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), carry)
        out = jax.eval_shape(
            lambda c=ctl, carry=carry: c.act(
                carry, fixed.start, frame, 1, 0.1, 3.0, key, blind, fixed.camera
            )
        )
        assert out[1].positions.shape == (options.steps_per_replan, 3)


def test_ibvs_follows_the_platform():
    """IBVS with the desired pose's velocity fed forward follows a 0.5 m/s platform
    without losing it (one trial, a short meeting time)."""
    scenario = MovingScenario(speed=0.5, meet_time=3.0, follow_time=0.5)
    options = moving_loop_options(margin=0.5)
    trace = run_ideal_trials(scenario, None, [3.0], None, [0], controller="ibvs", options=options)
    assert not trace.failed.any()
    err = meeting_errors(trace, scenario, options)
    assert err["follow_position"][0] < 0.3, err
    assert np.all(trace.rows.count >= options.min_features)
    with pytest.raises(ValueError, match="MovingScenario measures its platform"):
        run_ideal_trials(scenario, None, [3.0], None, [0], controller="track", options=options)


def test_moving_trials_are_trial_records_with_their_meeting_errors(short_trials):
    """A moving trial's record is the loop's TrialRecord (built against the meeting
    scenario), its meeting errors in ``extra`` and in its metrics; the sweep's row is
    made of it."""
    trace, scenario, options = short_trials
    records = records_from_ideal(trace, ["ovs"] * 2, [3.0] * 2, [0, 1], scenario, options)
    err = meeting_errors(trace, scenario, options)
    static = scenario.meeting_scenario()
    meet = scenario.target_path([scenario.meet_time])[0]
    assert np.linalg.norm(static.goal.position[:2] - meet[:2]) < 4.0  # behind the platform
    for b, rec in enumerate(records):
        assert rec.extra["position"] == pytest.approx(err["position"][b])
        assert rec.metrics()["time_to_meet"] == rec.extra["time_to_meet"]
        assert rec.t_f == scenario.meet_time and not rec.failed
        row = moving_row(rec)
        assert row["speed"] == 1.0 and row["refused_replans"] == rec.replan_failures
        assert row["min_features"] == int(np.min(trace.rows.count[b][: len(rec.num_inliers)]))
        assert set(rec.effort) <= set(row)
