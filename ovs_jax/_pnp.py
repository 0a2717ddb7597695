"""Constrained 4-DoF PnP: an upright goal pose (position + yaw) with RANSAC + Gauss–Newton.

Frames. The current body's gravity-aligned frame G has the current body origin
and heading, z up (DESIGN.md §1). With the IMU's roll φ and pitch θ of the
current body, ``R_GB = Ry(θ) Rx(φ)``. A 3D point measured in the current
camera's optical frame is ``P_G = R_GB R_BC P_C``. The goal body is upright in
G: position t, attitude ``Rz(ψ)``; the goal camera sees

    Q = R_BCᵀ Rz(ψ)ᵀ (P_G - t),   p = (fx Q_x/Q_z + cx, fy Q_y/Q_z + cy).

Minimal solver (upright P2P). Let d_i = R_BC K⁻¹ (p_i, 1) be the goal-pixel
bearing in the goal body frame. With ``x = (cos ψ, sin ψ, t', 1)``,
``t' = Rz(ψ)ᵀ t``, ``Rz(ψ)ᵀ(P - t) = M(P) x`` is linear in x, and the collinearity
``d_i × M(P_i) x = 0`` gives two independent linear equations per point. Two
points give 4 equations; eliminating t' (3 unknowns) with the left null vector
of its coefficient block leaves one linear equation in (cos ψ, sin ψ), a line
meeting the unit circle in up to two headings: up to two poses per sample.

RANSAC scores every hypothesis (``iterations`` samples × 2 roots, all at once,
vectorized) with the MSAC cost ``Σ min(e², τ²)``, preemptively: all on 32
random points, the best 8 on all points. The best pose is refined by
Gauss–Newton on the inliers' reprojection error (re-selecting inliers once).
"""

from __future__ import annotations

import enum
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._camera import DEFAULT_NEAR, Camera
from ._rotations import pitch_rotation, roll_rotation, yaw_rotation
from ._validation import as_float_array, check_int, check_positive

PREEMPTIVE_POINTS = 32
"""RANSAC scores every hypothesis on this many random points first ..."""
PREEMPTIVE_KEEP = 8
"""... and only the best this many on all points (preemptive RANSAC)."""


class PnPStatus(enum.IntEnum):
    """Result codes of :func:`solve_pnp_4dof`."""

    OK = 0
    TOO_FEW_POINTS = 1
    TOO_FEW_INLIERS = 2
    NONFINITE = 3


class PnPResult(NamedTuple):
    """Goal pose from :func:`solve_pnp_4dof`.

    Attributes:
      position: ``(3,)`` goal body position in the current gravity-aligned frame G.
      yaw: ``()`` goal heading ψ relative to the current heading [rad].
      T_cam_goal: ``(4, 4)`` pose of the goal camera in the current camera frame
        (``X_cur = T_cam_goal @ X_goal``).
      inliers: ``(N,)`` bool (a NumPy array).
      num_inliers: ``()`` int.
      rmse: ``()`` RMS reprojection error of the inliers [px].
      status: ``()`` int, a :class:`PnPStatus`.
    """

    position: jax.Array
    yaw: jax.Array
    T_cam_goal: jax.Array
    inliers: jax.Array
    num_inliers: jax.Array
    rmse: jax.Array
    status: jax.Array


def gravity_from_body(roll, pitch):
    """``R_GB = Ry(pitch) Rx(roll)``: current body attitude without its heading."""
    return pitch_rotation(pitch) @ roll_rotation(roll)


def _project(params, points_g, camera: Camera, r_bc):
    """Pixels and depth of G-frame points in the goal camera at params (t, ψ)."""
    t, yaw = params[:3], params[3]
    q = (points_g - t) @ yaw_rotation(yaw) @ r_bc  # rows: R_BCᵀ Rz(ψ)ᵀ (P - t)
    z = q[:, 2]
    zs = jnp.where(z > DEFAULT_NEAR, z, 1.0)
    pix = jnp.stack(
        [camera.fx * q[:, 0] / zs + camera.cx, camera.fy * q[:, 1] / zs + camera.cy], -1
    )
    return pix, z


def _errors(params, points_g, pixels, camera, r_bc):
    pix, z = _project(params, points_g, camera, r_bc)
    e = jnp.linalg.norm(pix - pixels, axis=-1)
    return jnp.where(z > DEFAULT_NEAR, e, jnp.inf)


