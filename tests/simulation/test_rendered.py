"""The rendered fidelity of the closed loop (ovs_jax.simulation.rendered)."""

import numpy as np
import pytest

import ovs_jax as ov


def test_rendered_trial_without_goal_features_records_failure():
    """A goal image with nothing to match (blank): failure at the first re-plan."""
    sc = ov.Scenario.default()
    renderer = ov.world.Renderer(ov.load_scene(), sc.camera)
    goal = renderer(np.asarray(sc.goal.position), np.eye(3))
    lm = ov.perception.goal_landmarks(goal.bgr, goal.depth, sc.camera, sc.goal)
    blank = np.full_like(goal.bgr, 128)
    rec = ov.simulation.run_rendered_trial(sc, renderer, blank, lm, 3.0, ov.Weights(), 0)
    assert rec.failed and rec.failure_time == 0.0
    assert rec.num_inliers[0] == 0 and rec.controls.shape == (0, 4)
    m = rec.metrics()
    assert m["avg_pixel_error"] is None and m["avg_gt_pixel_error"] is not None


def test_a_diverged_pose_is_sensed_as_nothing_instead_of_raising(camera):
    """The renderer refuses non-finite poses; the closed loop's sensor turns a diverged
    pose into a NONFINITE goal pose (the trial then fails) instead of raising."""
    renderer = ov.world.Renderer(ov.load_scene(), camera)
    view, pose, error = ov.simulation.rendered.sense_rendered(
        renderer,
        np.array([np.nan, 0.0, 2.0]),
        np.eye(3),
        np.zeros((camera.height, camera.width, 3), np.uint8),
        camera,
        front_end=ov.simulation.measurement.FrontEnd("orb", 100),
        min_inliers=8,
        seed=0,
    )
    assert pose.status == ov.perception.GoalPoseStatus.NONFINITE and pose.num_inliers == 0
    assert np.isnan(error) and np.isinf(view.depth).all()


@pytest.mark.slow
def test_rendered_ibvs_trial_with_measurement_errors():
    """IBVS in the rendered loop, with pixel and depth noise and a wrong focal length:
    it flies toward the goal on the PnP's inliers (no plans are recorded) until, at
    2.75 m/s, the acceleration's pitch takes the features out of view (as in the ideal
    studies, where IBVS fails at this speed): the loop's failure rule applies."""
    sc = ov.Scenario.default()
    renderer = ov.world.Renderer(ov.load_scene(), sc.camera)
    goal = renderer(np.asarray(sc.goal.position), np.eye(3))
    lm = ov.perception.goal_landmarks(goal.bgr, goal.depth, sc.camera, sc.goal)
    errors = ov.SensorErrors(pixel_noise=1.0, depth_noise=0.02, focal_error=0.02)
    rec = ov.simulation.run_rendered_trial(
        sc,
        renderer,
        goal.bgr,
        lm,
        3.0,
        None,
        0,
        method="ibvs",
        options=ov.MPCOptions(margin=0.0),
        detector="orb",
        max_features=1000,
        errors=errors,
    )
    assert rec.method == "ibvs" and rec.plan_positions.shape[0] == 0
    assert rec.controls.shape[1] == 4 and rec.controls.shape[0] > 0
    assert rec.positions[-1, 0] > rec.positions[0, 0] + 0.1  # toward the goal (8, 2, 2)
    assert rec.num_inliers[0] > 100
    assert rec.failed and rec.num_inliers[-1] < ov.MPCOptions().min_features
