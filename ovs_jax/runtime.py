"""Process-level runtime settings (the edge: touches the OS, not the math; imports
only the standard library, so that the command line can use it before JAX loads).

XLA's CPU runtime sizes its thread pool from the process's CPU affinity when the
backend starts, and runs independent kernels of one program on several threads.
The programs of this package are small (a re-plan, a PnP solve: hundreds of
kernels of microseconds each), so on a 2-core machine the hand-offs between
threads cost more than the parallelism gains: measured here, a warm MPC re-plan
takes about half as long on one pinned core as on two. :func:`limit_cpu_cores`
pins the process; it is the approach JAX's maintainers recommend for limiting
its CPU threads (jax-ml/jax#1539).

:func:`interrupt_exits` makes Ctrl-C end a command promptly: Python runs its SIGINT
handler only between bytecodes of the main thread, so during an XLA compilation (C++,
minutes) a KeyboardInterrupt waits, and one raised inside JAX's tracing machinery has
crashed the interpreter (SIGSEGV).

:func:`frozen_gc` keeps Python's full garbage collections short during a flight: a
process that has compiled its programs holds millions of objects, and a collection of
the oldest generation walks them all (208 ms, measured here in a loopback flight,
holding the interpreter while no setpoint went out).
"""

from __future__ import annotations

import contextlib
import gc
import os
import signal
import sys
import threading
import warnings

__all__ = [
    "DEFAULT_CACHE_DIR",
    "available_cpus",
    "enable_compilation_cache",
    "frozen_gc",
    "interrupt_exits",
    "limit_cpu_cores",
    "pin_to_cpus",
    "pin_for_benchmark",
    "prepare_worker",
]


_FROZEN = [0]  # the frozen_gc blocks open
_FROZEN_LOCK = threading.Lock()


@contextlib.contextmanager
def frozen_gc():
    """A block whose garbage collections skip every object alive when it began: one
    collection, then ``gc.freeze()`` (the objects move to the permanent generation,
    which collections ignore), ``gc.unfreeze()`` when the last open block ends (blocks
    nest, in any thread). Objects the block makes are collected as usual."""
    with _FROZEN_LOCK:
        if _FROZEN[0] == 0:
            gc.collect()
            gc.freeze()
        _FROZEN[0] += 1
    try:
        yield
    finally:
        with _FROZEN_LOCK:
            _FROZEN[0] -= 1
            if _FROZEN[0] == 0:
                gc.unfreeze()


def _jax_backends_started() -> bool:
    try:
        from jax._src import xla_bridge
    except ImportError:  # pragma: no cover - layout of a future JAX
        return False
    started = getattr(xla_bridge, "backends_are_initialized", None)
    return bool(started()) if started is not None else False


def pin_for_benchmark(num_cores: int) -> str:
    """A benchmark's ``--cores N``: pin this process to ``num_cores`` CPUs
    (:func:`limit_cpu_cores`) when it is ≥ 1, keep them all when it is 0; returns the
    line that reports which (``"pinned to CPUs [0]"``, ``"all CPUs: [0, 1]"``)."""
    if num_cores > 0:
        return f"pinned to CPUs {limit_cpu_cores(num_cores)}"
    return f"all CPUs: {available_cpus()}"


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
    if isinstance(num_cores, bool) or not isinstance(num_cores, int):
        raise TypeError(f"num_cores must be an int, got {type(num_cores).__name__}")
    if num_cores < 1:
        raise ValueError(f"num_cores must be >= 1, got {num_cores}")
    allowed = available_cpus()
    if num_cores > len(allowed):
        raise ValueError(
            f"num_cores = {num_cores} but only {len(allowed)} CPUs are available: {allowed}"
        )
    return pin_to_cpus(allowed[:num_cores], stacklevel=3)


def available_cpus() -> list[int]:
    """The CPU ids this process may run on (its affinity), sorted.

    Raises:
      OSError: the platform has no ``sched_getaffinity`` (e.g. macOS).
    """
    if not hasattr(os, "sched_getaffinity"):
        raise OSError("pinning to CPU cores needs os.sched_setaffinity (Linux)")
    return sorted(os.sched_getaffinity(0))