def _linear_rows(points_g, bearings):
    """``hat(d_i) M(P_i)``: ``(N, 3), (N, 3) -> (N, 3, 6)``."""
    px, py, pz = points_g[:, 0], points_g[:, 1], points_g[:, 2]
    o, z = jnp.ones_like(px), jnp.zeros_like(px)
    m = jnp.stack(
        [
            jnp.stack([px, py, -o, z, z, z], -1),
            jnp.stack([py, -px, z, -o, z, z], -1),
            jnp.stack([z, z, z, z, -o, pz], -1),
        ],
        -2,
    )  # (N, 3, 6)
    d = bearings
    hat_d = jnp.stack(
        [
            jnp.stack([z, -d[:, 2], d[:, 1]], -1),
            jnp.stack([d[:, 2], z, -d[:, 0]], -1),
            jnp.stack([-d[:, 1], d[:, 0], z], -1),
        ],
        -2,
    )
    return jnp.einsum("nij,njk->nik", hat_d, m)


def _pose_from_x(x):
    c, s = x[0], x[1]
    yaw = jnp.arctan2(s, c)
    t = yaw_rotation(yaw) @ x[2:5]
    return jnp.concatenate([t, yaw[None]])


def _cross_inverse_sym(m):
    """Inverse of a 3×3 matrix by its adjugate (cross products of columns), elementwise."""
    c0, c1, c2 = m[:, 0], m[:, 1], m[:, 2]
    adj = jnp.stack([jnp.cross(c1, c2), jnp.cross(c2, c0), jnp.cross(c0, c1)])  # rows
    det = jnp.dot(c0, adj[0])
    return adj / jnp.where(jnp.abs(det) > 1e-300, det, 1e-300), det


def _minimal_poses(system):
    """Two candidate poses ``(2, 4)`` and validity ``(2,)`` from a 2-point system (4, 6).

    The system reads ``B (cos ψ, sin ψ) - H t' + a₆ = 0`` with H ``(4, 3)`` (rows of
    ``hat(d_i)``). The left null vector y of H (its 3×3 cofactors, no SVD or LU)
    eliminates t': ``yᵀB (cos ψ, sin ψ) = -yᵀa₆``, a line meeting the unit circle
    in up to two headings; then ``t' = (HᵀH)⁻¹ Hᵀ (B (c, s) + a₆)`` and t = Rz(ψ) t'.
    """
    bmat, hmat, a6 = system[:, :2], -system[:, 2:5], system[:, 5]
    # Left null vector of H: y_i = (-1)^i det(H without row i).
    minors = []
    for i in range(4):
        rows = [r for r in range(4) if r != i]
        sub = hmat[jnp.array(rows)]
        minors.append((-1.0) ** i * jnp.dot(sub[0], jnp.cross(sub[1], sub[2])))
    y = jnp.stack(minors)
    alpha, beta = y @ bmat
    gamma = -jnp.dot(y, a6)
    r = jnp.sqrt(alpha * alpha + beta * beta)
    ratio = gamma / jnp.where(r > 1e-300, r, 1e-300)
    phi = jnp.arctan2(beta, alpha)
    spread = jnp.arccos(jnp.clip(ratio, -1.0, 1.0))
    yaws = jnp.stack([phi + spread, phi - spread])
    hth_inv, det = _cross_inverse_sym(hmat.T @ hmat)

    def pose(yaw):
        rhs = bmat @ jnp.stack([jnp.cos(yaw), jnp.sin(yaw)]) + a6
        t_local = hth_inv @ (hmat.T @ rhs)
        return jnp.concatenate([yaw_rotation(yaw) @ t_local, yaw[None]])

    poses = jax.vmap(pose)(yaws)
    ok = (
        jnp.all(jnp.isfinite(poses), -1)
        & (jnp.abs(ratio) <= 1.0 + 1e-9)
        & (r > 1e-300)
        & (jnp.abs(det) > 1e-300)
    )
    return jnp.where(ok[:, None], poses, 0.0), ok


