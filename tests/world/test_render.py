"""The JAX ray-casting renderer (ovs_jax.world.render)."""

import math

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ovs_jax as ov

START = np.array([0.0, 0.0, 2.0])
GOAL = np.array([8.0, 2.0, 2.0])


@pytest.fixture(scope="module")
def scene():
    return ov.load_scene()


@pytest.fixture(scope="module")
def arrays(scene):
    return ov.world.scene_arrays(scene)


@pytest.fixture(scope="module")
def views(arrays, camera):
    rot = np.asarray(ov.geometry.yaw_rotation(0.0))
    return {
        name: ov.world.render.render(arrays, camera, pos, rot)
        for name, pos in (("start", START), ("goal", GOAL))
    }


def test_depth_is_exact_against_ray_plane_intersection(views, scene, camera):
    r = views["goal"]
    depth, quad = np.asarray(r.depth), np.asarray(r.quad)
    rng = np.random.default_rng(0)
    r_wc = np.asarray(camera.body_to_camera)  # body yaw 0 at the goal: R_WB = I
    checked = 0
    for v, u in zip(rng.integers(0, 480, 40), rng.integers(0, 640, 40), strict=True):
        q = quad[v, u]
        if q < 0:
            continue
        d = r_wc @ np.array([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, 1.0])
        n = np.cross(scene.u[q], scene.v[q])
        z = n @ (scene.origins[q] - GOAL) / (n @ d)
        assert depth[v, u] == pytest.approx(z, rel=1e-9)
        # The back-projected pixel lands on the quad's plane, inside the quad.
        p = np.asarray(
            ov.geometry.back_project(
                camera, np.array([[u, v]], float), depth[v : v + 1, u], GOAL, np.eye(3)
            )
        )[0]
        assert abs(n @ (p - scene.origins[q])) <= 1e-9 * np.linalg.norm(n) * (1 + z)
        checked += 1
    assert checked >= 30
    assert np.all(np.isfinite(depth[quad >= 0])) and np.all(np.isinf(depth[quad < 0]))


def test_facade_point_projects_to_its_texel(arrays, scene, camera):
    # A point on building_a's front facade at texture coordinates (a, b).
    q = scene.names.index("building_a.front")
    a, b = 0.43, 0.61
    point = scene.origins[q] + a * scene.u[q] + b * scene.v[q]
    pos = np.array([9.0, 0.5, 3.0])
    rot = np.asarray(ov.geometry.yaw_rotation(0.05))
    proj = ov.geometry.project_points(camera, point[None], pos, rot)
    u, v = np.asarray(proj.pixels[0])
    # Render with the principal point shifted so that the point falls on a pixel centre.
    cam = camera.replace(cx=camera.cx + (round(u) - u), cy=camera.cy + (round(v) - v))
    r = ov.world.render.render(arrays, cam, pos, rot)
    col, row = int(round(u)), int(round(v))
    assert int(r.quad[row, col]) == q
    assert float(r.depth[row, col]) == pytest.approx(float(proj.depth[0]), rel=1e-9)
    # Expected colour: bilinear lookup of level 0 (the footprint here is below a texel).
    tex = scene.mip_levels[0][scene.texture_index[q]]
    size = tex.shape[0]
    x, y = a * size - 0.5, (1 - b) * size - 0.5
    x0, y0 = int(np.floor(x)), int(np.floor(y))
    wx, wy = x - x0, y - y0
    ref = (
        (1 - wx) * (1 - wy) * tex[y0, x0]
        + wx * (1 - wy) * tex[y0, x0 + 1]
        + (1 - wx) * wy * tex[y0 + 1, x0]
        + wx * wy * tex[y0 + 1, x0 + 1]
    )
    np.testing.assert_allclose(np.asarray(r.bgr[row, col]) / 255.0, ref, atol=3 / 255)


