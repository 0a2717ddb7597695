"""Residual blocks of the OVS cost (paper §II-B, DESIGN.md §4).

At every sample k = 0..N (t_k = k t_f / N) the residual stacks

    sqrt(R) (u_k - u_ref)                         control effort, u = (τ_x, τ_y, τ_z, T)
    sqrt(Q_p) (p_k - p_f), sqrt(Q_R) e_R(R_k, R_f) state error to the goal
    sqrt(Q_v) v_k, sqrt(Q_ω) ω_k                   (the goal is at rest)
    sqrt(H w_i) (P(x_k, P_i) - p_i), i = 1..M      image term, w_i = 1/M

and the whole vector is multiplied by sqrt(h), h = t_f/N, so that
``J = ½ hᵀh ≈ ½ ∫ L dt`` (a Riemann sum; the authors multiplied every residual by
the step). PBVS is the same problem with H = 0. ``e_R`` is
:func:`ovs_jax._rotations.rotation_error`. The projection uses the smooth depth
guard of :func:`ovs_jax._camera.smooth_depth`, so points behind or too close to
the camera give a large, finite residual, never inf/NaN.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._camera import DEFAULT_NEAR, Camera, project_points_smooth, smooth_depth
from ._quadrotor import (
    QuadrotorParams,
    _flat_map_components,
    _torque_components,
    rotation_from_flat,
)
from ._rotations import vee
from ._validation import is_host_value


def _vec(default):
    return dataclasses.field(default_factory=lambda: np.asarray(default, dtype=float))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Weights:
    """Cost weights (all leaves, so they can be traced, vmapped and differentiated).

    Defaults are the authors' values (DESIGN.md §4): R = diag(3e4, 3e4, 3e4, 0.8)
    on (τ_x, τ_y, τ_z, T) with u_ref = 0 (total thrust, not deviation from
    hover); Q on ω = (4, 4, 10) and on v = 0.1; zero on position and attitude
    (the boundary conditions pin the goal); image weight H = 0.01. Every leaf may
    carry the same leading batch dims (weights stacked for a ``vmap``, e.g. OVS and
    PBVS trials in one call).

    Attributes:
      control: ``(4,)`` diagonal R.
      control_reference: ``(4,)`` u_ref (any finite values; the others are >= 0).
      position: ``(3,)`` Q on p - p_f.
      attitude: ``(3,)`` Q on the attitude error.
      velocity: ``(3,)`` Q on v.
      angular_velocity: ``(3,)`` Q on ω.
      image: scalar H (0 gives PBVS).
      thrust_bounds: ``(2,)`` [T_min, T_max] [N] (default [1.2, 15] ≈ [0.25, 3] m|g|).
      thrust_bound_weight: w_T of the one-sided penalty
        ``sqrt(w_T)·max(T_min - T, 0)`` and ``sqrt(w_T)·max(T - T_max, 0)``. Not in
        the paper: without it the authors' cost (R on *total* thrust) lets OVS plans
        dive through near-zero thrust, where the attitude is undefined and the
        torques spike.
    """

    control: jax.Array = _vec([3e4, 3e4, 3e4, 0.8])
    control_reference: jax.Array = _vec([0.0, 0.0, 0.0, 0.0])
    position: jax.Array = _vec([0.0, 0.0, 0.0])
    attitude: jax.Array = _vec([0.0, 0.0, 0.0])
    velocity: jax.Array = _vec([0.1, 0.1, 0.1])
    angular_velocity: jax.Array = _vec([4.0, 4.0, 10.0])
    image: float | jax.Array = 0.01
    thrust_bounds: jax.Array = _vec([1.2, 15.0])
    thrust_bound_weight: float | jax.Array = 1e3

    def __post_init__(self):
        shapes = dict(
            control=(4,),
            control_reference=(4,),
            position=(3,),
            attitude=(3,),
            velocity=(3,),
            angular_velocity=(3,),
            image=(),
            thrust_bounds=(2,),
            thrust_bound_weight=(),
        )
        for name, shape in shapes.items():
            val = getattr(self, name)
            if not is_host_value(val):
                continue  # tracer or a JAX placeholder
            arr = np.asarray(val, dtype=float)
            if arr.ndim == 0 and shape != ():
                arr = np.full(shape, float(arr))
            if arr.shape[arr.ndim - len(shape) :] != shape:
                raise ValueError(
                    f"Weights.{name} must have shape {shape} (optionally with leading "
                    f"batch dims), got {arr.shape}"
                )
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"Weights.{name} must be finite, got {arr.tolist()}")
            if name != "control_reference" and np.any(arr < 0):
                raise ValueError(f"Weights.{name} must be finite and >= 0, got {arr.tolist()}")
            if name == "control" and np.any(arr <= 0):
                raise ValueError(f"Weights.control must be > 0 (R > 0), got {arr.tolist()}")
            object.__setattr__(self, name, float(arr) if arr.ndim == 0 else arr)

    def replace(self, **changes) -> Weights:
        """Copy with some weights changed, e.g. ``weights.replace(image=0.05)``."""
        return dataclasses.replace(self, **changes)

    @classmethod
    def pbvs(cls, **changes) -> Weights:
        """The PBVS weights: the defaults with the image term off (H = 0)."""
        return cls(**{"image": 0.0, **changes})


def _sqrt(w):
    return jnp.sqrt(jnp.maximum(w, 0.0))


POSE_INDEX = np.array([0, 1, 2, 8, 9, 10, 3])
"""Entries of a flattened ``(5, 4)`` flat sample that the image term depends on:
position (row 0, x y z), acceleration ÿ_t (row 2) and yaw (row 0, col 3)."""


DYNAMIC_INDEX = np.array([3, 7, 8, 9, 10, 11, 12, 13, 14, 16, 17, 18])
"""Entries of a flattened ``(5, 4)`` flat sample that the control and attitude rows
depend on: yaw, its rate and acceleration, and ÿ_t, y⃛_t, y⁗_t (x y z). The yaw
jerk and snap (entries 15, 19) enter no row of the cost."""

_PV_INDEX = np.array([0, 1, 2, 4, 5, 6])  # flat entries p (x y z) and v (x y z)
_PV_ROWS = np.array([4, 5, 6, 10, 11, 12])  # their rows in control_state_rows


def control_state_rows(
    flat, weights: Weights, params: QuadrotorParams, goal_position, goal_rotation
):
    """Control-effort and state-error rows of flat samples ``(..., 5, 4)`` (unscaled by h),
    as a tuple of 18 arrays of shape ``(...)``: ``sqrt(R)(u - u_ref)`` (4),
    ``sqrt(Q_p)(p - p_f)`` (3), ``sqrt(Q_R) e_R`` (3), ``sqrt(Q_v) v`` (3),
    ``sqrt(Q_ω) ω`` (3), thrust bounds (2).

    Separate component arrays instead of one concatenated vector: a forward-mode
    Jacobian of the tuple fuses into one elementwise loop per sample and tangent
    (a concatenated output makes XLA recompute the shared tangents per row).
    ``e_R = vee(R_fᵀR)`` as in :func:`ovs_jax._rotations.rotation_error`, with the
    columns of R = [x_B y_B z_B].
    """
    x_b, y_b, z_b, omega, omega_dot, thrust = _flat_map_components(flat, params)
    u = (*_torque_components(params, omega, omega_dot), thrust)
    cols = (x_b, y_b, z_b)

    def e(a, b):  # (R_fᵀ R)[a, b]
        return sum(goal_rotation[c, a] * cols[b][c] for c in range(3))

    e_r = (e(2, 1) - e(1, 2), e(0, 2) - e(2, 0), e(1, 0) - e(0, 1))
    w = weights
    s_u, s_p, s_r = _sqrt(w.control), _sqrt(w.position), _sqrt(w.attitude)
    s_v, s_w, s_t = _sqrt(w.velocity), _sqrt(w.angular_velocity), _sqrt(w.thrust_bound_weight)
    return (
        *(s_u[i] * (u[i] - w.control_reference[i]) for i in range(4)),
        *(s_p[i] * (flat[..., 0, i] - goal_position[i]) for i in range(3)),
        *(s_r[i] * 0.5 * e_r[i] for i in range(3)),
        *(s_v[i] * flat[..., 1, i] for i in range(3)),
        *(s_w[i] * omega[i] for i in range(3)),
        s_t * jnp.maximum(w.thrust_bounds[0] - thrust, 0.0),
        s_t * jnp.maximum(thrust - w.thrust_bounds[1], 0.0),
    )


def control_state_residual(
    flat, weights: Weights, params: QuadrotorParams, goal_position, goal_rotation
):
    """:func:`control_state_rows` stacked: ``flat (..., 5, 4) -> (..., 18)``."""
    return jnp.stack(control_state_rows(flat, weights, params, goal_position, goal_rotation), -1)


def _camera_points(points_world, position, r_wc):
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
    pose,
    params: QuadrotorParams,
    camera: Camera,
    points_world,
    goal_pixels,
    feature_weights,
    image_weight,
):
    """Image block ``sqrt(H w_i) (P(x, P_i) - p_i)`` of one sample (unscaled by h).

    Args:
      pose: ``(7,)`` = (p (3), ÿ_t (3), γ): all the image term depends on.
      points_world ``(M, 3)``, goal_pixels ``(M, 2)``, feature_weights ``(M,)``.

    Returns:
      ``(2M,)`` ordered (u_1, v_1, u_2, v_2, ...): the guarded projection of
      :func:`ovs_jax._camera.project_points_smooth`.
    """
    r = rotation_from_flat(pose[3:6] - params.gravity_vector, pose[6])
    pix = project_points_smooth(camera, points_world, pose[:3], r)
    err = (pix - goal_pixels) * _sqrt(image_weight * feature_weights)[:, None]
    return err.reshape(-1)


def image_normal(
    pose,
    params: QuadrotorParams,
    camera: Camera,
    points_world,
    goal_pixels,
    feature_weights,
    image_weight,
):
    """Gauss–Newton terms of the image block of one sample, exact and by hand:
    ``(‖r‖² (), J₇ᵀ r (7,), J₇ᵀ J₇ (7, 7))`` with r = :func:`image_residual` of
    ``pose (7,)`` and ``J₇ = ∂r/∂pose`` (unscaled by h).

    In the camera frame, with ``(X, Y, Z) = P_C``, ``Ẑ = smooth_depth(Z)``,
    ``σ = dẐ/dZ`` and ``a = fx/Ẑ``, ``b = -fx X σ/Ẑ²``, ``c = fy/Ẑ``,
    ``d = -fy Y σ/Ẑ²`` (∂(u, v)/∂P_C = [[a, 0, b], [0, c, d]]), the rows of point i
    w.r.t. a camera translation t_C and rotation increment θ_C
    (``∂P_C/∂t_C = -I``, ``∂P_C/∂θ_C = [P_C]×``) are

        J_u = √w_i (-a, 0, -b, -bY, bX - aZ, aY),
        J_v = √w_i (0, -c, -d, cZ - dY, dX, -cX).

    One product of the ``(7, 2M)`` rows ``[J_Cᵀ; rᵀ]`` with themselves gives the
    Gram matrix G_C = Σ_i (J_uᵀJ_u + J_vᵀJ_v), the gradient g_C = J_Cᵀ r and ‖r‖².
    The pose enters through ``(t_C, θ_C) = M (p, ÿ_t, γ)`` with
    ``M = [[R_CW, 0], [0, R_CB ∂θ/∂(ÿ_t, γ)]]`` (6 × 7; ``∂P_C/∂p = -R_CW``,
    ``∂P_C/∂θ_B = [P_C]× R_CB`` for R_WB ← R_WB exp([δθ_B]×), and
    ``∂θ_B/∂(ÿ_t, γ) = vee(R_WBᵀ ∂R_WB/∂(ÿ_t, γ))`` from one ``jax.jacfwd`` of the
    3×3 attitude map), so ``J₇ᵀJ₇ = Mᵀ G_C M`` and ``J₇ᵀ r = Mᵀ g_C``.
    """
    acc, yaw = pose[3:6] - params.gravity_vector, pose[6]
    r_wb = rotation_from_flat(acc, yaw)
    dr = jax.jacfwd(rotation_from_flat, argnums=(0, 1))(acc, yaw)  # (3,3,3), (3,3)
    dr = jnp.concatenate([dr[0], dr[1][..., None]], axis=-1)  # (3, 3, 4)
    dtheta = vee(jnp.einsum("ji,jkc->cik", r_wb, dr)).T  # (3, 4): ∂θ_B/∂(acc, yaw)
    r_bc = camera.body_to_camera
    r_wc = r_wb @ r_bc
    x, y, z = _camera_points(points_world, pose[:3], r_wc)
    u, v, zs = _guarded_pixels(camera, x, y, z)
    dzs = jax.nn.sigmoid((z - DEFAULT_NEAR) / 0.05)  # dẐ/dZ
    sw = _sqrt(image_weight * feature_weights)
    ru, rv = (u - goal_pixels[:, 0]) * sw, (v - goal_pixels[:, 1]) * sw
    zeros = jnp.zeros_like(ru)
    inv_z = sw / zs
    a, c = camera.fx * inv_z, camera.fy * inv_z
    b, d = -a * x * dzs / zs, -c * y * dzs / zs
    ju = (-a, zeros, -b, -b * y, b * x - a * z, a * y, ru)
    jv = (zeros, -c, -d, c * z - d * y, d * x, -c * x, rv)
    rows = jnp.concatenate([jnp.stack(ju), jnp.stack(jv)], -1)  # (7, 2M): [J_Cᵀ; rᵀ]
    gram = rows @ rows.T  # [[G_C, g_C], [g_Cᵀ, ‖r‖²]]
    lift = jnp.block(
        [[r_wc.T, jnp.zeros((3, 4), r_wc.dtype)], [jnp.zeros((3, 3), r_wc.dtype), r_bc.T @ dtheta]]
    )  # M (6, 7)
    return gram[6, 6], lift.T @ gram[:6, 6], lift.T @ gram[:6, :6] @ lift


class SampleProblem(NamedTuple):
    """The data every sample's residual shares.

    Attributes:
      weights, params, camera: :class:`Weights`, :class:`QuadrotorParams`, :class:`Camera`.
      goal_position: ``(3,)``; goal_rotation: ``(3, 3)`` (= Rz(γ_f)).
      points_world: ``(M, 3)`` feature points P_i in the planning frame.
      goal_pixels: ``(M, 2)`` their pixels p_i in the goal image.
      feature_weights: ``(M,)`` w_i (1/M for M equal features; 0 masks a slot).
      time_step: h = t_f/N.
    """

    weights: Weights
    params: QuadrotorParams
    camera: Camera
    goal_position: jax.Array
    goal_rotation: jax.Array
    points_world: jax.Array
    goal_pixels: jax.Array
    feature_weights: jax.Array
    time_step: jax.Array


def sample_residual(flat, problem: SampleProblem):
    """Residual of one sample: ``flat (5, 4)`` flat derivatives at t_k, the
    :class:`SampleProblem` data.

    Returns:
      ``(18 + 2M,)`` residual, times sqrt(h).
    """
    weights, params, camera, goal_position, goal_rotation = problem[:5]
    points_world, goal_pixels, feature_weights, time_step = problem[5:]
    blocks = [control_state_residual(flat, weights, params, goal_position, goal_rotation)]
    if points_world.shape[0] > 0:
        pose = flat.reshape(-1)[POSE_INDEX]
        blocks.append(
            image_residual(
                pose, params, camera, points_world, goal_pixels, feature_weights, weights.image
            )
        )
    return jnp.concatenate(blocks) * jnp.sqrt(time_step)


def sample_normal(flat, problem: SampleProblem):
    """Per-sample Gauss–Newton terms ``(½‖r‖², Aᵀr (20,), AᵀA (20, 20))`` of
    :func:`sample_residual`, with ``A = ∂r/∂flat`` exact from ``jax.jacfwd``.

    Structure: the control and attitude rows depend on 12 of the 20 flat entries
    (:data:`DYNAMIC_INDEX`), the position and velocity rows on one entry each; the
    image block depends on 7 (:data:`POSE_INDEX`), and its terms come from
    :func:`image_normal` (the same residual as :func:`image_residual`, written in
    camera-frame components), its 7×7 Gram matrix scattered into the 20×20 one.
    """
    weights, params, camera, goal_position, goal_rotation = problem[:5]
    points_world, goal_pixels, feature_weights, time_step = problem[5:]
    sh = jnp.sqrt(time_step)

    def cs(f):
        return control_state_rows(f, weights, params, goal_position, goal_rotation)

    # Forward mode over the 12 flat entries the control and attitude rows depend on
    # (DYNAMIC_INDEX), kept tangent-major (12, r): jacfwd's (r, 12) layout would make
    # the Gram product contract over the leading axis. The position and velocity
    # rows sqrt(Q)(p - p_f), sqrt(Q) v have constant diagonal Jacobians (added below).
    eye = jnp.eye(flat.size, dtype=flat.dtype)[DYNAMIC_INDEX].reshape(-1, *flat.shape)
    r1, a1t = jax.vmap(lambda t: jax.jvp(cs, (flat,), (t,)), out_axes=(None, 0))(eye)
    r1, a1t = jnp.stack(r1) * sh, jnp.stack(a1t, -1) * sh  # (18,), (12, 18)
    cost = 0.5 * jnp.sum(r1 * r1)
    s_pv = jnp.concatenate([_sqrt(weights.position), _sqrt(weights.velocity)]) * sh
    grad = jnp.zeros(flat.size, flat.dtype)
    grad = grad.at[DYNAMIC_INDEX].set(a1t @ r1).at[_PV_INDEX].set(s_pv * r1[_PV_ROWS])
    gram = jnp.zeros((flat.size, flat.size), flat.dtype)
    gram = gram.at[DYNAMIC_INDEX[:, None], DYNAMIC_INDEX[None, :]].set(a1t @ a1t.T)
    gram = gram.at[_PV_INDEX, _PV_INDEX].set(s_pv * s_pv)
    if points_world.shape[0] > 0:
        sq2, g2, gram2 = image_normal(
            flat.reshape(-1)[POSE_INDEX],
            params,
            camera,
            points_world,
            goal_pixels,
            feature_weights,
            weights.image,
        )
        cost = cost + 0.5 * time_step * sq2
        grad = grad.at[POSE_INDEX].add(time_step * g2)
        gram = gram.at[POSE_INDEX[:, None], POSE_INDEX[None, :]].add(time_step * gram2)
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
