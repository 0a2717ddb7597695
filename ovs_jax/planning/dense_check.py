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
    """``Φ_d(s) (d+1, T, n_k)`` at ``s = j/T``, j = 1..T: the dense grid's Bernstein
    bases, a NumPy constant per layout."""
    s = np.linspace(0.0, 1.0, num_times + 1)[1:]
    out = np.stack([bz.basis_matrix_np(s, num_control_points, d) for d in range(order + 1)])
    out.setflags(write=False)
    return out


def dense_worst(constraint, sample_of, flats):
    """``()`` the worst violation ``max(0, g)`` of a constraint's dense rows over the
    grid ``flats``: the samples ``(T, d+1, m)``, or for a moving target a pytree of
    them and each time's motion (leading axis T; ``sample_of`` takes one element):
    its own ``dense_worst(sample_of, flats)`` when it has one (e.g. a cheap test that
    proves 0 before an expensive exact value), else the largest of its
    ``dense_rows`` (or ``rows``) at every sample."""
    own = getattr(constraint, "dense_worst", None)
    dtype = jax.tree_util.tree_leaves(flats)[0].dtype
    if callable(own):
        return jnp.asarray(own(sample_of, flats), dtype)
    g = jax.vmap(lambda f: sample_rows((constraint,), sample_of(f), dense=True))(flats)
    return jnp.max(jnp.maximum(g, 0.0), initial=0.0)


def dense_violation(problem, config, rows, control_points):
    """``(n_c,)`` per constraint the worst violation ``max(0, g)`` of its dense rows at
    ``dense_factor · N`` times ``t_j = j t_f / (dense_factor · N)``, j = 1..dense_factor · N
    (the start, fixed by the boundary conditions, left out); 0 for a constraint
    with hull rows."""
    copts = config.constraint_options
    order = problem.vehicle.flat_order
    basis = _dense_basis(control_points.shape[0], copts.dense_factor * config.num_segments, order)
    scale = problem.t_f ** -jnp.arange(order + 1, dtype=control_points.dtype)
    flats = jnp.einsum("dtl,lj->tdj", jnp.asarray(basis, control_points.dtype), control_points)
    times = problem.t_f * jnp.asarray(np.linspace(0.0, 1.0, basis.shape[1] + 1)[1:])
    return rows.dense(flats * scale[None, :, None], times.astype(control_points.dtype))
