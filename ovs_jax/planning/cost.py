"""The OVS cost of one trajectory sample (paper §II-B; docs/design.md §4).

At every sample k = 0..N (t_k = k t_f / N) the residual stacks the vehicle's
control-effort and state-error rows (:meth:`~ovs_jax.vehicles.FlatVehicle.cost_rows`;
for the quadrotor :mod:`ovs_jax.vehicles.quadrotor.cost_rows`) and the image block

    sqrt(H w_i) (P(x_k, P_i) - p_i),  i = 1..M,  w_i = mask_i / Σ mask,

and the whole vector is multiplied by sqrt(h), h = t_f/N, so that
``J = ½ hᵀh ≈ ½ ∫ L dt`` (a Riemann sum; the authors multiplied every residual by
the step). PBVS is the same problem with H = 0. The projection P uses the smooth
depth guard of :func:`ovs_jax.geometry.camera.smooth_depth`, so points behind or too
close to the camera give a large, finite residual, never inf/NaN.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..compilation import cast_floats
from ..geometry.camera import DEFAULT_NEAR, Camera, project_points_smooth, smooth_depth

__all__ = [
    "camera_frame_points",
    "SampleData",
    "image_normal",
    "image_residual",
    "mean_pixel_error",
    "sample_cost",
    "sample_normal",
    "sample_residual",
]


@jax.custom_jvp
def _sqrt(w):
    """``√max(w, 0)`` whose derivative is 0 where ``w <= 0`` (not ∞: a masked
    feature's weight is 0, and ∞ · 0 would make the image weight's gradient NaN)."""
    return jnp.sqrt(jnp.maximum(w, 0.0))


@_sqrt.defjvp
def _sqrt_jvp(primals, tangents):
    (w,), (dw,) = primals, tangents
    root = _sqrt(w)
    return root, jnp.where(w > 0, 0.5 / jnp.where(w > 0, root, 1.0), 0.0) * dw


def camera_frame_points(points_world, position, r_wc):
    """Components ``(X, Y, Z)`` ``(M,)`` each of ``P_C = R_WCᵀ (P - p)`` for
    ``points_world (M, 3)``, ``position (3,)``, ``r_wc = R_WB R_BC (3, 3)``, written
    as elementwise sums (a 100 × 3 by 3 × 3 matrix product per sample is mostly
    call overhead as a dot)."""
    d = tuple(points_world[:, c] - position[c] for c in range(3))
    return tuple(d[0] * r_wc[0, i] + d[1] * r_wc[1, i] + d[2] * r_wc[2, i] for i in range(3))


def _guarded_pixels(camera: Camera, x, y, z):
    """``u = fx X/Ẑ + cx``, ``v = fy Y/Ẑ + cy`` with ``Ẑ = smooth_depth(Z)``; also
    returns Ẑ."""
    zs = smooth_depth(z)
    return camera.fx * x / zs + camera.cx, camera.fy * y / zs + camera.cy, zs


def image_residual(
    pose, vehicle, camera: Camera, points_world, goal_pixels, feature_weights, image_weight
):
    """Image block ``sqrt(H w_i) (P(x, P_i) - p_i)`` of one sample (unscaled by h).

    Args:
      pose: ``(k,)`` the entries ``vehicle.pose_index`` of the flat sample (for the
        quadrotor (p (3), ÿ_t (3), γ)): all the image term depends on.
      vehicle: the :class:`~ovs_jax.vehicles.FlatVehicle` (its ``body_pose``).
      camera: the :class:`~ovs_jax.Camera` that projects the points.
      points_world: ``(M, 3)`` feature points P_i.
      goal_pixels: ``(M, 2)`` their goal-image pixels p_i.
      feature_weights: ``(M,)`` w_i.
      image_weight: H.

    Returns:
      ``(2M,)`` ordered (u_1, v_1, u_2, v_2, ...): the guarded projection of
      :func:`ovs_jax.geometry.camera.project_points_smooth`.
    """
    ru, rv = _pixel_errors(pose, vehicle, camera, points_world, goal_pixels)
    sw = _sqrt(image_weight * feature_weights)
    return jnp.stack([ru * sw, rv * sw], -1).reshape(-1)


def _pixel_errors(pose, vehicle, camera: Camera, points_world, goal_pixels):
    """``(u - p_u, v - p_v)`` ``(M,)`` each: the guarded projection of the points from
    the body pose of ``pose``, in elementwise camera-frame components (no small
    matrix products, which batch poorly on CPU)."""
    position, r_wb = vehicle.body_pose(pose)
    x, y, z = camera_frame_points(points_world, position, r_wb @ camera.body_to_camera)
    u, v, _ = _guarded_pixels(camera, x, y, z)
    return u - goal_pixels[:, 0], v - goal_pixels[:, 1]


def image_normal(
    pose,
    vehicle,
    camera: Camera,
    points_world,
    goal_pixels,
    feature_weights,
    image_weight,
    gram_dtype=None,
):
    """Gauss–Newton terms of the image block of one sample, exact and by hand:
    ``(‖r‖² (), J_kᵀ r (k,), J_kᵀ J_k (k, k))`` with r = :func:`image_residual` of
    ``pose (k,)`` and ``J_k = ∂r/∂pose`` (unscaled by h).

    ``gram_dtype`` (e.g. ``jnp.float32``; None: the pose's dtype): the dtype of the
    per-point work (the camera-frame points, their projections and the 28 sums over
    the points); the body pose, its Jacobian M and the products with M stay in the
    pose's dtype, and the results are returned in it.

    In the camera frame, with ``(X, Y, Z) = P_C``, ``Ẑ = smooth_depth(Z)``,
    ``σ = dẐ/dZ`` and ``a = fx/Ẑ``, ``b = -fx X σ/Ẑ²``, ``c = fy/Ẑ``,
    ``d = -fy Y σ/Ẑ²`` (∂(u, v)/∂P_C = [[a, 0, b], [0, c, d]]), the rows of point i
    w.r.t. a camera translation t_C and rotation increment θ_C
    (``∂P_C/∂t_C = -I``, ``∂P_C/∂θ_C = [P_C]×``) are

        J_u = √w_i (-a, 0, -b, -bY, bX - aZ, aY),
        J_v = √w_i (0, -c, -d, cZ - dY, dX, -cX).

    The 28 distinct entries of ``[[G_C, g_C], [g_Cᵀ, ‖r‖²]]`` (the Gram matrix
    G_C = Σ_i (J_uᵀJ_u + J_vᵀJ_v), the gradient g_C = J_Cᵀ r and ‖r‖²) are each one
    multiply-and-sum over the points, the rows never formed.
    The pose enters through ``(t_C, θ_C) = M pose`` with
    ``M = [[R_CW ∂p/∂pose], [R_CB ∂θ_B/∂pose]]`` (6 × k; ``∂P_C/∂p = -R_CW``,
    ``∂P_C/∂θ_B = [P_C]× R_CB`` for R_WB ← R_WB exp([δθ_B]×), and
    ``∂θ_B/∂pose = vee(R_WBᵀ ∂R_WB/∂pose)``, both from
    ``vehicle.body_pose_jacobian``), so ``J_kᵀJ_k = Mᵀ G_C M`` and ``J_kᵀ r = Mᵀ g_C``.
    """
    position, r_wb = vehicle.body_pose(pose)
    dp, dtheta = vehicle.body_pose_jacobian(pose)  # (3, k) each: ∂p/∂pose, ∂θ_B/∂pose
    r_bc = camera.body_to_camera
    r_wc = r_wb @ r_bc
    out_dtype = pose.dtype
    if gram_dtype is not None:
        position, r_wc, points_world, goal_pixels, feature_weights, image_weight, camera = (
            cast_floats(
                (position, r_wc, points_world, goal_pixels, feature_weights, image_weight, camera),
                gram_dtype,
            )
        )
    x, y, z = camera_frame_points(points_world, position, r_wc)
    u, v, zs = _guarded_pixels(camera, x, y, z)
    dzs = jax.nn.sigmoid((z - DEFAULT_NEAR) / 0.05)  # dẐ/dZ
    sw = _sqrt(image_weight * feature_weights)
    ru, rv = (u - goal_pixels[:, 0]) * sw, (v - goal_pixels[:, 1]) * sw
    inv_z = sw / zs
    a, c = camera.fx * inv_z, camera.fy * inv_z
    b, d = -a * x * dzs / zs, -c * y * dzs / zs
    ju = (-a, None, -b, -b * y, b * x - a * z, a * y, ru)
    jv = (None, -c, -d, c * z - d * y, d * x, -c * x, rv)
    gram = _symmetric_gram(ju, jv, ru).astype(out_dtype)  # [[G_C, g_C], [g_Cᵀ, ‖r‖²]]
    lift = jnp.concatenate([r_wc.T @ dp, r_bc.T @ dtheta], axis=0)  # M (6, k)
    # Mᵀ g_C and Mᵀ G_C M as broadcast sums: under vmap, batched dots of 6 × 7
    # matrices run as loops of tiny products.
    grad = jnp.sum(lift * gram[:6, 6:7], axis=0)
    mid = jnp.sum(gram[:6, :6, None] * lift[None, :, :], axis=1)  # G_C M (6, k)
    hess = jnp.sum(lift[:, :, None] * mid[:, None, :], axis=0)
    return gram[6, 6], grad, hess


class SampleData(NamedTuple):
    """The data every sample's residual shares (built by
    :func:`ovs_jax.planning.discretization.discretize` from a
    :class:`~ovs_jax.planning.PlanningProblem`).

    Attributes:
      weights: the vehicle's cost weights (``weights.image`` is H).
      vehicle: the :class:`~ovs_jax.vehicles.FlatVehicle`.
      camera: the :class:`~ovs_jax.Camera`.
      goal_position: ``(3,)``; goal_rotation: ``(3, 3)`` R_WB at the goal.
      points_world: ``(M, 3)`` feature points P_i in the planning frame.
      goal_pixels: ``(M, 2)`` their pixels p_i in the goal image.
      feature_weights: ``(M,)`` w_i (1/M for M equal features; 0 masks a slot).
      time_step: h = t_f/N.
    """

    weights: Any
    vehicle: Any
    camera: Camera
    goal_position: jax.Array
    goal_rotation: jax.Array
    points_world: jax.Array
    goal_pixels: jax.Array
    feature_weights: jax.Array
    time_step: jax.Array


_PAIRS = [(i, j) for i in range(7) for j in range(i, 7)]
_PAIR_INDEX = np.array([[_PAIRS.index((min(i, j), max(i, j))) for j in range(7)] for i in range(7)])


def _symmetric_gram(ju, jv, like):
    """``Σ_i (J_u,iᵀ J_u,i + J_v,iᵀ J_v,i)`` for the 7 components (each ``(M,)`` or
    None for a structural zero) of the rows of every point: the 28 distinct entries
    as one stacked multiply-and-reduce (the ``(7, 2M)`` rows are never formed), then
    mirrored into ``(7, 7)``."""
    entries = []
    for i, j in _PAIRS:
        terms = [p[i] * p[j] for p in (ju, jv) if p[i] is not None and p[j] is not None]
        entries.append(jnp.sum(sum(terms[1:], terms[0])) if terms else jnp.zeros((), like.dtype))
    return jnp.stack(entries)[_PAIR_INDEX]


def _image_block(fn, flat, data: SampleData, **kwargs):
    """``fn`` (:func:`image_residual` or :func:`image_normal`, with ``kwargs``) of one
    sample's pose entries, with the sample data's vehicle, camera, features and image
    weight."""
    return fn(
        flat.reshape(-1)[data.vehicle.pose_index],
        vehicle=data.vehicle,
        camera=data.camera,
        points_world=data.points_world,
        goal_pixels=data.goal_pixels,
        feature_weights=data.feature_weights,
        image_weight=data.weights.image,
        **kwargs,
    )


def sample_residual(flat, data: SampleData):
    """Residual of one sample: ``flat (d+1, m)`` flat derivatives at t_k.

    Returns:
      ``(n_rows + 2M,)`` residual (the vehicle's rows, then the image block), times sqrt(h).
    """
    rows = data.vehicle.cost_rows(flat, data.weights, data.goal_position, data.goal_rotation)
    blocks = [jnp.stack(rows, -1)]
    if data.points_world.shape[0] > 0:
        blocks.append(_image_block(image_residual, flat, data))
    return jnp.concatenate(blocks) * jnp.sqrt(data.time_step)


def sample_cost(flat, data: SampleData):
    """``½‖r‖²`` of :func:`sample_residual` for ``flat (d+1, m)``, without forming
    the residual vector: ``½ h (Σ_j row_j² + H Σ_i w_i ‖P(x, P_i) - p_i‖²)``: ``()``.
    The solver's line search evaluates this."""
    rows = data.vehicle.cost_rows(flat, data.weights, data.goal_position, data.goal_rotation)
    total = sum(r * r for r in rows)
    if data.points_world.shape[0] > 0:
        ru, rv = _pixel_errors(
            flat.reshape(-1)[data.vehicle.pose_index],
            data.vehicle,
            data.camera,
            data.points_world,
            data.goal_pixels,
        )
        w = jnp.maximum(data.weights.image * data.feature_weights, 0.0)
        total = total + jnp.sum(w * (ru * ru + rv * rv))
    return 0.5 * data.time_step * total


class _NormalLayout(NamedTuple):
    """Constant gather indices that place the blocks of :func:`sample_normal` into the
    ``(n,)`` gradient and ``(n, n)`` Gram matrix (an index past the values selects 0)."""

    grad_index: np.ndarray  # (n,) into [Aᵀr of the nonlinear rows, of the diagonal rows]
    gram_index: np.ndarray  # (n, n) into [their Gram blocks]
    grad_image_index: np.ndarray  # (n,) into the image block's gradient
    gram_image_index: np.ndarray  # (n, n) into the image block's Gram matrix


_LAYOUTS: dict = {}


def _normal_layout(vehicle, n: int) -> _NormalLayout:
    """The :class:`_NormalLayout` of a vehicle's cost structure (cached per class)."""
    key = (type(vehicle), n)
    if key not in _LAYOUTS:
        structure = vehicle.cost_structure
        dyn = np.asarray(structure.dynamic_index)
        diag = np.asarray(structure.diagonal_index)
        pose = np.asarray(vehicle.pose_index)
        nd, ng, npose = len(dyn), len(diag), len(pose)
        grad_index = np.full(n, nd + ng)
        grad_index[dyn] = np.arange(nd)
        grad_index[diag] = nd + np.arange(ng)
        gram_index = np.full((n, n), nd * nd + ng)
        gram_index[dyn[:, None], dyn[None, :]] = np.arange(nd * nd).reshape(nd, nd)
        gram_index[diag, diag] = nd * nd + np.arange(ng)
        grad_image_index = np.full(n, npose)
        grad_image_index[pose] = np.arange(npose)
        gram_image_index = np.full((n, n), npose * npose)
        gram_image_index[pose[:, None], pose[None, :]] = np.arange(npose * npose).reshape(
            npose, npose
        )
        _LAYOUTS[key] = _NormalLayout(grad_index, gram_index, grad_image_index, gram_image_index)
    return _LAYOUTS[key]


def sample_normal(flat, data: SampleData, gram_dtype=None):
    """Per-sample Gauss–Newton terms ``(½‖r‖², Aᵀr (n,), AᵀA (n, n))`` of
    :func:`sample_residual`, n = (d+1) m, with ``A = ∂r/∂flat`` exact (the image
    block's per-point work in ``gram_dtype``, see :func:`image_normal`).

    Structure (the vehicle's ``cost_structure``): the nonlinear control and state rows
    depend on the entries ``dynamic_index`` only (forward mode along those; for the
    quadrotor 12 of 20), the ``diagonal_index`` entries each enter one row linearly
    (a constant diagonal Jacobian, ``vehicle.diagonal_scales``); the image block
    depends on the ``pose_index`` entries, and its terms come from
    :func:`image_normal` (the same residual as :func:`image_residual`, written in
    camera-frame components), its k×k Gram matrix placed into the n×n one by a
    constant gather.
    """
    vehicle, weights = data.vehicle, data.weights
    structure = vehicle.cost_structure
    dyn, diag_rows = structure.dynamic_index, structure.diagonal_rows
    sh = jnp.sqrt(data.time_step)

    def rows_of(f):
        return vehicle.cost_rows(f, weights, data.goal_position, data.goal_rotation)

    # Forward mode over the entries the nonlinear rows depend on, kept tangent-major
    # (n_dyn, r): jacfwd's (r, n_dyn) layout would make the Gram product contract over
    # the leading axis. The diagonal rows are added below as constants.
    eye = jnp.eye(flat.size, dtype=flat.dtype)[dyn].reshape(-1, *flat.shape)
    r1, a1t = jax.vmap(lambda t: jax.jvp(rows_of, (flat,), (t,)), out_axes=(None, 0))(eye)
    r1, a1t = jnp.stack(r1) * sh, jnp.stack(a1t, -1) * sh  # (r,), (n_dyn, r)
    cost = 0.5 * jnp.sum(r1 * r1)
    s_diag = vehicle.diagonal_scales(weights) * sh
    # Every entry of the (n,) gradient and (n, n) Gram matrix gathered by constant
    # indices from the blocks' values (scatters into zeros run as loops on CPU).
    layout = _normal_layout(vehicle, flat.size)
    zero = jnp.zeros(1, flat.dtype)
    gram_dyn = (a1t @ a1t.T).reshape(-1)
    grad = jnp.concatenate([a1t @ r1, s_diag * r1[diag_rows], zero])[layout.grad_index]
    gram = jnp.concatenate([gram_dyn, s_diag * s_diag, zero])[layout.gram_index]
    if data.points_world.shape[0] > 0:
        sq2, g2, gram2 = _image_block(image_normal, flat, data, gram_dtype=gram_dtype)
        h = data.time_step
        cost = cost + 0.5 * h * sq2
        grad = grad + jnp.concatenate([h * g2, zero])[layout.grad_image_index]
        gram = gram + jnp.concatenate([h * gram2.reshape(-1), zero])[layout.gram_image_index]
    return cost, grad, gram


def mean_pixel_error(
    camera: Camera, points_world, goal_pixels, feature_weights, position, rotation
):
    """Weighted mean image distance ``Σ_i w_i ‖P(x, P_i) - p_i‖ / Σ_i w_i`` [px] of one
    pose (guarded projection; 0 when there are no features)."""
    if points_world.shape[0] == 0:
        return jnp.zeros((), position.dtype)
    pix = project_points_smooth(camera, points_world, position, rotation)
    d2 = jnp.sum((pix - goal_pixels) ** 2, axis=-1)
    nonzero = d2 > 0
    # ‖·‖ with a NaN-free gradient at 0 (double where); its kink there remains.
    dist = jnp.where(nonzero, jnp.sqrt(jnp.where(nonzero, d2, 1.0)), 0.0)
    total = jnp.sum(feature_weights)
    return jnp.sum(feature_weights * dist) / jnp.where(total > 0, total, 1.0)
