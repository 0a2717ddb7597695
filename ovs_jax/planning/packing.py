"""A planning problem as two host arrays (:func:`pack_problem`), so that a call to the
compiled solve makes two host-to-device copies instead of one per leaf, and back for
one batch element (:func:`unpack_problem`)."""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import numpy as np

from ..validation import default_float, is_concrete
from .problem import PlanningProblem

__all__ = ["PackedLayout", "pack_problem", "unpack_problem"]


class PackedLayout(NamedTuple):
    """Where each leaf of the problem sits in the packed arrays (a cache key)."""

    treedef: Any
    shapes: tuple  # per leaf: its shape without the batch dim
    batched: tuple  # per leaf: bool


def pack_problem(problem: PlanningProblem, axes: tuple):
    """The problem as two host arrays, so that a call makes two host-to-device copies
    instead of one per leaf (~30 leaves, ~20 µs each): the unbatched leaves raveled
    into ``(n,)``, the batched ones into ``(B, m)``. Returns ``(layout, flat,
    flat_batched)``, or None when a leaf is a tracer or not of the default float dtype
    (then the problem is passed as it is)."""
    dtype = default_float()
    leaves, treedef = jax.tree_util.tree_flatten(problem)
    arrays, shapes, batched = [], [], []
    for leaf, axis in zip(leaves, axes, strict=True):
        if not is_concrete(leaf):
            return None
        a = np.asarray(leaf)
        if a.dtype != dtype and not isinstance(leaf, float | int):
            return None
        arrays.append(a)
        batched.append(axis is not None)
        shapes.append(a.shape[1:] if axis is not None else a.shape)
    flat = [a.ravel() for a, b in zip(arrays, batched, strict=True) if not b]
    flat = np.concatenate(flat).astype(dtype, copy=False) if flat else np.zeros(0, dtype)
    rows = [a.reshape(a.shape[0], -1) for a, b in zip(arrays, batched, strict=True) if b]
    flat_batched = (
        np.concatenate(rows, 1).astype(dtype, copy=False) if rows else np.zeros((0,), dtype)
    )
    return PackedLayout(treedef, tuple(shapes), tuple(batched)), flat, flat_batched


def unpack_problem(layout: PackedLayout, flat, flat_batched) -> PlanningProblem:
    """Inverse of :func:`pack_problem` for one batch element (``flat_batched (m,)``)."""
    leaves, i, j = [], 0, 0
    for shape, batched in zip(layout.shapes, layout.batched, strict=True):
        size = math.prod(shape)
        if batched:
            leaves.append(flat_batched[j : j + size].reshape(shape))
            j += size
        else:
            leaves.append(flat[i : i + size].reshape(shape))
            i += size
    return jax.tree_util.tree_unflatten(layout.treedef, leaves)
