"""Constrained 4-DoF PnP: an upright goal pose (position + yaw) with RANSAC + Gauss–Newton.

Frames. The current body's gravity-aligned frame G has the current body origin and heading, z
up (docs/design.md §1). With the IMU's roll φ and pitch θ of the current body, ``R_GB = Ry(θ)
Rx(φ)``. A 3D point measured in the current camera's optical frame is ``P_G = R_GB R_BC P_C``.
The goal body is upright in G: position t, attitude ``Rz(ψ)``; the goal camera sees

    Q = R_BCᵀ Rz(ψ)ᵀ (P_G - t),   p = (fx Q_x/Q_z + cx, fy Q_y/Q_z + cy).

Minimal solver (upright P2P). Let d_i = R_BC K⁻¹ (p_i, 1) be the goal-pixel bearing in the
goal body frame. With ``x = (cos ψ, sin ψ, t', 1)``, ``t' = Rz(ψ)ᵀ t``, ``Rz(ψ)ᵀ(P - t) =
M(P) x`` is linear in x, and the collinearity ``d_i × M(P_i) x = 0`` gives two independent
linear equations per point. Two points give 4 equations; eliminating t' (3 unknowns) with
the left null vector of its coefficient block leaves one linear equation in (cos ψ, sin ψ),
a line meeting the unit circle in up to two headings: up to two poses per sample.

RANSAC scores every hypothesis (``iterations`` samples × 2 roots, all at once, vectorized)
with the MSAC cost ``Σ min(e², τ²)``, preemptively: all on 32 random points, the best 32 on
all points (the sample indices come from a counter-based integer hash of the seed, inside
the solve). The best pose is refined by Gauss–Newton (exact Jacobian by hand) on the
reprojection error of the points within the RANSAC threshold, then once more on those within
``NOISE_GATE`` σ̂ (σ̂ from the median inlier error), which drops outliers that fell inside
the threshold by chance. The heading is returned in (-π, π].
"""

from __future__ import annotations

import enum
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry.camera import DEFAULT_NEAR, Camera
from ..geometry.rotations import pitch_rotation, roll_rotation, yaw_rotation
from ..validation import as_float_array, check_int, check_positive, default_float

__all__ = [
    "MIN_POINTS",
    "PnPResult",
    "PnPStatus",
    "gauss_newton_4dof",
    "gravity_from_body",
    "jacobian_rows",
    "linear_rows",
    "minimal_poses",
    "padded_sizes",
    "project_goal_camera",
    "solve_pnp_4dof",
]

MIN_POINTS = 3
"""Fewest correspondences (and inliers) a pose is accepted from: any two fit the
2-point minimal solver exactly."""
PREEMPTIVE_POINTS = 32
"""RANSAC scores every hypothesis on this many random points first ..."""
PREEMPTIVE_KEEP = 32
"""... and only the best this many on all points (preemptive RANSAC)."""

NOISE_GATE = 4.0
"""Final refinement keeps points within this many noise σ̂ (P(Rayleigh > 4σ) = 3e-4) ..."""
MIN_GATE = 1.0
"""... but never a gate tighter than this [px]."""
RAYLEIGH_MEDIAN = float(np.sqrt(2.0 * np.log(2.0)))


def _as_sort_key(x):
    """Non-negative floats (inf included) as integers of the same order (their IEEE
    bits): XLA's CPU sort is several times faster on one integer operand than on
    floats or on (key, index) pairs."""
    return jax.lax.bitcast_convert_type(x, jnp.int64 if x.dtype == jnp.float64 else jnp.int32)


