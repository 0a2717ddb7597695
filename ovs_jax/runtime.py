"""Process-level runtime settings (the edge: touches the OS, not the math).

XLA's CPU runtime sizes its thread pool from the process's CPU affinity when the
backend starts, and runs independent kernels of one program on several threads.
The programs of this package are small (a re-plan, a PnP solve: hundreds of
kernels of microseconds each), so on a 2-core machine the hand-offs between
threads cost more than the parallelism gains: measured here, a warm MPC re-plan
takes about half as long on one pinned core as on two. :func:`limit_cpu_cores`
pins the process; it is the approach JAX's maintainers recommend for limiting
its CPU threads (jax-ml/jax#1539).
"""

from __future__ import annotations

import os
import warnings

from .validation import check_int

__all__ = [
    "limit_cpu_cores",
]


def _jax_backends_started() -> bool:
    try:
        from jax._src import xla_bridge
    except ImportError:  # pragma: no cover - layout of a future JAX
        return False
    started = getattr(xla_bridge, "backends_are_initialized", None)
    return bool(started()) if started is not None else False


def limit_cpu_cores(num_cores: int) -> list[int]:
    """Pin this process (all its current threads, and so every thread they start)
    to the first ``num_cores`` CPUs it may run on.

    Call it before the first JAX computation: XLA sizes its thread pool then.
    Called later, it moves the existing threads onto those cores but the pool keeps
    its size, and threads sharing a core can be slower than before (measured: a warm
    re-plan took longer, a PnP solve less); a ``RuntimeWarning`` says so.

    Args:
      num_cores: ≥ 1; at most the number of CPUs available to the process.

    Returns:
      The CPU ids now used.

    Raises:
      ValueError: ``num_cores`` < 1 or more than the CPUs available.
      OSError: the platform has no ``sched_setaffinity`` (e.g. macOS).
    """
    num_cores = check_int(num_cores, "num_cores", minimum=1)
    if not hasattr(os, "sched_setaffinity"):
        raise OSError("limit_cpu_cores needs os.sched_setaffinity (Linux)")
    allowed = sorted(os.sched_getaffinity(0))
    if num_cores > len(allowed):
        raise ValueError(
            f"num_cores = {num_cores} but only {len(allowed)} CPUs are available: {allowed}"
        )
    cpus = set(allowed[:num_cores])
    if _jax_backends_started():
        warnings.warn(
            "limit_cpu_cores called after JAX started its CPU backend: XLA's thread pool "
            "keeps its size; call it before the first JAX computation",
            RuntimeWarning,
            stacklevel=2,
        )
    try:
        threads = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:  # pragma: no cover - no procfs
        threads = [0]
    for tid in threads:
        try:
            os.sched_setaffinity(tid, cpus)
        except OSError:  # pragma: no cover - a thread that just exited
            pass
    os.sched_setaffinity(0, cpus)
    return sorted(cpus)