def _gauss_newton(params, points_g, pixels, weights, camera, r_bc, iterations: int):
    """Fixed-count LM-damped Gauss–Newton on ``Σ w_i ‖proj_i - p_i‖²`` over (t, ψ)."""

    def residual(p):
        pix, _ = _project(p, points_g, camera, r_bc)
        return ((pix - pixels) * jnp.sqrt(weights)[:, None]).reshape(-1)

    def step(_, p):
        r = residual(p)
        j = jax.jacfwd(residual)(p)
        h = j.T @ j
        g = j.T @ r
        delta = -jnp.linalg.solve(h + 1e-9 * (jnp.trace(h) + 1.0) * jnp.eye(4), g)
        new = p + delta
        better = jnp.sum(residual(new) ** 2) <= jnp.sum(r * r)
        return jnp.where(better & jnp.all(jnp.isfinite(new)), new, p)

    return jax.lax.fori_loop(0, iterations, step, params)


@functools.partial(jax.jit, static_argnames=("iterations", "refine_iterations", "min_inliers"))
def _pnp_core(
    points_c,
    pixels,
    valid,
    camera: Camera,
    roll,
    pitch,
    threshold,
    seed,
    *,
    iterations: int,
    refine_iterations: int,
    min_inliers: int,
):
    key = jax.random.key(seed)
    weights = valid
    valid = valid > 0
    r_bc = camera.body_to_camera
    r_gb = gravity_from_body(roll, pitch)
    points_g = points_c @ (r_gb @ r_bc).T
    kinv_pix = jnp.stack(
        [
            (pixels[:, 0] - camera.cx) / camera.fx,
            (pixels[:, 1] - camera.cy) / camera.fy,
            jnp.ones_like(pixels[:, 0]),
        ],
        -1,
    )
    bearings = kinv_pix @ r_bc.T
    bearings = bearings / jnp.linalg.norm(bearings, axis=-1, keepdims=True)
    rows = _linear_rows(points_g, bearings)  # (N, 3, 6)
    n = points_c.shape[0]
    del weights
    n_pad = n
    # Valid points come first (solve_pnp_4dof pads at the end): sample 2 distinct of them.
    num_valid = jnp.maximum(jnp.sum(valid), 2)
    k1, k2 = jax.random.split(key)
    i = jax.random.randint(k1, (iterations,), 0, num_valid)
    j = jax.random.randint(k2, (iterations,), 0, num_valid - 1)
    j = j + (j >= i)
    # Per point keep the two rows of hat(d) M that do not drop d's largest component.
    drop = jnp.argmax(jnp.abs(bearings), -1)  # row k of hat(d) lacks d_k
    keep = jnp.stack([jnp.where(drop == 0, 1, 0), jnp.where(drop == 2, 1, 2)], -1)  # (N, 2)
    rows2 = jnp.take_along_axis(rows, keep[:, :, None], axis=1)  # (N, 2, 6)
    systems = jnp.concatenate([rows2[i], rows2[j]], axis=1)  # (H, 4, 6)
    poses, ok = jax.vmap(_minimal_poses)(systems)  # (H, 2, 4), (H, 2)
    poses, ok = poses.reshape(-1, 4), ok.reshape(-1)
    # Preemptive scoring: every hypothesis on a random subset of the valid points,
    # then the best few on all of them (MSAC cost Σ min(e², τ²)).
    sub = jax.random.randint(
        jax.random.fold_in(key, 7), (min(PREEMPTIVE_POINTS, n_pad),), 0, num_valid
    )

    def msac_cost(p, pts, pix, mask):
        e = _errors(p, pts, pix, camera, r_bc)
        return jnp.sum(jnp.where(mask, jnp.minimum(e, threshold) ** 2, 0.0), -1)

    quick = jax.vmap(lambda p: msac_cost(p, points_g[sub], pixels[sub], valid[sub]))(poses)
    quick = jnp.where(ok & jnp.isfinite(quick), quick, jnp.inf)
    top = jnp.argsort(quick)[:PREEMPTIVE_KEEP]
    msac = jax.vmap(lambda p: msac_cost(p, points_g, pixels, valid))(poses[top])
    msac = jnp.where(jnp.isfinite(quick[top]) & jnp.isfinite(msac), msac, jnp.inf)
    poses = poses[top]
    best = poses[jnp.argmin(msac)]

    def refine(p):
        inl = valid & (_errors(p, points_g, pixels, camera, r_bc) < threshold)
        return _gauss_newton(
            p, points_g, pixels, inl.astype(p.dtype), camera, r_bc, refine_iterations
        )

    pose = refine(refine(best))
    e = _errors(pose, points_g, pixels, camera, r_bc)
    inliers = valid & (e < threshold)
    num = jnp.sum(inliers)
    rmse = jnp.sqrt(jnp.sum(jnp.where(inliers, e, 0.0) ** 2) / jnp.maximum(num, 1))
    status = jnp.where(
        ~jnp.all(jnp.isfinite(pose)) | ~jnp.isfinite(jnp.min(msac)),
        PnPStatus.NONFINITE,
        jnp.where(num < min_inliers, PnPStatus.TOO_FEW_INLIERS, PnPStatus.OK),
    )
    status = jnp.where(jnp.sum(valid) < 2, PnPStatus.TOO_FEW_POINTS, status)
    # T_cam_goal: goal camera (R_G,Cg = Rz(ψ) R_BC, origin t) in the current camera frame.
    r_g_cc = r_gb @ r_bc
    rot = r_g_cc.T @ yaw_rotation(pose[3]) @ r_bc
    trans = r_g_cc.T @ pose[:3]
    t_cam_goal = jnp.eye(4, dtype=pose.dtype).at[:3, :3].set(rot).at[:3, 3].set(trans)
    return PnPResult(pose[:3], pose[3], t_cam_goal, inliers, num, rmse, status.astype(jnp.int32))


