"""Bounds of a constraint's row between two samples of a uniform grid: what makes the
dense check a guarantee at every t, not only at the grid's points.

A row ``f(t) = g(p(t))`` of a position ``p(t)`` (a Bézier curve) seen at the grid's
times ``t_j = j h`` can rise between two of them. For a row that is

* **1-Lipschitz** in the position (``|∇g| ≤ 1``: a distance), ``|f'| ≤ v``, the bound
  of the speed ``‖ṗ‖`` on the interval, so (first order)
  ``f ≤ (f_j + f_{j+1} + v h) / 2``;
* **concave with curvature 1/ρ** (``∇²g ⪰ −I/ρ``, ρ a lower bound of the distance to
  a convex obstacle along the interval: the first-order bound gives one),
  ``f'' = ∇g·p̈ + ṗᵀ∇²g ṗ ≥ −(a + v²/ρ) = −C``, a the bound of ``‖p̈‖``, so (second
  order) ``f(t_j + θh) ≤ (1−θ) f_j + θ f_{j+1} + q θ(1−θ)``, ``q = C h²/2``, whose
  largest value over θ ∈ [0, 1] is taken exactly.

The speed and acceleration bounds come from the convex hulls of the curve's derivative
control points on 32 pieces of [0, t_f]
(:func:`~ovs_jax.planning.bezier.derivative_norm_bounds`). The smaller of the two bounds
holds; it exceeds the true worst value by about the sagitta of a chord ``(v h)²/(8ρ)``.
"""

from __future__ import annotations

import functools

import jax.numpy as jnp
import numpy as np

from . import bezier as bz

__all__ = [
    "distance_row_bounds",
    "flat_position_columns",
    "interval_pieces",
    "control_row_bounds",
    "obstacle_row_bounds",
    "tilt_row_bounds",
]

PIECES = 32  # the pieces of [0, t_f] on which the derivative hulls bound speed and acceleration


def flat_position_columns(vehicle) -> tuple | None:
    """The flat outputs that are the vehicle's position ``(x, y[, z])`` in that order
    (its ``flat_position_columns``; coordinates beyond them constant, as a car's
    camera height), or None when its position is not a flat output."""
    columns = getattr(vehicle, "flat_position_columns", None)
    return None if columns is None else tuple(int(c) for c in columns)


