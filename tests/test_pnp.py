import math
from pathlib import Path

import cv2
import matplotlib
import numpy as np
import pytest

import ovs_jax as ov
from ovs_jax import _pnp
from ovs_jax._pnp import gravity_from_body

PHOTO = Path(matplotlib.get_data_path()) / "sample_data" / "grace_hopper.jpg"


def synthetic(n, outlier_frac, noise, *, roll=0.05, pitch=-0.08, seed=0, depth=(3.0, 7.0), yaw=0.3):
    """Points in the current camera frame and their goal pixels for a known upright goal."""
    cam = ov.Camera.default()
    rng = np.random.default_rng(seed)
    t = np.array([1.5, -0.7, 0.3])
    pix_goal = rng.uniform([0, 0], [639, 479], size=(n, 2))
    z = rng.uniform(*depth, n)
    r_bc = np.asarray(cam.body_to_camera)
    pc_goal = np.stack(
        [(pix_goal[:, 0] - cam.cx) * z / cam.fx, (pix_goal[:, 1] - cam.cy) * z / cam.fy, z], -1
    )
    p_g = pc_goal @ (np.asarray(ov.yaw_rotation(yaw)) @ r_bc).T + t
    r_gc = np.asarray(gravity_from_body(roll, pitch)) @ r_bc
    p_cur = p_g @ r_gc
    obs = pix_goal + (rng.normal(0, noise, pix_goal.shape) if noise > 0 else 0.0)
    k = int(outlier_frac * n)
    obs[:k] = rng.uniform([0, 0], [639, 479], size=(k, 2))
    return cam, p_cur, obs, t, yaw, roll, pitch


def test_exact_recovery_noise_free():
    cam, p, pix, t, yaw, roll, pitch = synthetic(60, 0.0, 0.0)
    res = ov.solve_pnp_4dof(p, pix, cam, roll=roll, pitch=pitch)
    assert int(res.status) == ov.PnPStatus.OK
    np.testing.assert_allclose(res.position, t, atol=1e-9)
    assert abs(float(res.yaw) - yaw) < 1e-9
    assert int(res.num_inliers) == 60 and float(res.rmse) < 1e-6


def test_minimal_two_point_solver_is_exact():
    cam, p, pix, t, yaw, roll, pitch = synthetic(2, 0.0, 0.0, roll=0.0, pitch=0.0)
    r_bc = np.asarray(cam.body_to_camera)
    kinv = np.stack([(pix[:, 0] - cam.cx) / cam.fx, (pix[:, 1] - cam.cy) / cam.fy, np.ones(2)], -1)
    d = kinv @ r_bc.T
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    p_g = p @ r_bc.T
    rows = np.asarray(_pnp._linear_rows(p_g, d))
    system = np.concatenate([rows[0, 1:], rows[1, 1:]])  # 2 rows per point
    poses, ok = _pnp._minimal_poses(system)
    err = [np.abs(np.asarray(q) - np.r_[t, yaw]).max() for q, o in zip(poses, ok, strict=True) if o]
    assert min(err) < 1e-9


def test_outliers_and_noise_at_5m():
    cam, p, pix, t, yaw, roll, pitch = synthetic(200, 0.4, 1.0, depth=(4.0, 6.0), seed=3)
    res = ov.solve_pnp_4dof(p, pix, cam, roll=roll, pitch=pitch, seed=1)
    assert int(res.status) == ov.PnPStatus.OK
    assert np.abs(np.asarray(res.position) - t).max() <= 0.01
    assert math.degrees(abs(float(res.yaw) - yaw)) <= 0.2
    inl = np.asarray(res.inliers)
    assert inl[80:].mean() > 0.95 and inl[:80].mean() < 0.1  # the first 40 % are outliers
    # T_cam_goal maps the goal camera into the current one.
    r_gc = np.asarray(gravity_from_body(roll, pitch) @ cam.body_to_camera)
    np.testing.assert_allclose(np.asarray(res.T_cam_goal)[:3, 3], r_gc.T @ t, atol=0.01)


@pytest.mark.parametrize("yaw", [3.1, -3.1])
def test_yaw_is_wrapped_near_pi(yaw):
    """The minimal solver's roots span (-2π, 2π]; the reported ψ is in (-π, π]
    (before the fix, 3.1 came back as 3.1 - 2π for most seeds)."""
    for seed in range(4):
        cam, p, pix, t, _, roll, pitch = synthetic(60, 0.3, 1.0, seed=seed, yaw=yaw)
        res = ov.solve_pnp_4dof(p, pix, cam, roll=roll, pitch=pitch, seed=seed)
        assert -math.pi < float(res.yaw) <= math.pi
        assert abs(float(res.yaw) - yaw) < math.radians(0.5)


def test_hand_jacobian_matches_autodiff():
    """The refinement's by-hand Jacobian equals jax.jacfwd of its residual."""
    import jax

    cam = ov.Camera.default().replace(pitch=0.2)
    r_bc = cam.body_to_camera
    rng = np.random.default_rng(0)
    pts = rng.uniform([3, -2, -1], [7, 2, 1], (40, 3))
    pix = rng.uniform(0, 600, (40, 2))
    sqrt_w = np.sqrt(rng.uniform(0.5, 1.0, 40))
    x = np.array([0.3, -0.2, 0.1, 0.4])

    def residual(v):
        return _pnp._jacobian_rows(v, pts, pix, sqrt_w, cam, r_bc)[:, 8:]

    rows = _pnp._jacobian_rows(x, pts, pix, sqrt_w, cam, r_bc)
    res, jac = rows[:, 8:], np.stack([rows[:, :4], rows[:, 4:8]], 1)
    np.testing.assert_allclose(jac, jax.jacfwd(residual)(x), rtol=1e-10, atol=1e-9)
    proj, _ = _pnp._project(x, pts, cam, r_bc)
    np.testing.assert_allclose(res, (np.asarray(proj) - pix) * sqrt_w[:, None], atol=1e-9)


