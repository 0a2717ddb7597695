import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ovs_jax as ov
from ovs_jax import geometry as geo


def test_default_camera_matches_design(camera):
    assert camera.width == 640 and camera.height == 480
    assert camera.fx == pytest.approx(554.256, abs=1e-3)
    assert float(camera.fov_x) == pytest.approx(math.radians(60.0), rel=1e-9)
    np.testing.assert_allclose(
        camera.K, [[camera.fx, 0, camera.cx], [0, camera.fy, camera.cy], [0, 0, 1]]
    )
    cam2 = ov.Camera.from_matrix(camera.K, 640, 480)
    assert cam2.fx == pytest.approx(camera.fx) and cam2.cy == pytest.approx(camera.cy)


def test_front_camera_axes(camera):
    # A point straight ahead of the body (+x_B) is at the principal point.
    proj = geo.project_points(camera, np.array([[5.0, 0.0, 0.0]]), np.zeros(3), np.eye(3))
    np.testing.assert_allclose(proj.pixels[0], [camera.cx, camera.cy], atol=1e-12)
    # Body left (+y_B) is image left (u < cx); body up (+z_B) is image up (v < cy).
    proj = geo.project_points(
        camera, np.array([[5.0, 1.0, 0.0], [5.0, 0.0, 1.0]]), np.zeros(3), np.eye(3)
    )
    assert proj.pixels[0, 0] < camera.cx and proj.pixels[1, 1] < camera.cy


def test_pitched_camera_looks_down():
    cam = ov.Camera.default().replace(pitch=math.pi / 2)
    proj = geo.project_points(cam, np.array([[0.0, 0.0, -3.0]]), np.zeros(3), np.eye(3))
    assert bool(proj.in_front[0])
    np.testing.assert_allclose(proj.pixels[0], [cam.cx, cam.cy], atol=1e-9)


def test_projection_backprojection_round_trip_batched(camera):
    rng = np.random.default_rng(1)
    pixels = rng.uniform([0, 0], [639, 479], size=(4, 50, 2))
    depth = rng.uniform(0.5, 30.0, size=(4, 50))
    pos = rng.normal(size=(4, 3))
    rot = jax.vmap(geo.rotation_from_rpy)(*rng.uniform(-0.5, 0.5, size=(3, 4)))
    back = jax.jit(geo.back_project)(camera, pixels, depth, pos, rot)
    proj = jax.jit(jax.vmap(geo.project_points, in_axes=(None, 0, 0, 0)))(camera, back, pos, rot)
    np.testing.assert_allclose(proj.pixels, pixels, atol=1e-9)
    np.testing.assert_allclose(proj.depth, depth, rtol=1e-12)
    assert bool(jnp.all(geo.camera.in_view(camera, proj.pixels, proj.depth)))


def test_in_view_agrees_with_pixel_bounds(camera):
    u = np.array([-0.6, -0.5, 100.0, 639.49, 639.5, 320.0, 320.0])
    v = np.array([240.0, 240.0, -0.51, 240.0, 240.0, 479.49, 479.5])
    expected = np.array([False, True, False, True, False, True, False])
    got = geo.camera.in_view(camera, np.stack([u, v], -1), np.full(7, 3.0))
    np.testing.assert_array_equal(got, expected)
    # The same bounds, through actual projections of points on a plane 5 m ahead.
    rng = np.random.default_rng(2)
    pts = np.stack([np.full(500, 5.0), rng.uniform(-5, 5, 500), rng.uniform(-4, 4, 500)], 1)
    proj = geo.project_points(camera, pts, np.zeros(3), np.eye(3))
    inside = (
        (proj.pixels[:, 0] >= -0.5)
        & (proj.pixels[:, 0] < 639.5)
        & (proj.pixels[:, 1] >= -0.5)
        & (proj.pixels[:, 1] < 479.5)
    )
    np.testing.assert_array_equal(geo.camera.in_view(camera, proj.pixels, proj.depth), inside)
    assert 0 < int(inside.sum()) < 500


def test_point_behind_camera_is_reported(camera):
    pts = np.array([[-5.0, 0.1, 0.2], [5.0, 0.1, 0.2]])
    proj = geo.project_points(camera, pts, np.zeros(3), np.eye(3))
    assert not bool(proj.in_front[0]) and bool(proj.in_front[1])
    assert np.all(np.isnan(proj.pixels[0]))  # no plausible-looking pixel
    assert not bool(geo.camera.in_view(camera, proj.pixels, proj.depth)[0])


def test_camera_bad_input():
    with pytest.raises(ValueError, match="fx"):
        ov.Camera(-1.0, 500.0, 320.0, 240.0, 640, 480)
    with pytest.raises(ValueError, match="width"):
        ov.Camera(500.0, 500.0, 320.0, 240.0, 0, 480)
    with pytest.raises(ValueError, match="cx"):
        ov.Camera(500.0, 500.0, float("nan"), 240.0, 640, 480)
    with pytest.raises(ValueError, match="K must"):
        ov.Camera.from_matrix(np.ones((3, 3)), 640, 480)
    cam = ov.Camera.default()
    with pytest.raises(ValueError, match="points_world"):
        geo.project_points(cam, np.zeros((5, 2)), np.zeros(3), np.eye(3))
    with pytest.raises(ValueError, match="non-finite"):
        geo.project_points(cam, np.full((5, 3), np.inf), np.zeros(3), np.eye(3))
    with pytest.raises(ValueError, match="depth"):
        geo.back_project(cam, np.zeros((3, 2)), np.array([1.0, -1.0, 2.0]), np.zeros(3), np.eye(3))


def test_camera_size_is_capped():
    """A 30000 × 30000 camera hung the renderer; it is refused at construction."""
    with pytest.raises(ValueError, match="width and height must be in"):
        ov.Camera.from_fov(1.0, 30000, 30000)
    with pytest.raises(ValueError, match="pixels are supported"):
        ov.Camera.from_fov(1.0, 16000, 16000)
    assert ov.Camera.from_fov(1.0, 5472, 3648).width == 5472  # a 20 MP sensor


def test_projections_refuse_a_pose_that_is_not_a_rotation(camera):
    for fn, args in (
        (geo.project_points, (np.ones((2, 3)),)),
        (geo.back_project, (np.zeros((2, 2)), np.ones(2))),
    ):
        with pytest.raises(ValueError, match="rotation"):
            fn(camera, *args, np.zeros(3), 2.0 * np.eye(3))
