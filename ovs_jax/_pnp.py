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
random points, the best 32 on all points (the sample indices come from a seeded
NumPy generator on the host). The best pose is refined by Gauss–Newton (exact
Jacobian by hand) on the reprojection error of the points within the RANSAC
threshold, then once more on those within ``NOISE_GATE`` σ̂ (σ̂ from the median
inlier error), which drops outliers that fell inside the threshold by chance.
The heading is returned in (-π, π].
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
from ._validation import as_float_array, check_int, check_positive, default_float

PREEMPTIVE_POINTS = 32
"""RANSAC scores every hypothesis on this many random points first ..."""
PREEMPTIVE_KEEP = 32
"""... and only the best this many on all points (preemptive RANSAC)."""


NOISE_GATE = 4.0
"""Final refinement keeps points within this many noise σ̂ (P(Rayleigh > 4σ) = 3e-4) ..."""
MIN_GATE = 1.0
"""... but never a gate tighter than this [px]."""
RAYLEIGH_MEDIAN = float(np.sqrt(2.0 * np.log(2.0)))


def _masked_median(x, mask):
    """Median of ``x[mask]`` (lower median; 0 when the mask is empty)."""
    srt = jnp.sort(jnp.where(mask, x, jnp.inf))
    count = jnp.sum(mask)
    return jnp.where(count > 0, srt[jnp.maximum(count - 1, 0) // 2], 0.0)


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
      yaw: ``()`` goal heading ψ relative to the current heading [rad], in (-π, π].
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


def _rows_times(x, m):
    """``x @ m`` for ``x (..., 3)`` and a small ``m (3, 3)`` as broadcast multiply-adds
    (fuses with the surrounding elementwise code; a dot of depth 3 does not)."""
    return x[..., 0:1] * m[0] + x[..., 1:2] * m[1] + x[..., 2:3] * m[2]


def _to_goal_camera(params, points_g, r_bc):
    """``q = R_BCᵀ Rz(ψ)ᵀ (P - t)`` ``(..., 3)`` for params (t, ψ), elementwise: the
    heading rotation by its cos/sin, the constant mount by :func:`_rows_times`.
    Also returns ``l = Rz(ψ)ᵀ (P - t)`` (so that ``∂l/∂ψ = (l_y, -l_x, 0)``)."""
    d = points_g - params[:3]
    c, s = jnp.cos(params[3]), jnp.sin(params[3])
    local = jnp.stack([c * d[..., 0] + s * d[..., 1], c * d[..., 1] - s * d[..., 0], d[..., 2]], -1)
    return _rows_times(local, r_bc), local


def _project(params, points_g, camera: Camera, r_bc):
    """Pixels and depth of G-frame points in the goal camera at params (t, ψ):
    ``q = R_BCᵀ Rz(ψ)ᵀ (P - t)``, ``p = (fx q_x/q_z + cx, fy q_y/q_z + cy)``."""
    q, _ = _to_goal_camera(params, points_g, r_bc)
    z = q[..., 2]
    zs = jnp.where(z > DEFAULT_NEAR, z, 1.0)
    pix = jnp.stack(
        [camera.fx * q[..., 0] / zs + camera.cx, camera.fy * q[..., 1] / zs + camera.cy], -1
    )
    return pix, z


def _errors(params, points_g, pixels, camera, r_bc):
    pix, z = _project(params, points_g, camera, r_bc)
    d = pix - pixels
    e = jnp.sqrt(d[..., 0] ** 2 + d[..., 1] ** 2)
    return jnp.where(z > DEFAULT_NEAR, e, jnp.inf)


def _residual_and_jacobian(params, points_g, pixels, sqrt_w, camera: Camera, r_bc):
    """Weighted reprojection residual ``(N, 2)`` and its exact Jacobian ``(N, 2, 4)``
    w.r.t. (t, ψ), by hand: with ``M = Rz(ψ) R_BC`` and ``l = Rz(ψ)ᵀ(P - t)``,
    ``q = R_BCᵀ l``, ``∂q/∂t = -Mᵀ``, ``∂q/∂ψ = R_BCᵀ (l_y, -l_x, 0)``, then
    ``∂u/∂q = (fx/q_z, 0, -fx q_x/q_z²)``, ``∂v/∂q = (0, fy/q_z, -fy q_y/q_z²)``.
    Points with ``q_z ≤ near`` get zero residual and Jacobian."""
    q, local = _to_goal_camera(params, points_g, r_bc)
    m = _rows_times(yaw_rotation(params[3]), r_bc)  # row j: ∂q/∂t_j = -m[j]
    dq_dyaw = _rows_times(jnp.stack([local[:, 1], -local[:, 0], jnp.zeros_like(q[:, 0])], -1), r_bc)
    z = q[:, 2]
    ok = z > DEFAULT_NEAR
    zs = jnp.where(ok, z, 1.0)
    fu, fv = camera.fx / zs, camera.fy / zs
    pu, pv = fu * q[:, 0], fv * q[:, 1]  # u - cx, v - cy
    res = jnp.stack([pu + camera.cx - pixels[:, 0], pv + camera.cy - pixels[:, 1]], -1)
    dqs = [-m[0], -m[1], -m[2], dq_dyaw]  # ∂q/∂(t_x, t_y, t_z, ψ)
    du = jnp.stack([fu * g[..., 0] - pu / zs * g[..., 2] for g in dqs], -1)
    dv = jnp.stack([fv * g[..., 1] - pv / zs * g[..., 2] for g in dqs], -1)
    w = jnp.where(ok, sqrt_w, 0.0)
    return res * w[:, None], jnp.stack([du, dv], 1) * w[:, None, None]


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
    """Fixed-count LM-damped Gauss–Newton on ``Σ w_i ‖proj_i - p_i‖²`` over (t, ψ),
    with the exact Jacobian of :func:`_residual_and_jacobian`; a step is kept only if
    it does not raise the cost."""
    sqrt_w = jnp.sqrt(weights)

    def cost(p):
        r, _ = _residual_and_jacobian(p, points_g, pixels, sqrt_w, camera, r_bc)
        return jnp.sum(r * r)

    def step(_, carry):
        p, c = carry
        r, j = _residual_and_jacobian(p, points_g, pixels, sqrt_w, camera, r_bc)
        h = jnp.sum(j[..., :, None] * j[..., None, :], axis=(0, 1))  # JᵀJ, fused
        g = jnp.sum(j * r[..., None], axis=(0, 1))
        delta = -jnp.linalg.solve(h + 1e-9 * (jnp.trace(h) + 1.0) * jnp.eye(4), g)
        new = p + delta
        c_new = cost(new)
        better = (c_new <= c) & jnp.all(jnp.isfinite(new))
        return jnp.where(better, new, p), jnp.where(better, c_new, c)

    return jax.lax.fori_loop(0, iterations, step, (params, cost(params)), unroll=True)[0]


@functools.partial(
    jax.jit, static_argnames=("width", "height", "iterations", "refine_iterations", "min_inliers")
)
def _pnp_core(
    data,
    scalars,
    samples,
    *,
    width: int,
    height: int,
    iterations: int,
    refine_iterations: int,
    min_inliers: int,
):
    """The jitted solve. Inputs are packed by :func:`solve_pnp_4dof` into three
    arrays (one host-to-device copy each): ``data (N, 6)`` = (P_C, pixel, valid),
    ``scalars (8,)`` = (roll, pitch, threshold, fx, fy, cx, cy, camera pitch) and the
    RANSAC ``samples``."""
    points_c, pixels, valid = data[:, :3], data[:, 3:5], data[:, 5] > 0
    roll, pitch, threshold = scalars[0], scalars[1], scalars[2]
    camera = Camera(*scalars[3:7], width, height, scalars[7])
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
    # Sample indices (drawn on the host, see solve_pnp_4dof): 2 distinct valid points
    # per hypothesis, then the preemptive subset.
    i, j = samples[:iterations], samples[iterations : 2 * iterations]
    sub = samples[2 * iterations :]
    # Per point keep the two rows of hat(d) M that do not drop d's largest component.
    drop = jnp.argmax(jnp.abs(bearings), -1)  # row k of hat(d) lacks d_k
    keep = jnp.stack([jnp.where(drop == 0, 1, 0), jnp.where(drop == 2, 1, 2)], -1)  # (N, 2)
    rows2 = jnp.take_along_axis(rows, keep[:, :, None], axis=1)  # (N, 2, 6)
    systems = jnp.concatenate([rows2[i], rows2[j]], axis=1)  # (H, 4, 6)
    poses, ok = jax.vmap(_minimal_poses)(systems)  # (H, 2, 4), (H, 2)
    poses, ok = poses.reshape(-1, 4), ok.reshape(-1)
    # Preemptive scoring: every hypothesis on a random subset of the valid points,
    # then the best few on all of them (MSAC cost Σ min(e², τ²)).

    def msac_cost(p, pts, pix, mask):
        e = _errors(p, pts, pix, camera, r_bc)
        return jnp.sum(jnp.where(mask, jnp.minimum(e, threshold) ** 2, 0.0), -1)

    quick = jax.vmap(lambda p: msac_cost(p, points_g[sub], pixels[sub], valid[sub]))(poses)
    quick = jnp.where(ok & jnp.isfinite(quick), quick, jnp.inf)
    top = jax.lax.top_k(-quick, min(PREEMPTIVE_KEEP, quick.shape[0]))[1]
    msac = jax.vmap(lambda p: msac_cost(p, points_g, pixels, valid))(poses[top])
    msac = jnp.where(jnp.isfinite(quick[top]) & jnp.isfinite(msac), msac, jnp.inf)
    poses = poses[top]
    best = poses[jnp.argmin(msac)]

    def refine(p, inliers):
        return _gauss_newton(
            p, points_g, pixels, inliers.astype(p.dtype), camera, r_bc, refine_iterations
        )

    e = _errors(best, points_g, pixels, camera, r_bc)
    pose = refine(best, valid & (e < threshold))
    # Last round on a gate from the inliers' own noise level: outliers that fell
    # within the RANSAC threshold by chance would otherwise bias the fit. With
    # isotropic pixel noise σ the error norm is Rayleigh, median = σ √(2 ln 2).
    e = _errors(pose, points_g, pixels, camera, r_bc)
    sigma = _masked_median(e, valid & (e < threshold)) / RAYLEIGH_MEDIAN
    pose = refine(pose, valid & (e < jnp.clip(NOISE_GATE * sigma, MIN_GATE, threshold)))
    pose = pose.at[3].set(jnp.arctan2(jnp.sin(pose[3]), jnp.cos(pose[3])))  # ψ in (-π, π]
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
    refine_iterations: int = 2,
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
    dtype = default_float()  # float64 with x64 on, else float32
    data = np.zeros((size, 6), dtype)
    data[:n, :3], data[:n, 3:5], data[:n, 5] = pts, pix, 1.0
    data[n:, 2] = 1.0  # padded slots: a harmless point 1 m ahead, masked by valid = 0
    scalars = np.array(
        [roll, pitch, threshold, camera.fx, camera.fy, camera.cx, camera.cy, camera.pitch],
        dtype,
    )
    # RANSAC samples from a seeded NumPy generator (the edge; cheaper than a JAX PRNG
    # inside the solve): pairs of distinct valid points, then the preemptive subset.
    rng = np.random.default_rng(seed)
    num = max(n, 2)
    i = rng.integers(0, num, iterations)
    j = rng.integers(0, num - 1, iterations)
    sub = rng.integers(0, num, min(PREEMPTIVE_POINTS, size))
    samples = np.concatenate([i, j + (j >= i), sub]).astype(np.int32)
    out = _pnp_core(
        data,
        scalars,
        samples,
        width=camera.width,
        height=camera.height,
        iterations=iterations,
        refine_iterations=refine_iterations,
        min_inliers=min_inliers,
    )
    return out._replace(inliers=np.asarray(out.inliers)[:n])
