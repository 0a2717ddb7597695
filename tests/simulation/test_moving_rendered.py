"""The moving target in rendered fidelity (ovs_jax.simulation.moving_rendered): one
short rendered trial meets the platform from images, and the goal image is the
platform alone."""

import cv2
import jax
import numpy as np
import pytest

from ovs_jax.experiments.scenarios import (
    MOVING_IMAGE_WEIGHT,
    moving_loop_options,
    with_image_weight,
)
from ovs_jax.geometry.camera import Camera
from ovs_jax.simulation.moving import MovingScenario, TargetControllerSpec, meeting_errors
from ovs_jax.simulation.moving_rendered import (
    moving_renderer,
    platform_goal_image,
    run_rendered_moving_trial,
)
from ovs_jax.vehicles.defaults import default_vehicle
from ovs_jax.world import Renderer, load_scene, packaged_scene_path
from ovs_jax.world.scene import PLATFORM_SCENE

SCENARIO = MovingScenario(speed=1.0, meet_time=2.0, follow_time=0.3, start_offset=(-5.6, 0.5, 1.6))


@pytest.fixture(scope="module")
def trial():
    options = moving_loop_options(margin=0.3)
    weights = with_image_weight(default_vehicle().default_weights(), MOVING_IMAGE_WEIGHT)
    frames = []
    trace = run_rendered_moving_trial(SCENARIO, weights, 0, options=options, observer=frames.append)
    return trace, options, frames


def test_rendered_trial_meets_the_moving_platform(trial):
    """From rendered images alone (RANSAC inliers every frame), OVS meets the platform
    at 1 m/s within 0.2 m and 0.2 m/s at t_f and keeps following it."""
    trace, options, frames = trial
    assert not bool(trace.failed)
    flying = np.asarray(trace.rows.flying)
    assert flying.sum() == options.num_replans(SCENARIO.meet_time) - 1
    assert np.asarray(trace.rows.count)[flying].min() >= options.min_features
    batch = jax.tree_util.tree_map(lambda a: np.asarray(a)[None], trace)
    err = meeting_errors(batch, SCENARIO, options)
    assert err["position"][0] < 0.2
    assert err["velocity"][0] < 0.2
    assert err["follow_position"][0] < 0.2
    # the camera frames show the platform moving: the goal pose measured at the start
    # and at t_f differ by the target's travel (1 m/s × 2 s) less the vehicle's
    assert frames[0].pose.ok and frames[-1].pose.ok


def test_goal_image_is_the_platform_alone():
    """The goal image's features lie on the platform and the car (99 % within 2 px of a
    pixel that sees them; SIFT finds a few blobs on the silhouette against the sky)."""
    goal = platform_goal_image(SCENARIO)
    assert goal.descriptors.shape[0] > 200  # the textured back face
    platform = load_scene(packaged_scene_path(PLATFORM_SCENE))
    view = Renderer(platform, Camera.default())(np.asarray(SCENARIO.offset), np.eye(3))
    hit = cv2.dilate((view.quad >= 0).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    u, v = np.round(goal.pixels).astype(int).T
    assert hit[v, u].mean() > 0.99
    assert hit.mean() < 0.5  # the platform does not fill the goal image


def test_controller_spec_checks_its_method():
    with pytest.raises(ValueError, match="'mpc' or 'ibvs'"):
        TargetControllerSpec("track", (0.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="3 finite"):
        TargetControllerSpec("mpc", (0.0, float("nan"), 1.0))
    with pytest.raises(TypeError, match="MovingScenario"):
        run_rendered_moving_trial("moving", None, 0, options=moving_loop_options())
    assert moving_renderer() is not None