@functools.lru_cache(maxsize=32)
def interval_pieces(num_intervals: int, pieces: int) -> tuple[np.ndarray, np.ndarray]:
    """``(first (T,), last (T,))``: the first and last of ``pieces`` equal parts of
    [0, 1] that interval ``[j/T, (j+1)/T]`` overlaps (T = ``num_intervals`` ≥ pieces,
    so an interval overlaps at most two)."""
    j = np.arange(num_intervals)
    first = np.minimum((j * pieces) // num_intervals, pieces - 1)
    last = np.minimum(-((-(j + 1) * pieces) // num_intervals) - 1, pieces - 1)
    return first, np.maximum(last, first)


def _interval_norm_bounds(control_points, t_f, intervals: int, columns, orders):
    """``(h, [(T,) per order])``: the grid's spacing and, per interval, the larger
    of the hull bounds of ``‖y^(r)‖`` (:func:`~ovs_jax.planning.bezier.derivative_norm_bounds`)
    on the (at most two) pieces it overlaps, for each r in ``orders``."""
    pieces = min(PIECES, intervals)
    first, last = interval_pieces(intervals, pieces)
    out = []
    for order in orders:
        per_piece = bz.derivative_norm_bounds(control_points, t_f, order, columns, pieces)
        out.append(jnp.maximum(per_piece[first], per_piece[last]))
    return t_f / intervals, out


def _lipschitz_bound(a, b, slope, h):
    """``(a + b + slope h)/2`` (a row whose rate is at most ``slope`` between ends a, b
    h apart), never below ``max(a, b)``."""
    return jnp.maximum(0.5 * (a + b + slope * h), jnp.maximum(a, b))


def _largest_on_interval(a, b, q):
    """``max_{θ∈[0,1]} a + (b − a) θ + q θ (1 − θ)`` for ``q ≥ 0`` (elementwise)."""
    theta = jnp.clip((q + b - a) / jnp.maximum(2.0 * q, 1e-300), 0.0, 1.0)
    return a + (b - a) * theta + q * theta * (1.0 - theta)


def distance_row_bounds(g, control_points, t_f, columns, reach, order=0, scale=1.0, inside=True):
    """``(T,)`` upper bounds of a distance-like row on each interval of a uniform grid
    (module docstring).

    The row is ``g = scale · (reach − d(y))`` (``inside``: staying away from a convex
    set, concave in y) or ``g = scale · (d(y) − reach)`` (not ``inside``: staying
    inside a ball, convex in y, ``f'' ≥ −scale · ‖ÿ‖``), where ``y(t)`` is the
    ``order``-th time derivative of the flat outputs ``columns`` (plus a constant)
    and d is 1-Lipschitz and the distance to a convex set (Hessian ⪯ I/d outside
    it), as for :class:`~ovs_jax.planning.Cylinder`, :class:`~ovs_jax.planning.Box`
    (y the position) and a quadrotor's thrust ``T = m ‖p̈ + g e_z‖`` (y the
    acceleration, d the norm).

    Args:
      g: ``(T+1,)`` the row at ``t_j = j t_f / T``, j = 0..T.
      control_points: ``(n_k, m)`` the plan's control points (normalized time).
      t_f: ``()`` the plan's duration [s].
      columns: static tuple of flat outputs.
      reach: ``()`` see above; for ``inside``, along an interval where
        ``g ≤ bound``, ``d ≥ reach − bound / scale`` is the radius ρ of the
        second-order bound.
      order: static, the derivative of the flat outputs that y is.
      scale: ``() > 0``.
      inside: static, which of the two forms."""
    h, (speed, accel) = _interval_norm_bounds(
        control_points, t_f, g.shape[0] - 1, columns, (order + 1, order + 2)
    )
    v, acc = scale * speed, scale * accel
    a, b = g[:-1], g[1:]
    lipschitz = _lipschitz_bound(a, b, v, h)
    if not inside:
        return jnp.minimum(lipschitz, _largest_on_interval(a, b, 0.5 * acc * h * h))
    rho = reach - lipschitz / scale
    outside = rho > 0
    curvature = acc + v * v / (scale * jnp.where(outside, rho, 1.0))
    second = _largest_on_interval(a, b, 0.5 * curvature * h * h)
    return jnp.where(outside, jnp.minimum(lipschitz, second), lipschitz)


def tilt_row_bounds(g, control_points, t_f, columns, gravity, tilt):
    """``(T,)`` upper bounds of the tilt row ``cos(tilt) − x_z/‖x‖`` (x = p̈ + g e_z,
    the thrust's direction) on each interval of a uniform grid, its samples
    ``g (T+1,)``.

    With J, S the hull bounds of the jerk ‖ẋ‖ and the snap ‖ẍ‖ on the interval
    and ``r = (‖x_j‖ + ‖x_{j+1}‖ − J h)/2 ≤ ‖x‖`` there: ``|∇(x_z/‖x‖)| ≤ 1/‖x‖`` and
    ``‖∇²(x_z/‖x‖)‖ ≤ 4/‖x‖²`` give ``|f'| ≤ J/r`` and ``f'' ≥ −(S/r + 4 J²/r²)``,
    the first- and second-order bounds of the module docstring. Where r ≤ 0 (the
    thrust may vanish), ``cos(tilt) + 1``, the row's largest value. ``tilt`` [rad]:
    the bound's angle."""
    intervals = g.shape[0] - 1
    h, (j, s) = _interval_norm_bounds(control_points, t_f, intervals, columns, (3, 4))
    times = jnp.linspace(0.0, 1.0, intervals + 1) * t_f
    acc = bz.evaluate(control_points[:, np.asarray(columns)], times, t_f, 2)[2]
    x = acc.at[:, 2].add(gravity)
    n = jnp.sqrt(jnp.sum(x * x, axis=-1))
    r = 0.5 * (n[:-1] + n[1:] - j * h)
    ok = r > 0
    r = jnp.where(ok, r, 1.0)
    a, b = g[:-1], g[1:]
    lipschitz = _lipschitz_bound(a, b, j / r, h)
    second = _largest_on_interval(a, b, 0.5 * (s / r + 4.0 * j * j / (r * r)) * h * h)
    return jnp.where(ok, jnp.minimum(lipschitz, second), jnp.cos(tilt) + 1.0)


def control_row_bounds(bounds, g, control_points, t_f, vehicle):
    """``(T, r)`` interval bounds of :class:`~ovs_jax.planning.ControlBounds`'s rows
    ``g (T+1, r)``. For a vehicle with ``thrust_model() -> (m, |g|)`` (the thrust
    ``T = m ‖p̈ + g e_z‖``, the quadrotor): the thrust rows ``T_min − T``,
    ``T − T_max`` (:func:`distance_row_bounds` with y = p̈ + g e_z, d = ‖y‖) and the
    tilt row (:func:`tilt_row_bounds`). For a vehicle whose speed is ``‖ṗ‖`` (the
    car, ``flat_position_columns`` without a thrust model): the speed rows
    (y = ṗ); its steering rows the larger of each interval's two samples (the start's
    left out, as the grid's check leaves it): checked at the samples only. None (the
    grid's check) when no row is bounded between the samples."""
    columns = flat_position_columns(vehicle)
    if columns is None:
        return None
    model = getattr(vehicle, "thrust_model", None)
    a, b = g[:-1], g[1:]
    out = [jnp.maximum(a[:, i], b[:, i]).at[0].set(b[0, i]) for i in range(g.shape[1])]
    bounded = False
    if callable(model):
        m, gravity = model()
        row = 0
        if bounds.thrust is not None:
            low = bounds.thrust[0] / m
            out[0] = distance_row_bounds(g[:, 0], control_points, t_f, columns, low, 2, m)
            out[1] = distance_row_bounds(g[:, 1], control_points, t_f, columns, 0.0, 2, m, False)
            row, bounded = 2, True
        if bounds.tilt is not None:
            out[row] = tilt_row_bounds(
                g[:, row], control_points, t_f, columns, gravity, bounds.tilt
            )
            bounded = True
    elif bounds.speed is not None:  # the speed rows come first
        out[0] = distance_row_bounds(g[:, 0], control_points, t_f, columns, bounds.speed[0], 1)
        out[1] = distance_row_bounds(g[:, 1], control_points, t_f, columns, 0.0, 1, 1.0, False)
        bounded = True
    return jnp.stack(out, axis=1) if bounded else None


def obstacle_row_bounds(g, control_points, t_f, vehicle, reach, planar: bool):
    """``(T, 1)`` the interval bounds of an obstacle's row ``g (T+1, 1) = reach − d(p)``
    (:class:`~ovs_jax.planning.Cylinder`: ``planar``, d the distance to its axis in
    x, y; :class:`~ovs_jax.planning.Box`: d its signed distance), or None for a
    vehicle whose position is not its flat outputs (then the grid's samples are what
    is checked)."""
    columns = flat_position_columns(vehicle)
    if columns is None:
        return None
    columns = columns[:2] if planar else columns
    return distance_row_bounds(g[:, 0], control_points, t_f, columns, reach)[:, None]