def pin_to_cpus(cpus, *, stacklevel: int = 2) -> list[int]:
    """Pin this process (all its current threads) to the CPU ids ``cpus``.

    Same caveat as :func:`limit_cpu_cores` (call it before the first JAX computation).

    Raises:
      ValueError: ``cpus`` is empty or names a CPU the process may not run on.
      OSError: the platform has no ``sched_setaffinity``.
    """
    cpus = {int(c) for c in cpus}
    allowed = set(available_cpus())
    if not cpus or not cpus <= allowed:
        raise ValueError(f"cpus must be a non-empty subset of {sorted(allowed)}, got {cpus}")
    if _jax_backends_started():
        warnings.warn(
            "CPU pinning after JAX started its CPU backend: XLA's thread pool "
            "keeps its size; pin before the first JAX computation",
            RuntimeWarning,
            stacklevel=stacklevel,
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


DEFAULT_CACHE_DIR = os.path.join(
    os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache"),
    "ovs_jax",
    "xla",
)
"""Where :func:`enable_compilation_cache` keeps compiled programs unless
``JAX_COMPILATION_CACHE_DIR`` says otherwise."""


def enable_compilation_cache(path: str | None = None) -> str:
    """Turn on JAX's persistent compilation cache, so that a program compiled by one
    process (a sweep's driver or one of its workers, or an earlier run) is loaded
    from disk by the next instead of compiled again.

    The folder: ``path``, else ``$JAX_COMPILATION_CACHE_DIR``, else
    :data:`DEFAULT_CACHE_DIR`. Only programs that took ≥ 1 s to compile are kept
    (``$JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS`` overrides). Imports JAX.

    Returns:
      The cache folder.
    """
    import jax

    folder = path or os.environ.get("JAX_COMPILATION_CACHE_DIR") or DEFAULT_CACHE_DIR
    os.makedirs(folder, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", folder)
    min_secs = float(os.environ.get("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", min_secs)
    return folder


def prepare_worker(cpu: int | None = None) -> None:
    """Set up a fresh worker process of a sweep before its first JAX computation:
    pinned to the CPU ``cpu`` (None: not pinned), float64 on (as in every ``ovs``
    command), the persistent compilation cache on (:func:`enable_compilation_cache`),
    and Ctrl-C ignored (the driver, which got it too, stops the workers)."""
    with contextlib.suppress(ValueError):  # the main thread only
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    if cpu is not None:
        pin_to_cpus([cpu])
    import jax

    jax.config.update("jax_enable_x64", True)
    enable_compilation_cache()


@contextlib.contextmanager
def interrupt_exits(status: int = 130, message: str = "interrupted"):
    """Within the block, SIGINT (Ctrl-C) ends the process at once with exit status
    ``status`` (130 = 128 + SIGINT, the shell's convention), after writing ``message``
    to stderr — whatever the main thread is doing, compiling included.

    How: the C-level signal handler writes the signal number to a pipe
    (:func:`signal.set_wakeup_fd`) and a watcher thread, blocked on that pipe, wakes
    and calls :func:`os._exit` (no KeyboardInterrupt unwinds through JAX, no
    interpreter teardown races XLA's threads). What the block writes must therefore
    be safe to stop at any instant: the sweep writes its files to a temporary name
    and renames them. Outside the main thread this does nothing. The previous
    handler is restored on exit.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    read_fd, write_fd = os.pipe()
    os.set_blocking(write_fd, False)

    def watch():
        while True:
            try:
                data = os.read(read_fd, 64)
            except OSError:
                return
            if not data:
                return
            if signal.SIGINT in data:
                with contextlib.suppress(Exception):
                    sys.stdout.flush()
                os.write(2, f"\novs: {message}\n".encode())
                os._exit(status)

    old_handler = signal.signal(signal.SIGINT, lambda signum, frame: None)
    old_fd = signal.set_wakeup_fd(write_fd, warn_on_full_buffer=False)
    watcher = threading.Thread(target=watch, name="sigint-watcher", daemon=True)
    watcher.start()
    try:
        yield
    finally:
        signal.set_wakeup_fd(old_fd)
        signal.signal(signal.SIGINT, old_handler)
        os.close(write_fd)
        watcher.join(timeout=1.0)
        os.close(read_fd)