def _bucket(n: int) -> int:
    """Pad sizes to a multiple of 64 (powers of two above 512) so that varying match
    counts reuse a few compiled shapes."""
    if n > 512:
        return 1 << (n - 1).bit_length()
    return max(64, -(-n // 64) * 64)


def solve_pnp_4dof(
    points_3d,
    pixels,
    camera: Camera,
    *,
    roll: float = 0.0,
    pitch: float = 0.0,
    threshold: float = 10.0,
    iterations: int = 200,
    refine_iterations: int = 4,
    min_inliers: int = 4,
    seed: int = 0,
) -> PnPResult:
    """Upright (4-DoF) goal camera pose from 3D points and their goal pixels.

    Args:
      points_3d: ``(N, 3)`` points in the *current camera's* optical frame [m]
        (from depth back-projection).
      pixels: ``(N, 2)`` their pixels in the goal image.
      camera: :class:`Camera` (same intrinsics and mount for both images).
      roll, pitch: current body roll and pitch relative to gravity [rad] (IMU).
      threshold: RANSAC inlier threshold [px] (authors: 10).
      iterations: RANSAC samples of 2 points (authors: 200).
      refine_iterations: Gauss–Newton iterations per refinement round.
      min_inliers: fewer inliers gives status TOO_FEW_INLIERS.
      seed: PRNG seed for the samples.

    Returns:
      :class:`PnPResult`; the goal's position and yaw are in the current
      gravity-aligned body frame G. ``inliers`` has length N.
    """
    pts = as_float_array(points_3d, "points_3d", (None, 3))
    pix = as_float_array(pixels, "pixels", (None, 2))
    if pts.shape[0] != pix.shape[0]:
        raise ValueError(f"points_3d {pts.shape} and pixels {pix.shape} differ in length")
    check_positive(threshold, "threshold")
    iterations = check_int(iterations, "iterations", minimum=1)
    refine_iterations = check_int(refine_iterations, "refine_iterations", minimum=0)
    min_inliers = check_int(min_inliers, "min_inliers", minimum=2)
    n = pts.shape[0]
    size = _bucket(n)
    pts_p = np.zeros((size, 3))
    pix_p = np.zeros((size, 2))
    pts_p[:n], pix_p[:n] = np.asarray(pts), np.asarray(pix)
    pts_p[n:, 2] = 1.0
    valid = np.zeros(size)
    valid[:n] = 1.0
    out = _pnp_core(
        pts_p,
        pix_p,
        valid,
        camera,
        float(roll),
        float(pitch),
        float(threshold),
        np.uint32(seed),
        iterations=iterations,
        refine_iterations=refine_iterations,
        min_inliers=min_inliers,
    )
    return out._replace(inliers=np.asarray(out.inliers)[:n])
