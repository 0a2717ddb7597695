"""The 4-DoF upright PnP with RANSAC (ovs_jax.perception.pnp)."""

import math
from pathlib import Path

import numpy as np
import pytest

import ovs_jax as ov
from ovs_jax.perception import pnp
from ovs_jax.perception.pnp import gravity_from_body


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
    p_g = pc_goal @ (np.asarray(ov.geometry.yaw_rotation(yaw)) @ r_bc).T + t
    r_gc = np.asarray(gravity_from_body(roll, pitch)) @ r_bc
    p_cur = p_g @ r_gc
    obs = pix_goal + (rng.normal(0, noise, pix_goal.shape) if noise > 0 else 0.0)
    k = int(outlier_frac * n)
    obs[:k] = rng.uniform([0, 0], [639, 479], size=(k, 2))
    return cam, p_cur, obs, t, yaw, roll, pitch


def test_exact_recovery_noise_free():
    cam, p, pix, t, yaw, roll, pitch = synthetic(60, 0.0, 0.0)
    res = ov.perception.solve_pnp_4dof(p, pix, cam, roll=roll, pitch=pitch)
    assert int(res.status) == ov.perception.PnPStatus.OK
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
    rows = np.asarray(pnp.linear_rows(p_g, d))
    system = np.concatenate([rows[0, 1:], rows[1, 1:]])  # 2 rows per point
    poses, ok = pnp.minimal_poses(system)
    err = [np.abs(np.asarray(q) - np.r_[t, yaw]).max() for q, o in zip(poses, ok, strict=True) if o]
    assert min(err) < 1e-9


def test_outliers_and_noise_at_5m():
    cam, p, pix, t, yaw, roll, pitch = synthetic(200, 0.4, 1.0, depth=(4.0, 6.0), seed=3)
    res = ov.perception.solve_pnp_4dof(p, pix, cam, roll=roll, pitch=pitch, seed=1)
    assert int(res.status) == ov.perception.PnPStatus.OK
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
        res = ov.perception.solve_pnp_4dof(p, pix, cam, roll=roll, pitch=pitch, seed=seed)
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
        return pnp.jacobian_rows(v, pts, pix, sqrt_w, cam, r_bc)[:, 8:]

    rows = pnp.jacobian_rows(x, pts, pix, sqrt_w, cam, r_bc)
    res, jac = rows[:, 8:], np.stack([rows[:, :4], rows[:, 4:8]], 1)
    np.testing.assert_allclose(jac, jax.jacfwd(residual)(x), rtol=1e-10, atol=1e-9)
    proj, _ = pnp.project_goal_camera(x, pts, cam, r_bc)
    np.testing.assert_allclose(res, (np.asarray(proj) - pix) * sqrt_w[:, None], atol=1e-9)


def test_rolled_gauss_newton_equals_the_unrolled_one():
    """``unroll=False`` (the ideal loop's one copy of the step) is the same arithmetic."""
    import jax

    cam = ov.Camera.default()
    rng = np.random.default_rng(1)
    pts = rng.uniform([3, -2, -1], [7, 2, 1], (30, 3))
    truth = np.array([0.2, -0.1, 0.05, 0.1])
    pix = np.asarray(pnp.project_goal_camera(truth, pts, cam, cam.body_to_camera)[0])
    pix = pix + rng.normal(0, 0.5, pix.shape)
    mask = np.ones(30, bool)
    start = np.zeros(4)

    def run(unroll):
        fn = jax.jit(
            lambda p: pnp.gauss_newton_4dof(
                p, np.zeros(30), mask, pts, pix, cam, cam.body_to_camera, 4, unroll=unroll
            )
        )
        return fn(start)

    (pose_a, err_a), (pose_b, err_b) = run(True), run(False)
    np.testing.assert_allclose(pose_b, pose_a, rtol=0, atol=1e-12)
    np.testing.assert_allclose(err_b, err_a, rtol=0, atol=1e-9)
    np.testing.assert_allclose(pose_a, truth, atol=0.05)  # and it did converge


def test_preemptive_ransac_survives_a_second_structure():
    """Correspondences from a rendered closed-loop frame (tests/data/pnp_two_modes.npz:
    235 matches, 151 consistent with the true goal, 59 with a pose 5 m away along a
    facade). The preemptive stage ranks hypotheses on 32 random points; keeping only the
    best 8 for the full score failed for 11 of 2000 seeds (e.g. 102: that subset held
    few true inliers, all 8 came from the wrong structure, and in the closed loop the
    vehicle flew to it). Keeping 32 failed for none. Every seed here must find the
    true pose."""
    data = np.load(Path(__file__).parents[1] / "data" / "pnp_two_modes.npz")
    cam = ov.Camera.default()
    for seed in (102, 334, 592, 891, *range(12)):
        res = ov.perception.solve_pnp_4dof(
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
    res = ov.perception.solve_pnp_4dof(np.array([[0.0, 0.0, 5.0]]), np.array([[320.0, 240.0]]), cam)
    assert int(res.status) == ov.perception.PnPStatus.TOO_FEW_POINTS
    with pytest.raises(ValueError, match="min_inliers must be >= 3"):
        ov.perception.solve_pnp_4dof(np.zeros((5, 3)), np.zeros((5, 2)), cam, min_inliers=2)
    with pytest.raises(ValueError, match="points_3d"):
        ov.perception.solve_pnp_4dof(np.zeros((5, 2)), np.zeros((5, 2)), cam)
    with pytest.raises(ValueError, match="differ"):
        ov.perception.solve_pnp_4dof(np.zeros((5, 3)), np.zeros((4, 2)), cam)
    with pytest.raises(ValueError, match="non-finite"):
        ov.perception.solve_pnp_4dof(np.full((5, 3), np.nan), np.zeros((5, 2)), cam)


@pytest.mark.parametrize("n", [0, 1, 2])
def test_failures_return_no_pose(n):
    """0 points gave yaw 1.5708 with a failure status, and any 2 points fit the 2-point
    solver exactly (a pose 11 m off came back OK): a failure is NaN, 2 points too few."""
    cam = ov.Camera.default()
    rng = np.random.default_rng(0)
    pts = np.stack([rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), rng.uniform(4, 6, n)], -1)
    pix = rng.uniform(100, 400, (n, 2))
    res = ov.perception.solve_pnp_4dof(pts, pix, cam, min_inliers=3)
    assert int(res.status) == ov.perception.PnPStatus.TOO_FEW_POINTS
    assert np.all(np.isnan(res.position)) and np.isnan(res.yaw)
    assert np.all(np.isnan(res.T_cam_goal))
