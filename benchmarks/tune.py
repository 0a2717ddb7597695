"""Weight tuning with optax through the implicit gradients of the solver.

Tunes the image weight H (and the thrust weight R_T) to minimize the worst image
error over a batch of speeds subject to an RMS-thrust budget
(:func:`ovs_jax.planning.research.tuning_objective`), on the paper-size problem with
synthetic facade features, and prints the objective, worst pixel error and worst RMS thrust per step
and the wall time of one objective + gradient evaluation.

Run:  python benchmarks/tune.py [--steps 5]
"""

from __future__ import annotations

import argparse
import sys

from report import report

from ovs_jax.cli import main

if __name__ == "__main__":
    import time

    with report("tune"):  # takes --write off the command line first
        parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
        parser.add_argument("--steps", type=int, default=5)
        args = parser.parse_args()
        t0 = time.perf_counter()
        code = main(["tune", "--steps", str(args.steps), "--thrust-weight"])
        print(f"total wall time (including compilation): {time.perf_counter() - t0:.1f} s")
    sys.exit(code)
