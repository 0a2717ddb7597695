"""How this package compiles its solver programs: :func:`jit`, a drop-in for
``jax.jit`` that passes :data:`COMPILER_OPTIONS` to XLA, and
:func:`compile_lowered` for ahead-of-time compilation with the same options.

XLA's CPU backend compiles fusions with its newer MLIR "fusion emitters" by
default. The planning and closed-loop programs of this package are hundreds of
small fusions (Bézier contractions, per-sample image terms, Cholesky solves), and
for them the older emitters take about half the compile time at the same run
time: measured on a 2-core x86-64 CPU (JAX 0.10.2, paper-size warm re-plan, one
pinned core, the two programs jitted side by side in one process and timed
interleaved), compile 8.6 s instead of 15.6 s (converged mode), 6.9 s instead of
14.7 s (one real-time iteration), run time within ±6 % (5.99 vs 5.62 ms, 3.92 vs
3.79 ms), plans equal to 3e-13. Not every program gains: a solve with the paper's
forward-difference Jacobian (49 residual passes an iteration) ran 1.7× slower per
iteration with the option (42.9 against 25.2 ms), so ``optimize_trajectory`` compiles
that one with XLA's defaults; :func:`xla_defaults` does the same for any block.

Tracing is part of the cost too. :func:`batched_like` builds the initial carry of a
``while_loop`` so that, under ``vmap``, JAX's batching rule for the loop traces its
body once: the rule iterates to a fixed point over which carry entries are batched,
and a carry that starts partly unbatched (zeros, counters, a shared start state) but
becomes batched after one iteration costs a second trace of the whole body. For the
ideal closed loop (a batch of 32 trials; its trial loop, the solver's loops and the
line search inside) the second passes took 8–9 s of ~21.5 s of tracing and
lowering (fresh processes on the 2-core CPU, alternating: 21.4 / 21.6 s without,
13.5 / 12.7 s with; the same results to the last bit).

The option is a field of XLA's debug options, which every backend accepts and a GPU
compile ignores. A jaxlib that does not know it (older or newer than this package
was measured with) answers ``No such compile option``; the program is then compiled
once more without it, and so are the later ones (one warning).
"""

from __future__ import annotations

import contextlib
import functools
import warnings

import jax
import jax.numpy as jnp

__all__ = [
    "COMPILER_OPTIONS",
    "batched_like",
    "cast_floats",
    "compile_lowered",
    "jit",
    "xla_defaults",
]

COMPILER_OPTIONS: dict = {"xla_cpu_use_fusion_emitters": False}
"""XLA options of the package's jitted programs (see the module docstring)."""

_supported = [True]
_disabled = [0]


@contextlib.contextmanager
def xla_defaults():
    """Inside this block the package's programs are compiled (and called) without
    :data:`COMPILER_OPTIONS`, with XLA's defaults: for A/B measurements, and for
    programs the options do not suit (a forward-difference Jacobian's solve, 49
    residual passes per iteration, ran 1.7× slower per iteration with them). A
    program compiled both ways keeps both executables."""
    _disabled[0] += 1
    try:
        yield
    finally:
        _disabled[0] -= 1


def _enabled() -> bool:
    return _supported[0] and not _disabled[0]


def _unsupported(err: Exception) -> bool:
    if "No such compile option" not in str(err):
        return False
    if _supported[0]:
        warnings.warn(
            f"this jaxlib does not know the compile options {sorted(COMPILER_OPTIONS)}; "
            "compiling without them (longer compile times on the CPU)",
            RuntimeWarning,
            stacklevel=4,
        )
    _supported[0] = False
    return True


def _nested(err: Exception) -> bool:
    return "can only be passed to top-level" in str(err)


class _Jitted:
    """A jitted function compiled with :data:`COMPILER_OPTIONS` where it is called at
    the top level; inside another trace (jit, grad, vmap of a caller), where JAX
    accepts compile options only on the outermost jit, the plain ``jax.jit`` of the
    same function is traced instead. Attributes (``lower``, ``trace``, ...) are
    those of the tuned ``jax.jit``."""

    def __init__(self, fn, jit_kwargs):
        self._plain = jax.jit(fn, **jit_kwargs)
        self._tuned = jax.jit(fn, compiler_options=COMPILER_OPTIONS, **jit_kwargs)
        functools.update_wrapper(self, fn)

    def __call__(self, *args, **kwargs):
        if _enabled():
            try:
                return self._tuned(*args, **kwargs)
            except ValueError as err:
                if not _nested(err):
                    raise
            except jax.errors.JaxRuntimeError as err:
                if not _unsupported(err):
                    raise
        return self._plain(*args, **kwargs)

    def __getattr__(self, name):
        return getattr(self.__dict__["_tuned"], name)


def jit(fn=None, **jit_kwargs):
    """``jax.jit(fn, **jit_kwargs)`` compiled with :data:`COMPILER_OPTIONS` (usable
    as a decorator, with or without keyword arguments): the same semantics and
    signature as ``jax.jit``'s; inside another trace it is inlined as ``jax.jit``
    would be."""
    if fn is None:
        return functools.partial(jit, **jit_kwargs)
    return _Jitted(fn, jit_kwargs)


def compile_lowered(lowered):
    """``lowered.compile()`` (a ``jax.stages.Lowered``) with :data:`COMPILER_OPTIONS`
    (outside :func:`xla_defaults`)."""
    if _enabled():
        try:
            return lowered.compile(compiler_options=COMPILER_OPTIONS)
        except jax.errors.JaxRuntimeError as err:
            if not _unsupported(err):
                raise
    return lowered.compile()


def batched_like(tree, ref):
    """``tree`` with the same values, each leaf made a function of the scalar ``ref``:
    ``select(False, ref, leaf)`` (XLA folds it away; ``ref``'s value, even NaN, never
    reaches the result). Under ``vmap`` every leaf is then batched wherever ``ref``
    is, so a ``while_loop`` started from it has its carry batched from the first
    iteration and the loop's body is traced once, not twice (see the module
    docstring). Leaves: arrays of any shape and dtype; ``ref``: a ``()`` array."""

    def tie(leaf):
        leaf = jnp.asarray(leaf)
        return jnp.where(False, jnp.asarray(ref).astype(leaf.dtype), leaf)

    return jax.tree_util.tree_map(tie, tree)


def cast_floats(tree, dtype):
    """Every floating leaf of ``tree`` (arrays, tracers, Python or NumPy values) as a
    JAX array of ``dtype``; integer, boolean and key leaves as they are. For a block
    of a program run in another precision (float32 batches, float32 per-point sums)."""

    def cast(a):
        a = jnp.asarray(a)
        return a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a

    return jax.tree_util.tree_map(cast, tree)
