"""The ideal loop's measurement model (ovs_jax.simulation.sensing)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ovs_jax as ov
from ovs_jax.geometry.camera import project_points
from ovs_jax.geometry.rotations import rotation_from_rpy
from ovs_jax.simulation.sensing import SensorErrors, measure_landmarks, planner_camera

RNG = np.random.default_rng(3)
POINTS = jnp.asarray(
    np.column_stack(
        [RNG.uniform(10.0, 13.0, 200), RNG.uniform(-2.0, 4.0, 200), RNG.uniform(0.5, 3.5, 200)]
    )
)
GOAL = ov.HoverGoal(jnp.array([8.0, 2.0, 2.0]), jnp.asarray(0.05))
POSITION = jnp.array([1.0, 0.3, 2.1])
ROTATION = rotation_from_rpy(0.1, -0.08, 0.2)


@pytest.fixture(scope="module")
def measure(camera):
    goal_pixels = project_points(camera, POINTS, GOAL.position, rotation_from_rpy(0, 0, 0.05))
    fn = jax.jit(
        lambda errors, key: measure_landmarks(
            camera, errors, POINTS, goal_pixels.pixels, GOAL, POSITION, ROTATION, key
        )
    )
    return lambda errors, seed=0: fn(errors, jax.random.PRNGKey(seed))


def test_without_errors_the_measurement_is_the_ground_truth(measure):
    m = measure(SensorErrors())
    vis = np.asarray(m.truth.visible)
    assert vis.sum() > 50
    np.testing.assert_allclose(
        np.asarray(m.features.points)[vis], np.asarray(POINTS)[vis], atol=1e-9
    )
    np.testing.assert_allclose(m.goal.position, GOAL.position, atol=1e-9)
    assert float(m.goal.yaw) == pytest.approx(0.05, abs=1e-9)
    np.testing.assert_array_equal(np.asarray(m.features.mask) > 0, vis)


def test_pixel_noise_has_the_requested_spread_and_moves_the_goal_estimate(measure):
    clean, noisy = measure(SensorErrors()), measure(SensorErrors(pixel_noise=2.0), seed=1)
    vis = np.asarray(clean.truth.visible)
    d = (np.asarray(noisy.pixels) - np.asarray(clean.pixels))[vis]
    assert 1.7 < d.std() < 2.3  # σ = 2 px per coordinate, ~100 points × 2
    shift = float(jnp.linalg.norm(noisy.goal.position - GOAL.position))
    assert 1e-4 < shift < 0.2
    assert float(noisy.truth.error) == float(clean.truth.error)  # the truth is the truth


def test_depth_noise_scales_the_points_along_their_rays(measure):
    m = measure(SensorErrors(depth_noise=0.1), seed=2)
    clean = measure(SensorErrors())
    vis = np.asarray(clean.truth.visible)
    ratio = np.asarray(m.depth)[vis] / np.asarray(clean.depth)[vis]
    assert 0.07 < np.std(ratio - 1.0) < 0.13


def test_a_wrong_focal_length_is_the_believed_camera_and_biases_the_goal(measure, camera):
    believed = planner_camera(camera, SensorErrors(focal_error=0.05, principal_error=4.0))
    assert float(believed.fx) == pytest.approx(1.05 * camera.fx)
    assert float(believed.cy) == pytest.approx(camera.cy + 4.0)
    m = measure(SensorErrors(focal_error=0.05))
    assert float(jnp.linalg.norm(m.goal.position - GOAL.position)) > 1e-3


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"pixel_noise": -1.0}, "pixel_noise must be >= 0"),
        ({"depth_noise": float("nan")}, "depth_noise must be a finite number"),
        ({"focal_error": -1.0}, "focal length"),
        ({"principal_error": float("inf")}, "principal_error must be a finite number"),
    ],
)
def test_impossible_errors_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        SensorErrors(**kwargs)
