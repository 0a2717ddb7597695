"""The goal pose from a goal image and the current image + depth
(ovs_jax.perception.goal_pose): a warped photograph with a known motion, and the
rendered default scenario."""

import math
from pathlib import Path

import cv2
import matplotlib
import numpy as np
import pytest

import ovs_jax as ov
from ovs_jax.perception import GoalPoseStatus

PHOTO = Path(matplotlib.get_data_path()) / "sample_data" / "grace_hopper.jpg"
START = np.array([0.0, 0.0, 2.0])
GOAL = np.array([8.0, 2.0, 2.0])


@pytest.fixture(scope="module")
def warped_photo():
    """The photo as a plane 4 m in front of the goal camera, seen after a known motion."""
    goal = cv2.imread(str(PHOTO), cv2.IMREAD_GRAYSCALE)
    h, w = goal.shape
    cam = ov.Camera.from_fov(math.radians(60.0), w, h)
    t, yaw, dist = np.array([0.4, 0.25, -0.15]), math.radians(4.0), 4.0
    r_bc = np.asarray(cam.body_to_camera)
    rot = r_bc.T @ np.asarray(ov.geometry.yaw_rotation(yaw)) @ r_bc  # T_cur_goal
    trans = r_bc.T @ t
    k = np.asarray(cam.K)
    n = np.array([0.0, 0.0, 1.0])
    hom = k @ (rot + np.outer(trans, n) / dist) @ np.linalg.inv(k)
    current = cv2.warpPerspective(goal, hom, (w, h), flags=cv2.INTER_LINEAR)
    n_c, d_c = rot @ n, dist + (rot @ n) @ trans
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    rays = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u)], -1)
    depth = d_c / (rays @ n_c)
    return cam, current, depth, goal, t, yaw


def test_goal_pose_from_warped_photograph(warped_photo):
    cam, current, depth, goal, t, yaw = warped_photo
    bgr = cv2.cvtColor(current, cv2.COLOR_GRAY2BGR)
    res = ov.estimate_goal_pose(bgr, depth, goal, cam)
    assert res.ok, res.status
    assert res.num_inliers >= 50
    np.testing.assert_allclose(res.position, t, atol=0.02)
    assert math.degrees(abs(res.yaw - yaw)) < 0.3
    assert res.points_world.shape == (res.num_inliers, 3)
    assert res.goal_pixels.shape == (res.num_inliers, 2)
    # ORB works too, and float images in [0, 1] are accepted.
    res2 = ov.estimate_goal_pose(current / 255.0, depth, goal, cam, detector="orb")
    assert res2.ok and np.abs(res2.position - t).max() < 0.05


def test_goal_pose_failures_are_statuses(warped_photo):
    cam, current, depth, goal, t, yaw = warped_photo
    blank = np.zeros_like(goal)
    res = ov.estimate_goal_pose(blank, depth, goal, cam)
    assert res.status == GoalPoseStatus.NO_FEATURES and not res.ok
    assert np.all(np.isnan(res.position))
    res = ov.estimate_goal_pose(current, np.full_like(depth, np.nan), goal, cam)
    assert res.status == GoalPoseStatus.TOO_FEW_CORRESPONDENCES
    res = ov.estimate_goal_pose(current, np.zeros_like(depth), goal, cam)
    assert res.status == GoalPoseStatus.TOO_FEW_CORRESPONDENCES
    noise = np.random.default_rng(0).integers(0, 256, goal.shape).astype(np.uint8)
    res = ov.estimate_goal_pose(noise, depth, goal, cam, ratio=0.05)
    assert res.status in (
        GoalPoseStatus.NO_MATCHES,
        GoalPoseStatus.TOO_FEW_INLIERS,
    )
    assert not res.ok and np.all(np.isnan(res.position))
    with pytest.raises(ValueError, match="image has size"):
        ov.estimate_goal_pose(current[:100], depth, goal, cam)
    with pytest.raises(ValueError, match="depth"):
        ov.estimate_goal_pose(current, depth[:100], goal, cam)
    with pytest.raises(TypeError, match="image"):
        ov.estimate_goal_pose("current.png", depth, goal, cam)


def test_few_valid_depths_fail_without_a_new_program(warped_photo):
    """Fewer matches with a valid depth than ``min_inliers`` (5 of 8): TOO_FEW_INLIERS,
    from the same compiled PnP program as every other call (``min_inliers`` is static:
    a program per value compiled in the middle of a flight, seconds)."""
    cam, current, depth, goal, _, _ = warped_photo
    pixels = ov.perception.match_features(current, goal).pixels
    few = np.full_like(depth, np.inf)
    for u, v in np.rint(pixels[:5]).astype(int):
        few[v, u] = depth[v, u]
    rng = np.random.default_rng(0)  # the program of 5 points (64 slots), min_inliers = 8
    ov.perception.solve_pnp_4dof(rng.uniform(1, 3, (5, 3)), rng.uniform(0, 300, (5, 2)), cam,
                                 min_inliers=8)  # fmt: skip
    core = ov.perception.pnp._pnp_core
    programs = core._cache_size()
    res = ov.estimate_goal_pose(current, few, goal, cam)
    assert res.status == GoalPoseStatus.TOO_FEW_INLIERS and 3 <= res.num_valid_depth < 8
    assert core._cache_size() == programs


@pytest.fixture(scope="module")
def views(camera):
    arrays = ov.world.scene_arrays(ov.load_scene())
    rot = np.asarray(ov.geometry.yaw_rotation(0.0))
    return {
        name: ov.world.render.render(arrays, camera, pos, rot)
        for name, pos in (("start", START), ("goal", GOAL))
    }


def test_sift_matches_between_start_and_goal_views(views, camera):
    start, goal = views["start"], views["goal"]
    m = ov.perception.match_features(np.asarray(start.bgr), np.asarray(goal.bgr))
    pts, valid = ov.perception.features.backproject_depth(camera, m.pixels, np.asarray(start.depth))
    # True reprojection of each current keypoint into the goal camera.
    r_bc = np.asarray(camera.body_to_camera)
    p_w = pts @ r_bc.T + START
    proj = ov.geometry.project_points(camera, p_w, GOAL, np.eye(3))
    err = np.linalg.norm(np.asarray(proj.pixels) - m.goal_pixels, axis=-1)
    correct = valid & (err < 3.0)
    assert int(correct.sum()) >= 50, (len(m.pixels), int(correct.sum()))


def test_goal_pose_from_rendered_start_view(views, camera):
    # The whole front end on the default scenario: start view + depth vs goal view.
    start, goal = views["start"], views["goal"]
    res = ov.estimate_goal_pose(
        np.asarray(start.bgr), np.asarray(start.depth), np.asarray(goal.bgr), camera
    )
    assert res.ok and res.num_inliers >= 50
    np.testing.assert_allclose(res.position, GOAL - START, atol=0.05)
    assert abs(math.degrees(res.yaw)) < 0.3