def test_render_under_vmap_matches_single(arrays, camera, views):
    poses = np.stack([START, GOAL])
    rots = np.broadcast_to(np.eye(3), (2, 3, 3))
    batch = jax.jit(jax.vmap(lambda p, r: ov.world.render.render(arrays, camera, p, r)))(
        poses, rots
    )
    np.testing.assert_array_equal(batch.gray[1], views["goal"].gray)
    assert batch.bgr.shape == (2, 480, 640, 3) and batch.bgr.dtype == jnp.uint8
    gray_cv = cv2.cvtColor(np.asarray(views["goal"].bgr), cv2.COLOR_BGR2GRAY)
    assert np.abs(gray_cv.astype(int) - np.asarray(views["goal"].gray).astype(int)).max() <= 1


def test_render_bad_input(arrays, camera):
    with pytest.raises(ValueError, match="position"):
        ov.world.render.render(arrays, camera, np.zeros(2), np.eye(3))
    with pytest.raises(ValueError, match="non-finite"):
        ov.world.render.render(arrays, camera, np.array([0, 0, math.nan]), np.eye(3))
    with pytest.raises(TypeError, match="SceneArrays"):
        ov.world.render.render(None, camera, np.zeros(3), np.eye(3))


def test_render_refuses_a_pose_that_is_not_a_rotation(arrays, camera, scene):
    """A scaled or sheared "rotation" would give wrong depths, silently."""
    renderer = ov.world.Renderer(scene, camera)
    for bad in (1.1 * np.eye(3), np.diag([1.0, 1.0, -1.0]), np.eye(3) + 1e-3 * np.ones((3, 3))):
        with pytest.raises(ValueError, match="rotation"):
            ov.world.render.render(arrays, camera, GOAL, bad)
        with pytest.raises(ValueError, match="rotation"):
            renderer(GOAL, bad)
    with pytest.raises(ValueError, match="non-finite"):
        renderer(np.array([np.inf, 0.0, 0.0]), np.eye(3))
    big = ov.Camera.from_fov(1.0, 8000, 6000)  # a valid camera, too large to render
    with pytest.raises(ValueError, match="renderer draws at most"):
        ov.world.render.render(arrays, big, GOAL, np.eye(3))
    with pytest.raises(ValueError, match="renderer draws at most"):
        ov.world.Renderer(scene, big)


def test_a_moved_body_renders_as_the_scene_moved_on_the_host(scene, camera):
    """A rigid body drawn at (R, t) per call (Renderer(body=...), move_body) is the
    scene with the body's quads moved on the host: the same depths and quads seen."""
    import dataclasses

    platform = ov.load_scene(ov.world.packaged_scene_path("platform.json"))
    rot = np.asarray(ov.geometry.yaw_rotation(0.3))
    shift = np.array([6.0, 1.5, 0.0])
    moved = dataclasses.replace(
        platform,
        origins=platform.origins @ rot.T + shift,
        u=platform.u @ rot.T,
        v=platform.v @ rot.T,
    )
    host = ov.world.Renderer(ov.world.combine_scenes(scene, moved), camera)
    pose = (np.array([2.0, 0.5, 1.4]), np.asarray(ov.geometry.yaw_rotation(0.2)))
    want = host(*pose)
    got = ov.world.Renderer(scene, camera, body=platform)(*pose, body_pose=(rot, shift))
    body = got.quad >= len(scene.names)
    assert body.mean() > 0.05  # the platform fills part of the view
    assert np.mean(got.quad == want.quad) > 0.999
    same = got.quad == want.quad
    np.testing.assert_allclose(got.depth[same & body], want.depth[same & body], rtol=1e-4)
    with pytest.raises(ValueError, match="has no body"):
        host(*pose, body_pose=(rot, shift))
    with pytest.raises(ValueError, match="rotation"):
        ov.world.Renderer(scene, camera, body=platform)(*pose, body_pose=(2 * rot, shift))
