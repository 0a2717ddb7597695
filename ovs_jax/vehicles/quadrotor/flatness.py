"""Quadrotor differential-flatness maps (docs/design.md §3).

Flat outputs ``y = (x, y, z, γ)``. A *flat sample* is an array ``(d+1, 4)`` whose
row j is the j-th time derivative of y (rows y, ẏ, ÿ, y⃛, y⁗); translational part
``y_t = y[:3]``.

Heading construction (the authors' C++, chosen here): with ``a = ÿ_t - g``,

    z_B = a/‖a‖,  y_C = (-sin γ, cos γ, 0),
    x_B = y_C × z_B / ‖y_C × z_B‖,  y_B = z_B × x_B,  R = [x_B y_B z_B],

so x_B stays in the vertical plane of the heading and γ is the usual Z-Y-X yaw
(at hover R = Rz(γ)). Thrust ``T = m‖a‖``. Rates are exact closed forms
(:func:`flat_map_components`, docs/design.md §3 with the paper's typos corrected):
``ω_x = -m y_B·y⃛_t / T``, ``ω_y = m x_B·y⃛_t / T``,
``ω_z = (γ̇ x_C·x_B + ω_y y_C·z_B)/‖y_C × z_B‖`` and their time derivatives; they
equal ``vee(Rᵀ Ṙ)`` and its derivative from forward-mode autodiff of R(a, γ) to
rounding. Guards: ‖a‖ → 0 (free fall) and ‖y_C × z_B‖ → 0 (z_B
horizontal along the heading) use a floored norm, so the map stays finite there
(the attitude is undefined at those points; the output is degenerate, not NaN).

Every function takes the vehicle's parameters ``params`` (a
:class:`~ovs_jax.vehicles.Quadrotor`: ``mass``, ``inertia``, ``gravity``).
Controls are ordered ``u = (τ_x, τ_y, τ_z, T)``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ...validation import as_float_array
from ..state import State

__all__ = [
    "NORM_FLOOR",
    "Attitude",
    "attitude_components",
    "flat_map_components",
    "flat_to_controls",
    "flat_to_state",
    "flat_to_state_and_controls",
    "floored_norm",
    "hover_flat_boundary",
    "rotation_from_flat",
    "state_to_flat",
    "torque_components",
]

NORM_FLOOR = 1e-9
"""Floor used by the guarded norms in the flatness map."""


def floored_norm(n2):
    """``(sqrt(n2) floored at NORM_FLOOR, n2 > NORM_FLOOR²)`` with a NaN-free gradient
    at 0 (double where)."""
    ok = n2 > NORM_FLOOR**2
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, n2, 1.0)), NORM_FLOOR), ok


def _safe_norm(x):
    """‖x‖ over the last axis (kept) floored at NORM_FLOOR (see :func:`floored_norm`)."""
    return floored_norm(jnp.sum(x * x, axis=-1, keepdims=True))[0]


def _dot3(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross3(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


class Attitude(NamedTuple):
    """The body axes of the heading construction (3-tuples of ``(...)`` arrays) and
    the norms behind them (see :func:`attitude_components`)."""

    x_b: tuple
    y_b: tuple
    z_b: tuple
    inv_a: jax.Array  # 1/‖a‖ (floored norm)
    a_ok: jax.Array  # ‖a‖ above the floor
    inv_n: jax.Array  # 1/‖n‖
    n_ok: jax.Array
    a_norm: jax.Array
    cos_yaw: jax.Array
    sin_yaw: jax.Array


def attitude_components(acc, yaw):
    """``z_B = a/‖a‖``, ``n = y_C × z_B``, ``x_B = n/‖n‖``, ``y_B = z_B × x_B`` with
    ``y_C = (-sin γ, cos γ, 0)``, for ``acc`` a 3-tuple of ``(...)`` arrays (a = ÿ_t - g)
    and ``yaw (...)``; norms floored at NORM_FLOOR (:func:`floored_norm`).
    Returns an :class:`Attitude`."""
    a_norm, a_ok = floored_norm(_dot3(acc, acc))
    inv_a = 1.0 / a_norm
    z_b = tuple(a * inv_a for a in acc)
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    n = (c * z_b[2], s * z_b[2], -s * z_b[1] - c * z_b[0])  # y_C × z_B
    n_norm, n_ok = floored_norm(_dot3(n, n))
    inv_n = 1.0 / n_norm
    x_b = tuple(a * inv_n for a in n)
    return Attitude(x_b, _cross3(z_b, x_b), z_b, inv_a, a_ok, inv_n, n_ok, a_norm, c, s)


def rotation_from_flat(acc_minus_gravity, yaw):
    """Attitude from ``a = ÿ_t - g`` ``(..., 3)`` and heading γ ``(...)`` (authors'
    construction, see module docstring; :func:`attitude_components`).
    Returns R_WB ``(..., 3, 3)``, columns x_B, y_B, z_B."""
    acc = tuple(acc_minus_gravity[..., i] for i in range(3))
    att = attitude_components(acc, yaw)
    return jnp.stack([jnp.stack(v, -1) for v in (att.x_b, att.y_b, att.z_b)], -1)


def flat_map_components(flat, params):
    """Attitude, rates and thrust of flat samples ``(..., 5, 4)`` in closed form.

    With ``a = ÿ_t - g``, ``j = y⃛_t``, ``s = y⁗_t`` and the authors' heading
    construction (module docstring; ``n = y_C × z_B``, ``x_B = n/‖n‖``):

        Ṫ/T = z_B·j/‖a‖,  ω_x = -y_B·j/‖a‖,  ω_y = x_B·j/‖a‖,
        ω_z = (γ̇ x_C·x_B + ω_y y_C·z_B)/‖n‖,
        ω̇_x = -y_B·s/‖a‖ + ω_y ω_z - 2 ω_x Ṫ/T,   ω̇_y = x_B·s/‖a‖ - ω_x ω_z - 2 ω_y Ṫ/T,
        ω̇_z = (d/dt(γ̇ x_C·x_B + ω_y y_C·z_B) - ω_z d‖n‖/dt)/‖n‖,

    (docs/design.md §3 with T = m‖a‖), using ẋ_C = γ̇ y_C, ẏ_C = -γ̇ x_C,
    ẋ_B = ω_z y_B - ω_y z_B, ż_B = ω_y x_B - ω_x y_B and
    ``d‖n‖/dt = -(y_C·z_B) d(y_C·z_B)/dt / ‖n‖`` (‖n‖² = 1 - (y_C·z_B)²). Where a
    norm is floored its rate is taken as 0 (degenerate attitude, finite output).
    Components are separate arrays of the batch shape (everything fuses elementwise;
    no nested ``jvp``, so derivatives of this map stay cheap to compile and run).

    Returns:
      ``(x_B, y_B, z_B, ω, ω̇)`` as 3-tuples of ``(...)`` arrays, and ``T (...)``.
    """
    acc = (flat[..., 2, 0], flat[..., 2, 1], flat[..., 2, 2] + params.gravity)
    jerk = tuple(flat[..., 3, i] for i in range(3))
    snap = tuple(flat[..., 4, i] for i in range(3))
    yaw, yaw_rate, yaw_acc = flat[..., 0, 3], flat[..., 1, 3], flat[..., 2, 3]
    att = attitude_components(acc, yaw)
    x_b, y_b, z_b = att.x_b, att.y_b, att.z_b
    inv_a, a_ok, inv_n, n_ok = att.inv_a, att.a_ok, att.inv_n, att.n_ok
    c, s = att.cos_yaw, att.sin_yaw
    thrust_rate_rel = jnp.where(a_ok, _dot3(z_b, jerk), 0.0) * inv_a  # Ṫ/T
    wx = -_dot3(y_b, jerk) * inv_a
    wy = _dot3(x_b, jerk) * inv_a
    # Projections on the heading frame: x_C = (c, s, 0), y_C = (-s, c, 0).
    xc_xb, xc_yb, xc_zb = (c * v[0] + s * v[1] for v in (x_b, y_b, z_b))
    yc_xb, yc_yb, yc_zb = (c * v[1] - s * v[0] for v in (x_b, y_b, z_b))
    wz = (yaw_rate * xc_xb + wy * yc_zb) * inv_n
    wx_dot = -_dot3(y_b, snap) * inv_a + wy * wz - 2.0 * wx * thrust_rate_rel
    wy_dot = _dot3(x_b, snap) * inv_a - wx * wz - 2.0 * wy * thrust_rate_rel
    yc_zb_dot = -yaw_rate * xc_zb + wy * yc_xb - wx * yc_yb
    xc_xb_dot = yaw_rate * yc_xb + wz * xc_yb - wy * xc_zb
    n_norm_dot = jnp.where(n_ok, -yc_zb * yc_zb_dot * inv_n, 0.0)
    num_dot = yaw_acc * xc_xb + yaw_rate * xc_xb_dot + wy_dot * yc_zb + wy * yc_zb_dot
    wz_dot = (num_dot - wz * n_norm_dot) * inv_n
    omega, omega_dot = (wx, wy, wz), (wx_dot, wy_dot, wz_dot)
    return x_b, y_b, z_b, omega, omega_dot, params.mass * att.a_norm


def torque_components(params, omega, omega_dot):
    """``τ = J ω̇ + ω × J ω`` on 3-tuples of component arrays."""
    j = jnp.asarray(params.inertia)
    j_omega = tuple(_dot3(j[i], omega) for i in range(3))
    gyro = _cross3(omega, j_omega)
    return tuple(_dot3(j[i], omega_dot) + gyro[i] for i in range(3))


def _flat_map(flat, params):
    """Flat samples ``(..., 5, 4)`` -> (p, v, R, ω, T, τ) with leading dims ``...``
    (closed forms of :func:`flat_map_components`; τ from :func:`torque_components`)."""
    x_b, y_b, z_b, omega, omega_dot, thrust = flat_map_components(flat, params)
    torque = torque_components(params, omega, omega_dot)
    rot = jnp.stack([jnp.stack(v, -1) for v in (x_b, y_b, z_b)], -1)
    return (
        flat[..., 0, :3],
        flat[..., 1, :3],
        rot,
        jnp.stack(omega, -1),
        thrust,
        jnp.stack(torque, -1),
    )


def _check_flat(flat, rows: int):
    return as_float_array(flat, "flat", (rows, 4), batch=True)


def flat_to_state_and_controls(flat, params):
    """Full flatness map ψ, α of one or many flat samples.

    Args:
      flat: ``(..., 5, 4)`` rows y, ẏ, ÿ, y⃛, y⁗ of (x, y, z, γ).
      params: the :class:`~ovs_jax.vehicles.Quadrotor`.

    Returns:
      ``(State, thrust (...,), torque (..., 3))``.
    """
    flat = _check_flat(flat, 5)
    p, v, r, w, t, tau = _flat_map(flat, params)
    return State(p, v, r, w), t, tau


def flat_to_state(flat, params) -> State:
    """ψ: state (p, v, R, ω) from flat derivatives ``(..., 4 or 5, 4)`` (rows 0..3 used)."""
    flat = as_float_array(flat, "flat", (None, 4), batch=True)
    if flat.shape[-2] < 4:
        raise ValueError(f"flat needs derivatives 0..3 (4 rows), got {flat.shape[-2]} rows")
    pad = jnp.zeros(flat.shape[:-2] + (5 - min(flat.shape[-2], 5), 4), flat.dtype)
    flat5 = jnp.concatenate([flat[..., :5, :], pad], axis=-2)
    return flat_to_state_and_controls(flat5, params)[0]


def flat_to_controls(flat, params):
    """α: controls from flat derivatives ``(..., 5, 4)``.

    Returns ``(thrust (...,), torque (..., 3))``; stack as ``u = (τ, T)`` for
    :func:`dynamics`.
    """
    _, t, tau = flat_to_state_and_controls(flat, params)
    return t, tau


def hover_flat_boundary(position, yaw, order: int = 3):
    """Flat derivatives ``(order+1, 4)`` of hovering at ``position`` with heading ``yaw``
    (row 0 = (p, γ), all higher rows zero)."""
    row0 = jnp.concatenate([jnp.asarray(position), jnp.asarray(yaw)[None]])
    return jnp.concatenate([row0[None], jnp.zeros((order, 4), row0.dtype)], axis=0)


def state_to_flat(
    state: State,
    params,
    thrust=None,
    thrust_rate=0.0,
    yaw_acceleration=0.0,
    yaw_jerk=0.0,
):
    """Inverse flatness map: flat derivatives 0..3 ``(4, 4)`` of a single state.

    The state fixes p, v, R, ω; the thrust T and its rate Ṫ are not part of it and
    are inputs (from the control being applied). Then
      ``γ = atan2(x_B,y, x_B,x)``, ``ÿ_t = (T/m) z_B + g``,
      ``y⃛_t = (Ṫ/m) z_B + (T/m)(ω_y x_B - ω_x y_B)``,
      ``γ̇ = (ω_z ‖y_C × z_B‖ - ω_y y_C·z_B) / (x_C·x_B)`` (inverse of the exact ω_z),
      and γ̈, γ⃛ are inputs (default 0).
    Default thrust: ``m|g| / max(R_33, 0.5)``, the thrust that holds altitude.
    """
    r = state.rotation
    x_b, y_b, z_b = r[:, 0], r[:, 1], r[:, 2]
    w = state.angular_velocity
    m = params.mass
    if thrust is None:
        thrust = params.hover_thrust / jnp.maximum(z_b[2], 0.5)
    yaw = jnp.arctan2(x_b[1], x_b[0])
    x_c = jnp.stack([jnp.cos(yaw), jnp.sin(yaw), 0.0 * yaw])
    y_c = jnp.stack([-jnp.sin(yaw), jnp.cos(yaw), 0.0 * yaw])
    acc = thrust / m * z_b + params.gravity_vector
    jerk = thrust_rate / m * z_b + thrust / m * (w[1] * x_b - w[0] * y_b)
    cross_norm = _safe_norm(jnp.cross(y_c, z_b))[0]
    denom = jnp.dot(x_c, x_b)
    yaw_rate = (w[2] * cross_norm - w[1] * jnp.dot(y_c, z_b)) / jnp.where(
        jnp.abs(denom) > NORM_FLOOR, denom, NORM_FLOOR
    )
    one = jnp.ones_like(yaw)
    rows = [
        jnp.concatenate([state.position, yaw[None]]),
        jnp.concatenate([state.velocity, yaw_rate[None]]),
        jnp.concatenate([acc, (yaw_acceleration * one)[None]]),
        jnp.concatenate([jerk, (yaw_jerk * one)[None]]),
    ]
    return jnp.stack(rows)
