"""A tiny sweep driver for the kill-and-resume test: ``python dispatch_driver.py OUT
LOG TRIALS WORKERS`` runs (resumes) ``TRIALS`` cheap trials on ``WORKERS`` processes
into ``OUT/results.json`` through the sweep's own writer and dispatcher."""

import functools
import sys

import dispatch_tasks

from ovs_jax.experiments.dispatch import run_tasks
from ovs_jax.experiments.results import ResultStore

if __name__ == "__main__":
    out, log, n, workers = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
    trials = [("ovs", 3.0, s) for s in range(n)]
    store = ResultStore(
        f"{out}/results.json", trials, "ideal", "mpc", {"toy": 1}, resume=True, overwrite=False
    )
    fn = functools.partial(dispatch_tasks.trial_row, log=log)
    for outcome in run_tasks(fn, store.todo(), workers=workers):
        store.add(outcome.value)
    store.save()
