"""The rendered fidelity of the closed loop (ovs_jax.simulation.rendered)."""

import numpy as np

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