def _masked_median(x, mask):
    """Median of the non-negative ``x[mask]`` (lower median; 0 when the mask is empty)."""
    srt = jnp.sort(_as_sort_key(jnp.where(mask, x, jnp.inf)))
    count = jnp.sum(mask)
    median = jax.lax.bitcast_convert_type(srt[jnp.maximum(count - 1, 0) // 2], x.dtype)
    return jnp.where(count > 0, median, 0.0)


def _smallest(x, k: int):
    """Indices of the k smallest of the non-negative ``x (n,)`` (ties to the lower
    index), by one integer sort: the index goes into the low mantissa bits of the key,
    so values equal to about 2⁻⁴⁴ (float64; 2⁻¹⁴ float32) relative count as ties."""
    bits = max(1, (x.shape[0] - 1).bit_length())
    key = _as_sort_key(x)
    key = (key & ~((1 << bits) - 1)) | jnp.arange(x.shape[0], dtype=key.dtype)
    return (jnp.sort(key)[:k] & ((1 << bits) - 1)).astype(jnp.int32)


class PnPStatus(enum.IntEnum):
    """Result codes of :func:`solve_pnp_4dof`."""

    OK = 0
    TOO_FEW_POINTS = 1
    TOO_FEW_INLIERS = 2
    NONFINITE = 3


class PnPResult(NamedTuple):
    """Goal pose from :func:`solve_pnp_4dof` (NumPy values: the solve's outputs come
    back from the device in one copy).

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

    position: np.ndarray
    yaw: np.floating
    T_cam_goal: np.ndarray
    inliers: np.ndarray
    num_inliers: np.integer
    rmse: np.floating
    status: np.integer


def gravity_from_body(roll, pitch):
    """``R_GB = Ry(pitch) Rx(roll)``: current body attitude without its heading."""
    return pitch_rotation(pitch) @ roll_rotation(roll)


def _rows_times(x, m):
    """``x @ m`` for ``x (..., 3)`` and a small ``m (3, 3)`` as broadcast multiply-adds
    (fuses with the surrounding elementwise code; a dot of depth 3 does not)."""
    return x[..., 0:1] * m[0] + x[..., 1:2] * m[1] + x[..., 2:3] * m[2]


def _to_goal_camera(params, points_g, r_bc):
    """``q = R_BCᵀ Rz(ψ)ᵀ (P - t)`` for params (t, ψ) ``(..., 4)`` and points ``(..., 3)``
    (broadcast against each other), as three component arrays: the heading rotation by
    its cos/sin, the constant mount ``R_BC`` by scalar multiply-adds. Component arrays
    (no stacking on a last axis of 3) let XLA fuse the whole projection into one loop.
    Also returns ``l = Rz(ψ)ᵀ (P - t)`` (so that ``∂l/∂ψ = (l_y, -l_x, 0)``)."""
    dx, dy, dz = (points_g[..., k] - params[..., k] for k in range(3))
    c, s = jnp.cos(params[..., 3]), jnp.sin(params[..., 3])
    local = (c * dx + s * dy, c * dy - s * dx, dz)
    q = tuple(
        local[0] * r_bc[0, k] + local[1] * r_bc[1, k] + local[2] * r_bc[2, k] for k in range(3)
    )
    return q, local


def _pixel_offsets(q, camera: Camera):
    """``(fx q_x/q_z, fy q_y/q_z)`` (pixel minus principal point), ``1/q_z`` and
    ``q_z > near``, with ``q_z`` replaced by 1 where it is not (no division by ~0)."""
    ok = q[2] > DEFAULT_NEAR
    inv_z = 1.0 / jnp.where(ok, q[2], 1.0)
    return camera.fx * q[0] * inv_z, camera.fy * q[1] * inv_z, inv_z, ok


def project_goal_camera(params, points_g, camera: Camera, r_bc):
    """Pixels ``(..., 2)`` and depth ``(...)`` of G-frame points in the goal camera at
    params (t, ψ): ``q = R_BCᵀ Rz(ψ)ᵀ (P - t)``, ``p = (fx q_x/q_z + cx, fy q_y/q_z + cy)``."""
    q, _ = _to_goal_camera(params, points_g, r_bc)
    pu, pv, _, _ = _pixel_offsets(q, camera)
    return jnp.stack([pu + camera.cx, pv + camera.cy], -1), q[2]


def _errors(params, points_g, pixels, camera, r_bc):
    """Reprojection error norms ``‖p(P_i; t, ψ) - p_i‖`` (inf behind the camera);
    params ``(..., 4)``, points ``(..., 3)`` and pixels ``(..., 2)`` broadcast."""
    q, _ = _to_goal_camera(params, points_g, r_bc)
    pu, pv, _, ok = _pixel_offsets(q, camera)
    du = pu + camera.cx - pixels[..., 0]
    dv = pv + camera.cy - pixels[..., 1]
    return jnp.where(ok, jnp.sqrt(du * du + dv * dv), jnp.inf)


def _squared_errors_batch(poses, points_g, pixels, camera: Camera, r_bc):
    """Squared reprojection errors ``(H, K)`` of K points under H poses (t, ψ) ``(H, 4)``
    at once, through each pose's projection matrix ``Π = K R_BCᵀ Rz(ψ)ᵀ [I | -t]``:
    ``(U, V, Z) = Π (P, 1)`` by one matrix product, then
    ``e² = ((U - u Z)² + (V - v Z)²) / Z²`` (one division per point; inf where
    ``Z ≤ near``; Z is the goal camera's depth because K's last row is (0, 0, 1))."""
    rz_t = jnp.swapaxes(yaw_rotation(poses[:, 3]), -1, -2)  # Rz(ψ)ᵀ, (H, 3, 3)
    a = (camera.K @ r_bc.T) @ rz_t  # (H, 3, 3)
    pi = jnp.concatenate([a, -(a @ poses[:, :3, None])], -1)  # (H, 3, 4)
    homogeneous = jnp.concatenate([points_g, jnp.ones_like(points_g[:, :1])], -1)  # (K, 4)
    x = jnp.einsum("hij,kj->hik", pi, homogeneous)  # (H, 3, K)
    u, v, depth = x[:, 0], x[:, 1], x[:, 2]
    ok = depth > DEFAULT_NEAR
    du, dv = u - pixels[:, 0] * depth, v - pixels[:, 1] * depth
    return jnp.where(ok, (du * du + dv * dv) / jnp.where(ok, depth * depth, 1.0), jnp.inf)


def jacobian_rows(params, points_g, pixels, sqrt_w, camera: Camera, r_bc):
    """Rows ``A (N, 10) = √w_i [∂u_i/∂x (4), ∂v_i/∂x (4), u_i - ū_i, v_i - v̄_i]`` of
    the reprojection residual and its exact Jacobian w.r.t. x = (t, ψ), so that one
    product ``AᵀA`` holds JᵀJ, Jᵀr and the cost. By hand: with ``M = Rz(ψ) R_BC`` and
    ``l = Rz(ψ)ᵀ(P - t)``, ``q = R_BCᵀ l``, ``∂q/∂t = -Mᵀ``,
    ``∂q/∂ψ = R_BCᵀ (l_y, -l_x, 0)``, then ``∂u/∂q = (fx/q_z, 0, -fx q_x/q_z²)``,
    ``∂v/∂q = (0, fy/q_z, -fy q_y/q_z²)``. Points with ``q_z ≤ near`` get zero rows."""
    q, local = _to_goal_camera(params, points_g, r_bc)
    pu, pv, inv_z, ok = _pixel_offsets(q, camera)
    m = _rows_times(yaw_rotation(params[3]), r_bc)  # row j: ∂q/∂t_j = -m[j]
    dq_dyaw = tuple(local[1] * r_bc[0, k] - local[0] * r_bc[1, k] for k in range(3))
    w = jnp.where(ok, sqrt_w, 0.0)
    fu, fv = camera.fx * inv_z * w, camera.fy * inv_z * w
    ru, rv = pu * inv_z * w, pv * inv_z * w
    dqs = [(-m[j, 0], -m[j, 1], -m[j, 2]) for j in range(3)] + [dq_dyaw]
    du = [fu * g[0] - ru * g[2] for g in dqs]
    dv = [fv * g[1] - rv * g[2] for g in dqs]
    res = [(pu + camera.cx - pixels[:, 0]) * w, (pv + camera.cy - pixels[:, 1]) * w]
    return jnp.stack(du + dv + res, -1)


def linear_rows(points_g, bearings):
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


def minimal_poses(system):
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


def gauss_newton_4dof(
    params, errors, mask, points_g, pixels, camera, r_bc, iterations: int, *, unroll: bool = True
):
    """Fixed-count Gauss–Newton on ``Σ_mask ‖proj_i - p_i‖²`` over (t, ψ) ``(4,)`` from
    params (G-frame points ``(N, 3)``, goal pixels ``(N, 2)``, ``mask (N,)``; ``errors
    (N,)`` the error norms at params, returned if no step improves), with the exact Jacobian of
    :func:`jacobian_rows` (one ``AᵀA`` per iteration gives the normal equations and
    the cost at the trial pose). A trial whose cost is not above the best so far
    becomes the best, and its (slightly damped) GN step the next trial; otherwise the
    next trial is halfway back to the best. The errors at the last trial decide on it.
    Returns the pose and its errors ``(N,)``. ``unroll=False``: a rolled loop (the
    same arithmetic, one copy of the step in the program: less to compile)."""
    if iterations == 0:
        return params, errors
    w = mask.astype(params.dtype)  # 0/1 weights: their square roots are themselves

    def step(_, carry):
        best, c_best, trial = carry
        a = jacobian_rows(trial, points_g, pixels, w, camera, r_bc)
        m = a.T @ a
        h, g, c = m[:4, :4] + m[4:8, 4:8], m[:4, 8] + m[4:8, 9], m[8, 8] + m[9, 9]
        delta = -jnp.linalg.solve(h + 1e-9 * (jnp.trace(h) + 1.0) * jnp.eye(4), g)
        ok = c <= c_best  # False for a NaN cost
        back = jnp.where(jnp.all(jnp.isfinite(trial)), 0.5 * (best + trial), best)
        next_trial = jnp.where(ok, trial + delta, back)
        return jnp.where(ok, trial, best), jnp.where(ok, c, c_best), next_trial

    init = (params, jnp.asarray(jnp.inf, params.dtype), params)
    best, c_best, trial = jax.lax.fori_loop(0, iterations, step, init, unroll=unroll)
    e_trial = _errors(trial, points_g, pixels, camera, r_bc)
    keep = (jnp.sum(jnp.where(mask, e_trial**2, 0.0)) <= c_best) & jnp.all(jnp.isfinite(trial))
    if iterations == 1:  # then best is params
        return jnp.where(keep, trial, best), jnp.where(keep, e_trial, errors)
    e_best = jax.lax.cond(
        keep, lambda: e_trial, lambda: _errors(best, points_g, pixels, camera, r_bc)
    )
    return jnp.where(keep, trial, best), e_best


def _hash32(x):
    """A 32-bit integer mix ("lowbias32", C. Wellons): uint32 -> uint32, every output
    bit depends on every input bit. Counter-based sampling: ``hash(k ^ hash(seed))``."""
    x = x ^ (x >> 16)
    x = x * jnp.uint32(0x7FEB352D)
    x = x ^ (x >> 15)
    x = x * jnp.uint32(0x846CA68B)
    return x ^ (x >> 16)


def _ransac_samples(seed, num_valid, iterations: int, subset: int):
    """Sample indices from a counter-based hash of ``seed``: ``iterations`` pairs
    (i, j) of distinct indices in [0, n) and ``subset`` indices for the preemptive
    stage. Modulo bias is below n / 2³² (n = number of valid points, at least 2)."""
    key = _hash32(seed.astype(jnp.uint32) + jnp.uint32(0x9E3779B9))
    x = _hash32(jnp.arange(2 * iterations + subset, dtype=jnp.uint32) ^ key)
    n = jnp.maximum(num_valid, 2).astype(jnp.uint32)
    i = (x[:iterations] % n).astype(jnp.int32)
    j = (x[iterations : 2 * iterations] % (n - 1)).astype(jnp.int32)
    sub = (x[2 * iterations :] % n).astype(jnp.int32)
    return i, j + (j >= i), sub


NUM_SCALARS = 9
"""Scalars packed after the points in :func:`_pnp_core`'s input: roll, pitch,
threshold, fx, fy, cx, cy, camera pitch, seed."""


@functools.partial(
    jax.jit, static_argnames=("width", "height", "iterations", "refine_iterations", "min_inliers")
)
def _pnp_core(
    packed,
    *,
    width: int,
    height: int,
    iterations: int,
    refine_iterations: int,
    min_inliers: int,
):
    """The jitted solve. Its input is packed by :func:`solve_pnp_4dof` into one array
    (one host-to-device copy): ``packed (S·6 + NUM_SCALARS,)`` = S rows of
    (P_C, pixel, valid) (valid rows first), then the scalars (:data:`NUM_SCALARS`).
    Its output is one array too (one copy back), unpacked by :func:`_unpack`:
    ``(position (3), yaw, T_cam_goal (16), num_inliers, rmse, status, inliers (S))``."""
    size = (packed.shape[0] - NUM_SCALARS) // 6
    data, scalars = packed[: size * 6].reshape(size, 6), packed[size * 6 :]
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
    rows = linear_rows(points_g, bearings)  # (N, 3, 6)
    # 2 distinct valid points per hypothesis (valid rows come first), then the
    # preemptive subset.
    i, j, sub = _ransac_samples(
        scalars[8], jnp.sum(valid), iterations, min(PREEMPTIVE_POINTS, size)
    )
    # Per point keep the two rows of hat(d) M that do not drop d's largest component.
    drop = jnp.argmax(jnp.abs(bearings), -1)  # row k of hat(d) lacks d_k
    keep = jnp.stack([jnp.where(drop == 0, 1, 0), jnp.where(drop == 2, 1, 2)], -1)  # (N, 2)
    rows2 = jnp.take_along_axis(rows, keep[:, :, None], axis=1)  # (N, 2, 6)
    systems = jnp.concatenate([rows2[i], rows2[j]], axis=1)  # (H, 4, 6)
    poses, ok = jax.vmap(minimal_poses)(systems)  # (H, 2, 4), (H, 2)
    poses, ok = poses.reshape(-1, 4), ok.reshape(-1)
    # Preemptive scoring: every hypothesis on a random subset of the valid points,
    # then the best few on all of them (MSAC cost Σ min(e², τ²)).

    def msac_cost(p, pts, pix, mask):  # (H, 4), (K, ...) -> (H,)
        e2 = _squared_errors_batch(p, pts, pix, camera, r_bc)
        return jnp.sum(jnp.where(mask, jnp.minimum(e2, threshold * threshold), 0.0), -1)

    quick = msac_cost(poses, points_g[sub], pixels[sub], valid[sub])
    quick = jnp.where(ok & jnp.isfinite(quick), quick, jnp.inf)
    top = _smallest(quick, min(PREEMPTIVE_KEEP, quick.shape[0]))
    msac = msac_cost(poses[top], points_g, pixels, valid)
    msac = jnp.where(jnp.isfinite(quick[top]) & jnp.isfinite(msac), msac, jnp.inf)
    poses = poses[top]
    best = poses[jnp.argmin(msac)]

    def refine(p, e, inliers):
        return gauss_newton_4dof(p, e, inliers, points_g, pixels, camera, r_bc, refine_iterations)

    e = _errors(best, points_g, pixels, camera, r_bc)
    pose, e = refine(best, e, valid & (e < threshold))
    # Last round on a gate from the inliers' own noise level: outliers that fell
    # within the RANSAC threshold by chance would otherwise bias the fit. With
    # isotropic pixel noise σ the error norm is Rayleigh, median = σ √(2 ln 2).
    sigma = _masked_median(e, valid & (e < threshold)) / RAYLEIGH_MEDIAN
    pose, e = refine(pose, e, valid & (e < jnp.clip(NOISE_GATE * sigma, MIN_GATE, threshold)))
    pose = pose.at[3].set(jnp.arctan2(jnp.sin(pose[3]), jnp.cos(pose[3])))  # ψ in (-π, π]
    inliers = valid & (e < threshold)
    num = jnp.sum(inliers)
    rmse = jnp.sqrt(jnp.sum(jnp.where(inliers, e, 0.0) ** 2) / jnp.maximum(num, 1))
    status = jnp.where(
        ~jnp.all(jnp.isfinite(pose)) | ~jnp.isfinite(jnp.min(msac)),
        PnPStatus.NONFINITE,
        jnp.where(num < min_inliers, PnPStatus.TOO_FEW_INLIERS, PnPStatus.OK),
    )
    # Any 2 points fit the 2-point solver exactly: at least 3 are needed to test a pose.
    status = jnp.where(jnp.sum(valid) < MIN_POINTS, PnPStatus.TOO_FEW_POINTS, status)
    # T_cam_goal: goal camera (R_G,Cg = Rz(ψ) R_BC, origin t) in the current camera frame.
    r_g_cc = r_gb @ r_bc
    rot = r_g_cc.T @ yaw_rotation(pose[3]) @ r_bc
    trans = r_g_cc.T @ pose[:3]
    t_cam_goal = jnp.eye(4, dtype=pose.dtype).at[:3, :3].set(rot).at[:3, 3].set(trans)
    return jnp.concatenate(
        [pose, t_cam_goal.reshape(-1), jnp.stack([num, rmse, status]).astype(pose.dtype), inliers]
    )


def _unpack(out, n: int) -> PnPResult:
    """:class:`PnPResult` (NumPy values) from :func:`_pnp_core`'s output vector."""
    out = np.asarray(out)
    status = np.int32(out[22])
    pose = out[:20] if status == PnPStatus.OK else np.full(20, np.nan, out.dtype)
    return PnPResult(
        pose[:3],
        pose[3],
        pose[4:20].reshape(4, 4),
        out[23 : 23 + n] > 0,
        np.int64(out[20]),
        out[21],
        status,
    )


def _bucket(n: int) -> int:
    """Sizes padded to a multiple of 64 (powers of two above 512): a few compiled shapes."""
    if n > 512:
        return 1 << (n - 1).bit_length()
    return max(64, -(-n // 64) * 64)


def padded_sizes(max_points: int) -> tuple[int, ...]:
    """The padded sizes (one program each) :func:`solve_pnp_4dof` compiles up to ``max_points``."""
    top = _bucket(max(int(max_points), 1))
    return tuple(n for n in [*range(64, 513, 64), *(1 << k for k in range(10, 31))] if n <= top)


def solve_pnp_4dof(
    points_3d,
    pixels,
    camera: Camera,
    *,
    roll: float = 0.0,
    pitch: float = 0.0,
    threshold: float = 10.0,
    iterations: int = 200,
    refine_iterations: int = 1,
    min_inliers: int = 4,
    seed: int = 0,
) -> PnPResult:
    """Upright (4-DoF) goal camera pose from 3D points and their goal pixels.

    Args:
      points_3d: ``(N, 3)`` points in the *current camera's* optical frame [m]
        (from depth back-projection).
      pixels: ``(N, 2)`` their pixels in the goal image.
      camera: :class:`Camera` (same intrinsics and mount for both images).
      roll: current body roll relative to gravity [rad] (IMU).
      pitch: current body pitch relative to gravity [rad] (IMU).
      threshold: RANSAC inlier threshold [px] (authors: 10).
      iterations: RANSAC samples of 2 points (authors: 200).
      refine_iterations: Gauss–Newton iterations per refinement round.
      min_inliers: fewer inliers gives status TOO_FEW_INLIERS (at least
        :data:`MIN_POINTS` = 3: any two points fit the 2-point solver exactly, so a
        consensus of two says nothing).
      seed: seed of the RANSAC samples (an int; the same seed gives the same
        samples; used modulo 2³¹, or 2²⁴ without x64).

    Returns:
      :class:`PnPResult`; the goal's position and yaw are in the current
      gravity-aligned body frame G. ``inliers`` has length N. Unless the status is
      OK, ``position``, ``yaw`` and ``T_cam_goal`` are NaN (no pose; fewer than
      :data:`MIN_POINTS` points gives TOO_FEW_POINTS).
    """
    pts = as_float_array(points_3d, "points_3d", (None, 3))
    pix = as_float_array(pixels, "pixels", (None, 2))
    if pts.shape[0] != pix.shape[0]:
        raise ValueError(f"points_3d {pts.shape} and pixels {pix.shape} differ in length")
    check_positive(threshold, "threshold")
    iterations = check_int(iterations, "iterations", minimum=1)
    refine_iterations = check_int(refine_iterations, "refine_iterations", minimum=0)
    min_inliers = check_int(min_inliers, "min_inliers", minimum=MIN_POINTS)
    dtype = default_float()  # float64 with x64, else float32
    seed = check_int(seed, "seed") % (1 << (31 if dtype == np.float64 else 24))  # exact in dtype
    n = pts.shape[0]
    size = _bucket(n)
    packed = np.zeros(size * 6 + NUM_SCALARS, dtype)
    data = packed[: size * 6].reshape(size, 6)
    data[:n, :3], data[:n, 3:5], data[:n, 5] = pts, pix, 1.0
    data[n:, 2] = 1.0  # padded slots: a harmless point 1 m ahead, masked by valid = 0
    packed[size * 6 :] = (
        roll, pitch, threshold, camera.fx, camera.fy, camera.cx, camera.cy, camera.pitch, seed
    )  # fmt: skip
    out = _pnp_core(
        packed,
        width=camera.width,
        height=camera.height,
        iterations=iterations,
        refine_iterations=refine_iterations,
        min_inliers=min_inliers,
    )
    return _unpack(out, n)