def test_preemptive_ransac_survives_a_second_structure():
    """Correspondences from a rendered closed-loop frame (tests/data/pnp_two_modes.npz:
    235 matches, 151 consistent with the true goal, 59 with a pose 5 m away along a
    facade). The preemptive stage ranks hypotheses on 32 random points; keeping only the
    best 8 for the full score failed for 11 of 2000 seeds (e.g. 102: that subset held
    few true inliers, all 8 came from the wrong structure, and in the closed loop the
    vehicle flew to it). Keeping 32 failed for none. Every seed here must find the
    true pose."""
    data = np.load(Path(__file__).parent / "data" / "pnp_two_modes.npz")
    cam = ov.Camera.default()
    for seed in (102, 334, 592, 891, *range(12)):
        res = ov.solve_pnp_4dof(
            data["points_c"],
            data["goal_pixels"],
            cam,
            roll=float(data["roll"]),
            pitch=float(data["pitch"]),
            seed=seed,
        )
        assert np.linalg.norm(np.asarray(res.position) - data["true_position"]) < 0.05, seed
        assert int(res.num_inliers) >= 140


def test_too_few_points_and_bad_input():
    cam = ov.Camera.default()
    res = ov.solve_pnp_4dof(np.array([[0.0, 0.0, 5.0]]), np.array([[320.0, 240.0]]), cam)
    assert int(res.status) == ov.PnPStatus.TOO_FEW_POINTS
    with pytest.raises(ValueError, match="points_3d"):
        ov.solve_pnp_4dof(np.zeros((5, 2)), np.zeros((5, 2)), cam)
    with pytest.raises(ValueError, match="differ"):
        ov.solve_pnp_4dof(np.zeros((5, 3)), np.zeros((4, 2)), cam)
    with pytest.raises(ValueError, match="non-finite"):
        ov.solve_pnp_4dof(np.full((5, 3), np.nan), np.zeros((5, 2)), cam)


@pytest.fixture(scope="module")
def warped_photo():
    """The photo as a plane 4 m in front of the goal camera, seen after a known motion."""
    goal = cv2.imread(str(PHOTO), cv2.IMREAD_GRAYSCALE)
    h, w = goal.shape
    cam = ov.Camera.from_fov(math.radians(60.0), w, h)
    t, yaw, dist = np.array([0.4, 0.25, -0.15]), math.radians(4.0), 4.0
    r_bc = np.asarray(cam.body_to_camera)
    rot = r_bc.T @ np.asarray(ov.yaw_rotation(yaw)) @ r_bc  # T_cur_goal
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
    assert res.status == ov.GoalPoseStatus.NO_FEATURES and not res.ok
    assert np.all(np.isnan(res.position))
    res = ov.estimate_goal_pose(current, np.full_like(depth, np.nan), goal, cam)
    assert res.status == ov.GoalPoseStatus.TOO_FEW_CORRESPONDENCES
    res = ov.estimate_goal_pose(current, np.zeros_like(depth), goal, cam)
    assert res.status == ov.GoalPoseStatus.TOO_FEW_CORRESPONDENCES
    noise = np.random.default_rng(0).integers(0, 256, goal.shape).astype(np.uint8)
    res = ov.estimate_goal_pose(noise, depth, goal, cam, ratio=0.05)
    assert res.status in (ov.GoalPoseStatus.NO_MATCHES, ov.GoalPoseStatus.TOO_FEW_INLIERS)
    assert not res.ok and np.all(np.isnan(res.position))
    with pytest.raises(ValueError, match="image has size"):
        ov.estimate_goal_pose(current[:100], depth, goal, cam)
    with pytest.raises(ValueError, match="depth"):
        ov.estimate_goal_pose(current, depth[:100], goal, cam)
    with pytest.raises(TypeError, match="image"):
        ov.estimate_goal_pose("current.png", depth, goal, cam)
    with pytest.raises(ValueError, match="empty"):
        ov.match_features(np.zeros((0, 0), np.uint8), goal)
    with pytest.raises(ValueError, match="detector"):
        ov.match_features(current, goal, detector="surf")


def test_backproject_depth_skips_invalid():
    cam = ov.Camera.default()
    depth = np.full((480, 640), 5.0)
    depth[10, 20] = np.nan
    depth[11, 20] = -1.0
    depth[12, 20] = np.inf
    pix = np.array([[20.2, 10.1], [20.0, 11.0], [19.6, 12.4], [-3.0, 5.0], [320.0, 240.0]])
    pts, valid = ov.backproject_depth(cam, pix, depth)
    np.testing.assert_array_equal(valid, [False, False, False, False, True])
    np.testing.assert_allclose(
        pts[4], [(320 - cam.cx) * 5 / cam.fx, (240 - cam.cy) * 5 / cam.fy, 5.0]
    )
    assert np.isfinite(pts).all() and np.all(pts[:4] == 0.0)
