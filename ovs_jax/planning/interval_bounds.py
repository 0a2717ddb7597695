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
control points on a few pieces of [0, t_f]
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
    "thrust_row_bounds",
]

PIECES = 8  # the pieces of [0, t_f] on which the derivative hulls bound speed and acceleration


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
    intervals = g.shape[0] - 1
    h = t_f / intervals
    pieces = min(PIECES, intervals)
    first, last = interval_pieces(intervals, pieces)
    speed = bz.derivative_norm_bounds(control_points, t_f, order + 1, columns, pieces)
    accel = bz.derivative_norm_bounds(control_points, t_f, order + 2, columns, pieces)
    v = scale * jnp.maximum(speed[first], speed[last])
    acc = scale * jnp.maximum(accel[first], accel[last])
    a, b = g[:-1], g[1:]
    lipschitz = jnp.maximum(0.5 * (a + b + v * h), jnp.maximum(a, b))
    if not inside:
        return jnp.minimum(lipschitz, _largest_on_interval(a, b, 0.5 * acc * h * h))
    rho = reach - lipschitz / scale
    outside = rho > 0
    curvature = acc + v * v / (scale * jnp.where(outside, rho, 1.0))
    second = _largest_on_interval(a, b, 0.5 * curvature * h * h)
    return jnp.where(outside, jnp.minimum(lipschitz, second), lipschitz)


def thrust_row_bounds(thrust, g, control_points, t_f, vehicle):
    """``(T, r)`` interval bounds of :class:`~ovs_jax.planning.ControlBounds`'s rows
    ``g (T+1, r)``: its thrust rows ``T_min − T`` and ``T − T_max`` bounded between
    the samples (:func:`distance_row_bounds` with y = ``p̈ + g e_z``, the thrust
    ``T = m ‖y‖`` of a vehicle with ``thrust_mass()``, the quadrotor's m), its other
    rows (tilt, the car's speed and steering) the larger of each interval's two
    samples (the start's left out, as the grid's check leaves it): checked at the
    samples only. None (the grid's check) without a thrust bound or for a vehicle
    without ``thrust_mass``. ``thrust``: the ``(2,)`` bounds or None."""
    mass_of = getattr(vehicle, "thrust_mass", None)
    columns = flat_position_columns(vehicle)
    if thrust is None or not callable(mass_of) or columns is None:
        return None
    a, b = g[:-1], g[1:]
    out = jnp.maximum(a, b).at[0].set(b[0])
    m = mass_of()
    low = distance_row_bounds(g[:, 0], control_points, t_f, columns, thrust[0] / m, 2, m)
    high = distance_row_bounds(g[:, 1], control_points, t_f, columns, 0.0, 2, m, inside=False)
    return out.at[:, 0].set(low).at[:, 1].set(high)
