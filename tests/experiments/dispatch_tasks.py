"""Cheap tasks for the dispatch tests (importable by spawned worker processes: the
test's folder is on their ``sys.path``)."""

import os
import time

from ovs_jax.experiments.results import RESULT_FIELDS


def square(task):
    """``task ** 2``; raises on 3; kills its own process (no Python cleanup) on 5."""
    if task == 3:
        raise RuntimeError("task 3 is bad")
    if task == 5:
        os._exit(7)
    time.sleep(0.05)
    return task * task


def trial_row(trial, log=None, delay=0.02):
    """A results row for ``(method, t_f, seed)`` whose values depend on the trial
    only; appends ``"start <seed>"`` to ``log`` first (what ran, and how often)."""
    method, t_f, seed = trial
    if log is not None:
        with open(log, "a") as fh:
            fh.write(f"start {seed}\n")
    time.sleep(delay)
    row = {f: float(seed) * 0.5 for f in RESULT_FIELDS}
    row.update(method=method, t_f=t_f, seed=seed, fidelity="ideal", failed=False)
    row.update(failure_time=None, mode="mpc")
    return row
