"""Input checks at the Python boundary.

Every public entry point converts its inputs with these helpers before any JAX
tracing happens, so that bad input fails with an error naming the argument
instead of a NaN or a shape error deep inside XLA. Under ``jax.jit`` /
``jax.vmap`` the values are tracers: shapes are still checked (they are static),
value checks (finiteness, positivity) are skipped because the values are unknown.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "MAX_IMAGE_PIXELS",
    "MAX_IMAGE_SIDE",
    "as_float_array",
    "check_image_size",
    "check_rotation",
    "check_int",
    "check_positive",
    "default_float",
    "is_concrete",
    "is_host_value",
    "read_only",
    "register_checked_dataclass",
]


MAX_IMAGE_SIDE = 16384
"""Largest image (and camera) width or height accepted [px]."""
MAX_IMAGE_PIXELS = 1 << 26
"""Largest image (and camera) pixel count accepted (67 M: every real sensor fits; a
30000 × 30000 camera would make the renderer allocate hundreds of GB)."""


def check_image_size(width: int, height: int, name: str) -> None:
    """Raise ``ValueError`` unless ``1 ≤ width, height ≤ MAX_IMAGE_SIDE`` and
    ``width · height ≤ MAX_IMAGE_PIXELS``."""
    if not (1 <= width <= MAX_IMAGE_SIDE and 1 <= height <= MAX_IMAGE_SIDE):
        raise ValueError(
            f"{name} is {width}×{height} px; width and height must be in 1..{MAX_IMAGE_SIDE}"
        )
    if width * height > MAX_IMAGE_PIXELS:
        raise ValueError(
            f"{name} is {width}×{height} = {width * height} px; at most {MAX_IMAGE_PIXELS} "
            "pixels are supported"
        )


def check_rotation(r, name: str, *, tol: float = 1e-6):
    """Raise ``ValueError`` unless every concrete ``(..., 3, 3)`` ``r`` is a rotation:
    ``‖RᵀR - I‖_max ≤ tol`` and ``det R > 0``. Tracers pass (values unknown)."""
    if not is_concrete(r):
        return
    a = np.asarray(r, dtype=np.float64)
    err = np.abs(np.swapaxes(a, -1, -2) @ a - np.eye(3)).max(initial=0.0)
    if not err <= tol or np.any(np.linalg.det(a) <= 0):
        raise ValueError(
            f"{name} must be a rotation matrix (orthonormal, det +1): |RᵀR - I| = {err:.2e}"
            + ("" if np.all(np.linalg.det(a) > 0) else ", det ≤ 0")
        )


def is_concrete(x) -> bool:
    """True when ``x`` has a value now (not a tracer inside jit/vmap/grad)."""
    return not isinstance(x, jax.core.Tracer)


def is_host_value(v) -> bool:
    """True for a concrete, numeric-looking leaf (a number, list, NumPy or concrete
    JAX array): what ``__post_init__`` validation should check. False for tracers,
    None and the placeholder objects JAX puts in pytrees (vmap axes, sentinels)."""
    if isinstance(v, jax.core.Tracer) or v is None:
        return False
    return isinstance(v, int | float | list | tuple | np.ndarray | np.number | jax.Array)


def default_float():
    """JAX's default float dtype now: float64 with ``jax_enable_x64``, else float32
    (what ``jnp.result_type(float)`` gives, without its dispatch cost)."""
    return np.dtype(np.float64 if jax.config.jax_enable_x64 else np.float32)


def _shape_str(shape: Sequence[int | None]) -> str:
    return "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"


def as_float_array(
    x,
    name: str,
    shape: Sequence[int | None] | None = None,
    *,
    batch: bool = False,
    finite: bool = True,
):
    """Convert ``x`` to a floating JAX array and check its shape and values.

    Args:
      x: array-like.
      name: argument name used in error messages.
      shape: expected trailing shape; ``None`` entries match any size.
      batch: if True, any number of leading batch dimensions is allowed in front
        of ``shape``.
      finite: if True (default) reject NaN / inf when the value is concrete.

    Returns:
      A floating array: ``x`` itself if it is already a floating JAX array or
      tracer, otherwise a floating NumPy array (jit transfers it once).

    Raises:
      TypeError: ``x`` is not numeric.
      ValueError: wrong shape or non-finite values.
    """
    if isinstance(x, jax.core.Tracer):
        arr = x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(default_float())
    else:
        try:
            np_arr = np.asarray(x)
        except Exception as exc:  # pragma: no cover - exotic objects
            raise TypeError(f"{name} must be array-like, got {type(x).__name__}") from exc
        kind = np_arr.dtype.kind
        if kind == "c":
            raise TypeError(f"{name} must be real, got dtype {np_arr.dtype}")
        if kind not in "fiub":
            raise TypeError(f"{name} must be numeric, got dtype {np_arr.dtype}")
        if finite and kind == "f" and not np.isfinite(np_arr).all():
            raise ValueError(f"{name} contains non-finite values (NaN or inf)")
        if isinstance(x, jax.Array):
            arr = x if kind == "f" else x.astype(default_float())
        else:
            # Stay in NumPy (no device transfer per argument); jit moves it once. Use
            # JAX's default float (float32 unless x64 is on) so dtypes stay consistent.
            arr = np_arr.astype(default_float(), copy=False)
    if shape is not None:
        shape = tuple(shape)
        ok = arr.ndim == len(shape) or (batch and arr.ndim >= len(shape))
        if ok and len(shape) > 0:
            tail = arr.shape[arr.ndim - len(shape) :]
            ok = all(s is None or s == t for s, t in zip(shape, tail, strict=True))
        if not ok:
            expect = ("(..., " + _shape_str(shape)[1:]) if batch else _shape_str(shape)
            raise ValueError(f"{name} must have shape {expect}, got {tuple(arr.shape)}")
    return arr


def check_positive(x, name: str, *, allow_zero: bool = False):
    """Raise ``ValueError`` unless every concrete entry of ``x`` is > 0 (or >= 0)."""
    if is_concrete(x):
        a = np.asarray(x)
        bad = (a < 0) if allow_zero else (a <= 0)
        if np.any(bad) or not np.all(np.isfinite(a)):
            rel = ">= 0" if allow_zero else "> 0"
            raise ValueError(f"{name} must be finite and {rel}, got {a.tolist()}")


def check_int(x, name: str, *, minimum: int | None = None) -> int:
    """Return ``x`` as a Python int, checking its type and lower bound."""
    if isinstance(x, bool) or not isinstance(x, int | np.integer):
        raise TypeError(f"{name} must be an int, got {type(x).__name__}")
    x = int(x)
    if minimum is not None and x < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {x}")
    return x


def register_checked_dataclass(cls):
    """Register a frozen dataclass whose ``__post_init__`` checks its values as a JAX
    pytree (like ``jax.tree_util.register_dataclass``: fields with
    ``metadata=dict(static=True)`` are static, the others leaves) whose unflatten
    bypasses those checks.

    JAX's transformations and libraries built on it (optimistix, equinox) rebuild
    pytrees with placeholder leaves — tangents, ``None``, scalars standing for
    arrays — which the checks of a user-built instance would rightly refuse. The
    checks run where users build instances, not where JAX rebuilds them.
    """
    fields = dataclasses.fields(cls)
    data = tuple(f.name for f in fields if not f.metadata.get("static", False))
    meta = tuple(f.name for f in fields if f.metadata.get("static", False))
    keys = tuple(jax.tree_util.GetAttrKey(n) for n in data)

    def flatten_with_keys(obj):
        return (
            [(k, getattr(obj, n)) for k, n in zip(keys, data, strict=True)],
            tuple(getattr(obj, n) for n in meta),
        )

    def flatten(obj):
        return [getattr(obj, n) for n in data], tuple(getattr(obj, n) for n in meta)

    def unflatten(aux, leaves):
        obj = object.__new__(cls)
        for n, v in zip(data, leaves, strict=True):
            object.__setattr__(obj, n, v)
        for n, v in zip(meta, aux, strict=True):
            object.__setattr__(obj, n, v)
        return obj

    jax.tree_util.register_pytree_with_keys(cls, flatten_with_keys, unflatten, flatten)
    return cls


def read_only(tree):
    """Mark the NumPy leaves of a pytree read-only (shared defaults); returns it."""
    for leaf in jax.tree_util.tree_leaves(tree):
        if isinstance(leaf, np.ndarray):
            leaf.setflags(write=False)
    return tree
