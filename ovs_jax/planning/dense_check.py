"""The dense check: a plan's constraints on a grid ``dense_factor`` times finer than
the cost's samples, after each solve (:mod:`.augmented`)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from . import bezier as bz
from .constraints import sample_rows

__all__ = ["dense_violation", "dense_worst"]


@functools.lru_cache(maxsize=32)
def _dense_basis(num_control_points: int, num_times: int, order: int) -> np.ndarray:
    """``Φ_d(s) (d+1, T+1, n_k)`` at ``s = j/T``, j = 0..T: the dense grid's Bernstein
    bases, a NumPy constant per layout."""
    s = np.linspace(0.0, 1.0, num_times + 1)
    out = np.stack([bz.basis_matrix_np(s, num_control_points, d) for d in range(order + 1)])
    out.setflags(write=False)
    return out


def dense_worst(constraint, sample_of, flats, plan=None):
    """``()`` the worst violation ``max(0, g)`` of a constraint's dense rows over the
    grid ``flats``: the samples ``(T+1, d+1, m)`` at ``t_j = j t_f / T``, j = 0..T, or
    for a moving target a pytree of them and each time's motion (leading axis T+1;
    ``sample_of`` takes one element).

    With ``plan = (control_points (n_k, m), t_f, vehicle)``, for a constraint whose
    ``interval_bounds(g (T+1, r), *plan) -> (T, r)`` returns bounds: their largest,
    an upper bound of the rows at *every* t ∈ [0, t_f] (the start's own violation
    included). Otherwise the start left out (the boundary conditions fix it): the
    constraint's own ``dense_worst(sample_of, flats)`` when it has one (e.g. a cheap
    test that proves 0 before an expensive exact value), else the largest of its
    ``dense_rows`` (or ``rows``) at the grid's samples."""
    dtype = jax.tree_util.tree_leaves(flats)[0].dtype

    def rows_on(grid):
        return jax.vmap(lambda f: sample_rows((constraint,), sample_of(f), dense=True))(grid)

    g = None  # the rows on the whole grid, when the bounds asked for them
    own_bounds = getattr(constraint, "interval_bounds", None)
    if plan is not None and callable(own_bounds):
        g = rows_on(flats)
        bounds = own_bounds(g, *plan)
        if bounds is not None:
            return jnp.max(jnp.maximum(bounds, 0.0), initial=0.0).astype(dtype)
    after_start = jax.tree_util.tree_map(lambda x: x[1:], flats)
    own = getattr(constraint, "dense_worst", None)
    if callable(own):
        return jnp.asarray(own(sample_of, after_start), dtype)
    g = rows_on(after_start) if g is None else g[1:]
    return jnp.max(jnp.maximum(g, 0.0), initial=0.0)


def dense_violation(problem, config, rows, control_points):
    """``(n_c,)`` per constraint the worst violation ``max(0, g)`` of its dense rows on
    the grid ``t_j = j t_f / (dense_factor · N)``, j = 0..dense_factor · N
    (:func:`dense_worst`: between the samples too for a constraint with interval
    bounds); 0 for a constraint with hull rows."""
    copts = config.constraint_options
    order = problem.vehicle.flat_order
    basis = _dense_basis(control_points.shape[0], copts.dense_factor * config.num_segments, order)
    scale = problem.t_f ** -jnp.arange(order + 1, dtype=control_points.dtype)
    flats = jnp.einsum("dtl,lj->tdj", jnp.asarray(basis, control_points.dtype), control_points)
    times = problem.t_f * jnp.asarray(np.linspace(0.0, 1.0, basis.shape[1]))
    return rows.dense(
        flats * scale[None, :, None], times.astype(control_points.dtype), control_points
    )
