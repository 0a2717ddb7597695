"""Independent tasks run in this process, on local worker processes or on a Dask
cluster, their outcomes streamed back to the caller as each finishes (an edge
module: processes and the network; it imports no JAX).

The caller (a sweep's *driver*) is the only one that writes results: workers compute
and return. A task's outcome is its value or, where it raised, its traceback
(:class:`Outcome`); a worker process that dies (killed, out of memory, a crash in C)
is detected and the task that killed it is reported as an error, the others re-run.

Three ways to run (:func:`run_tasks`):

* ``workers=1, cluster=None``: in this process, one task after the other.
* ``workers=N``: N local processes (``spawn``-started, so no JAX state is forked),
  each pinned to its own CPU and prepared once by ``setup(cpu)``; at most N tasks
  in flight. Where a worker dies, every task then in flight is suspect: each is run
  again alone, so that the one that kills its worker again is known, and reported.
* ``cluster=ADDRESS``: a Dask distributed cluster (``"local"`` starts one of N
  single-threaded worker processes on this machine). Dask re-runs the tasks of a
  worker that died elsewhere and gives up on a task that killed
  ``distributed.scheduler.allowed-failures`` workers (reported as an error).
  Dask rather than Ray: its futures are all a sweep needs (no actors or object
  store), it is pure Python and small (a few MB against Ray's hundreds), its
  ``LocalCluster`` starts in seconds, and the same code reaches SSH, SLURM/PBS
  (``dask-jobqueue``) and Kubernetes clusters through a scheduler address.
"""

from __future__ import annotations

import collections
import dataclasses
import multiprocessing
import os
import threading
import time
import traceback
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from ..runtime import available_cpus

__all__ = ["LOCAL_CLUSTER", "Outcome", "call_task", "check_workers", "run_tasks"]

LOCAL_CLUSTER = "local"
"""The ``cluster`` address that starts a Dask cluster on this machine."""

WORKER_DIED = (
    "the worker process running this task died (killed by a signal, out of memory, or a "
    "crash outside Python), twice, each time running it alone"
)


@dataclasses.dataclass(frozen=True)
class Outcome:
    """How one task ended.

    Attributes:
      task: the task as given to :func:`run_tasks`.
      value: what ``fn(task)`` returned (None on error).
      error: None, or the traceback text of what went wrong.
    """

    task: Any
    value: Any = None
    error: str | None = None

    @property
    def ok(self) -> bool:
        """Whether the task returned a value."""
        return self.error is None


def call_task(fn: Callable[[Any], Any], task) -> tuple[Any, str | None]:
    """``(fn(task), None)``, or ``(None, traceback text)`` where it raised an
    ``Exception`` (the traceback travels back from a worker as text)."""
    try:
        return fn(task), None
    except Exception:  # noqa: BLE001 - reported as the task's error, the run goes on
        return None, traceback.format_exc()


