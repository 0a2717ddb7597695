"""The quadrotor's control-effort and state-error rows of the cost (paper §II-B).

At every sample k the planner's residual stacks these 18 rows (times sqrt(h)) with
the image block of :mod:`ovs_jax.planning.cost`:

    sqrt(R) (u_k - u_ref)                          control effort, u = (τ_x, τ_y, τ_z, T)
    sqrt(Q_p) (p_k - p_f), sqrt(Q_R) e_R(R_k, R_f)  state error to the goal
    sqrt(Q_v) v_k, sqrt(Q_ω) ω_k                    (the goal is at rest)
    sqrt(w_T) max(T_min - T, 0), sqrt(w_T) max(T - T_max, 0)   thrust bounds

``e_R`` is :func:`ovs_jax.geometry.rotations.rotation_error`.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ..base import WEIGHT_FLOOR, sqrt_weight
from .flatness import flat_map_components, torque_components
from .weights import Weights

__all__ = [
    "DIAGONAL_INDEX",
    "DIAGONAL_ROWS",
    "DYNAMIC_INDEX",
    "POSE_INDEX",
    "WEIGHT_FLOOR",
    "control_state_residual",
    "control_state_rows",
    "diagonal_scales",
    "sqrt_weight",
]


POSE_INDEX = np.array([0, 1, 2, 8, 9, 10, 3])
"""Entries of a flattened ``(5, 4)`` flat sample that the image term depends on:
position (row 0, x y z), acceleration ÿ_t (row 2) and yaw (row 0, col 3)."""


DYNAMIC_INDEX = np.array([3, 7, 8, 9, 10, 11, 12, 13, 14, 16, 17, 18])
"""Entries of a flattened ``(5, 4)`` flat sample that the control and attitude rows
depend on: yaw, its rate and acceleration, and ÿ_t, y⃛_t, y⁗_t (x y z). The yaw
jerk and snap (entries 15, 19) enter no row of the cost."""

DIAGONAL_INDEX = np.array([0, 1, 2, 4, 5, 6])
"""Flat entries p (x y z) and v (x y z): each enters one row, linearly."""
DIAGONAL_ROWS = np.array([4, 5, 6, 10, 11, 12])
"""The rows of :func:`control_state_rows` that those entries enter."""


def control_state_rows(flat, weights: Weights, params, goal_position, goal_rotation):
    """Control-effort and state-error rows of flat samples ``(..., 5, 4)`` (unscaled by h),
    as a tuple of 18 arrays of shape ``(...)``: ``sqrt(R)(u - u_ref)`` (4),
    ``sqrt(Q_p)(p - p_f)`` (3), ``sqrt(Q_R) e_R`` (3), ``sqrt(Q_v) v`` (3),
    ``sqrt(Q_ω) ω`` (3), thrust bounds (2).

    Separate component arrays instead of one concatenated vector: a forward-mode
    Jacobian of the tuple fuses into one elementwise loop per sample and tangent
    (a concatenated output makes XLA recompute the shared tangents per row).
    ``e_R = vee(R_fᵀR)`` as in :func:`ovs_jax.geometry.rotations.rotation_error`, with the
    columns of R = [x_B y_B z_B].
    """
    x_b, y_b, z_b, omega, omega_dot, thrust = flat_map_components(flat, params)
    u = (*torque_components(params, omega, omega_dot), thrust)
    cols = (x_b, y_b, z_b)

    def e(a, b):  # (R_fᵀ R)[a, b]
        return sum(goal_rotation[c, a] * cols[b][c] for c in range(3))

    e_r = (e(2, 1) - e(1, 2), e(0, 2) - e(2, 0), e(1, 0) - e(0, 1))
    w = weights
    s_u, s_p, s_r = sqrt_weight(w.control), sqrt_weight(w.position), sqrt_weight(w.attitude)
    s_v, s_w, s_t = (
        sqrt_weight(w.velocity),
        sqrt_weight(w.angular_velocity),
        sqrt_weight(w.thrust_bound_weight),
    )
    return (
        *(s_u[i] * (u[i] - w.control_reference[i]) for i in range(4)),
        *(s_p[i] * (flat[..., 0, i] - goal_position[i]) for i in range(3)),
        *(s_r[i] * 0.5 * e_r[i] for i in range(3)),
        *(s_v[i] * flat[..., 1, i] for i in range(3)),
        *(s_w[i] * omega[i] for i in range(3)),
        s_t * jnp.maximum(w.thrust_bounds[0] - thrust, 0.0),
        s_t * jnp.maximum(thrust - w.thrust_bounds[1], 0.0),
    )


def control_state_residual(flat, weights: Weights, params, goal_position, goal_rotation):
    """:func:`control_state_rows` stacked: ``flat (..., 5, 4) -> (..., 18)``."""
    return jnp.stack(control_state_rows(flat, weights, params, goal_position, goal_rotation), -1)


def diagonal_scales(weights: Weights):
    """``(6,)`` constant derivatives of the rows :data:`DIAGONAL_ROWS` with respect to
    the flat entries :data:`DIAGONAL_INDEX`: ``(sqrt(Q_p), sqrt(Q_v))``."""
    return jnp.concatenate([sqrt_weight(weights.position), sqrt_weight(weights.velocity)])