def check_workers(workers, cluster) -> tuple[int, str | None]:
    """``(workers, cluster)`` checked: ``workers`` an int ≥ 1, ``cluster`` None or a
    non-empty address (``"local"`` or e.g. ``"tcp://host:8786"``).

    Raises:
      TypeError, ValueError: naming the bad argument.
    """
    if isinstance(workers, bool) or not isinstance(workers, int):
        raise TypeError(f"workers must be an int, got {type(workers).__name__}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if cluster is not None and (not isinstance(cluster, str) or not cluster.strip()):
        raise ValueError(
            f"cluster must be None, {LOCAL_CLUSTER!r} or a scheduler address, got {cluster!r}"
        )
    return workers, None if cluster is None else cluster.strip()


def run_tasks(
    fn: Callable[[Any], Any],
    tasks: Iterable,
    *,
    workers: int = 1,
    cluster: str | None = None,
    setup: Callable[[int | None], None] | None = None,
) -> Iterator[Outcome]:
    """Run ``fn(task)`` for every task; yield an :class:`Outcome` as each finishes
    (in completion order, not submission order).

    Args:
      fn: a picklable function of one task (for workers: defined at module level, or
        a ``functools.partial`` of one).
      tasks: picklable tasks.
      workers: processes (1: in this process, unless ``cluster`` is given).
      cluster: None, ``"local"`` (a Dask cluster of ``workers`` processes here) or a
        Dask scheduler address.
      setup: called once in each worker process before its first task with the CPU
        id that worker should pin itself to (:func:`worker_cpus`: the CPUs of this
        process in turn; None on a remote cluster); not called when running in this
        process.

    Closing the iterator early (or an exception in the caller's loop) stops the
    workers.

    Raises:
      ImportError: ``cluster`` given without Dask installed (the ``cluster`` extra).
    """
    workers, cluster = check_workers(workers, cluster)
    tasks = list(tasks)
    if cluster is not None:
        return _run_on_dask(fn, tasks, cluster, workers, setup)
    if workers == 1:
        return (Outcome(task, *call_task(fn, task)) for task in tasks)
    return _run_on_processes(fn, tasks, workers, setup)


# --- local processes -----------------------------------------------------------------


def _watch_parent(parent_pid: int) -> None:
    """End this worker when its parent (the driver) is gone, e.g. SIGKILLed: a worker
    must not go on computing (and holding its core) for nobody."""
    while True:
        if os.getppid() != parent_pid:
            os._exit(1)
        time.sleep(0.5)


def _start_worker(setup, cpus, counter, parent_pid) -> None:
    """A pool worker's initializer: its index from the shared counter, its CPU from
    the index, then ``setup(cpu)``."""
    threading.Thread(target=_watch_parent, args=(parent_pid,), daemon=True).start()
    with counter.get_lock():
        index = counter.value
        counter.value += 1
    if setup is not None:
        setup(cpus[index % len(cpus)])


def worker_cpus(workers: int) -> list[int]:
    """The CPU of each of ``workers`` local workers: the process's CPUs in turn (more
    workers than CPUs share them)."""
    try:
        cpus = available_cpus()
    except OSError:  # pragma: no cover - no affinity API
        cpus = list(range(os.cpu_count() or 1))
    return [cpus[i % len(cpus)] for i in range(workers)]


def _new_pool(workers: int, setup) -> ProcessPoolExecutor:
    context = multiprocessing.get_context("spawn")
    counter = context.Value("i", 0)
    return ProcessPoolExecutor(
        max_workers=workers,
        mp_context=context,
        initializer=_start_worker,
        initargs=(setup, worker_cpus(workers), counter, os.getpid()),
    )


def _stop_pool(pool: ProcessPoolExecutor) -> None:
    """Stop a pool now: cancel what has not started and end its processes (a running
    task would otherwise finish first)."""
    processes = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in processes:
        if proc.is_alive():
            proc.terminate()
    for proc in processes:
        proc.join(timeout=5)


def _run_on_processes(fn, tasks, workers: int, setup) -> Iterator[Outcome]:
    pending = collections.deque(enumerate(tasks))
    suspects: collections.deque = collections.deque()  # in flight when a worker died
    deaths: collections.Counter = collections.Counter()  # deaths while running alone
    in_flight: dict = {}  # future -> (index, task)
    pool = None
    try:
        while pending or suspects or in_flight:
            if pool is None:
                pool = _new_pool(workers, setup)
            if suspects:  # one at a time, alone in the pool: a death names its task
                if not in_flight:
                    item = suspects.popleft()
                    in_flight[pool.submit(call_task, fn, item[1])] = item
            else:
                while pending and len(in_flight) < workers:
                    item = pending.popleft()
                    in_flight[pool.submit(call_task, fn, item[1])] = item
            done, _ = wait(list(in_flight), return_when=FIRST_COMPLETED)
            crashed = []
            for future in done:
                item = in_flight.pop(future)
                try:
                    value, error = future.result()
                except BrokenProcessPool:
                    crashed.append(item)
                    continue
                yield Outcome(item[1], value, error)
            if not crashed:
                continue
            crashed += list(in_flight.values())  # a broken pool fails all it holds
            in_flight.clear()
            _stop_pool(pool)
            pool = None
            if len(crashed) == 1:  # it ran alone: its worker died running it
                deaths[crashed[0][0]] += 1
                if deaths[crashed[0][0]] >= 2:
                    yield Outcome(crashed[0][1], None, WORKER_DIED)
                    continue
            suspects.extend(sorted(crashed, key=lambda it: it[0]))
    finally:
        if pool is not None:
            _stop_pool(pool)


# --- Dask ----------------------------------------------------------------------------

_PREPARED: set = set()


def _call_on_dask_worker(fn, task, setup, cpus):
    """Run one task on a Dask worker, preparing the worker process first (once):
    ``setup(cpu)`` with the CPU of the worker's index in ``cpus`` (None: no pinning)."""
    if setup is not None and "setup" not in _PREPARED:
        cpu = None
        if cpus:
            from distributed import get_worker

            name = str(get_worker().name)
            cpu = cpus[int(name) % len(cpus)] if name.isdigit() else None
        setup(cpu)
        _PREPARED.add("setup")
    return call_task(fn, task)


def _run_on_dask(fn, tasks, address: str, workers: int, setup) -> Iterator[Outcome]:
    try:
        from distributed import Client, LocalCluster, as_completed
    except ImportError as exc:
        raise ImportError(
            "a cluster needs Dask distributed: pip install 'ovs_jax[cluster]'"
        ) from exc
    cluster = client = None
    try:
        if address == LOCAL_CLUSTER:
            cluster = LocalCluster(
                n_workers=workers,
                threads_per_worker=1,
                processes=True,
                dashboard_address=None,
            )
            client = Client(cluster)
            cpus = worker_cpus(workers)
        else:
            client = Client(address)
            cpus = None  # a remote worker's index is not a CPU of this machine
        futures = {
            client.submit(_call_on_dask_worker, fn, task, setup, cpus, pure=False): task
            for task in tasks
        }
        for future in as_completed(list(futures)):
            task = futures.pop(future)
            try:
                value, error = future.result()
            except Exception:  # noqa: BLE001 - e.g. KilledWorker: the task's error
                value, error = None, traceback.format_exc()
            future.release()
            yield Outcome(task, value, error)
    finally:
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
