"""Gradients of a solution through an active hard constraint, with and without the
KKT polish, paper size, CPU.

The facade problem (100 features, n_k = 20, N = 64) at t_f = 4.2 s with H = 0.03 and
a floor ``MinAltitude(0.7)`` that the plan rests on, solved to ``rtol = 1e-10``. The
loss is a quantity of the solution, not the optimal cost: the mean of ‖p(t)‖² over
201 times of the plan (and, for comparison, the optimal cost J*). For
``polish_iterations`` 0 (the augmented Lagrangian alone, which stops once every row
is within 1e-6) and 3 (Newton steps on the KKT conditions,
``planning.implicit.kkt_polish``): the solve's status, inner iterations and
stationarity residual ‖∇J + Aᵀν‖ (without the polish: the inner Gauss–Newton's
‖Jᵀh‖), then per input (H, the floor height, t_f) and quantity ``jax.jacrev`` (the
KKT rule, which always polishes; the cost by the envelope theorem) against central
differences of the same solve at steps 1e-4, 1e-5, 1e-6, and their relative
differences.

Run:  python benchmarks/constrained_gradient.py [--cores 1]
"""

from __future__ import annotations

import argparse
import functools
import time

import jax
from report import report

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import ovs_jax as ov  # noqa: E402
from ovs_jax.experiments.problems import facade_problem  # noqa: E402
from ovs_jax.planning import MinAltitude, bezier  # noqa: E402
from ovs_jax.runtime import pin_for_benchmark  # noqa: E402

POINT = (0.03, 0.7, 4.2)  # H, floor height [m], t_f [s]
NAMES = ("H", "floor height", "t_f")
STEPS = (1e-4, 1e-5, 1e-6)
NUM_TIMES = 201


@functools.lru_cache(maxsize=1)
def problem():
    """The facade problem (built after the process is pinned: no JAX work before)."""
    return facade_problem(100, t_f=4.2)


def solve(image, floor, t_f, polish):
    args = list(problem().arguments())
    args[5] = t_f
    return ov.optimize_trajectory(
        *args,
        weights=ov.Weights(image=image),
        constraints=(MinAltitude(floor),),
        rtol=1e-10,
        max_iterations=200,
        polish_iterations=polish,
    )


QUANTITIES = ("mean ‖p(t)‖² of the plan", "optimal cost J*")


def values(image, floor, t_f, polish):
    """``([mean ‖p(t)‖² over the plan, its cost J*] (2,), the plan)``."""
    traj = solve(image, floor, t_f, polish)
    times = jnp.linspace(0.0, 1.0, NUM_TIMES) * traj.t_f
    flat = bezier.evaluate(traj.control_points, times, traj.t_f, 0)[0]
    return jnp.stack([jnp.mean(jnp.sum(flat[:, :3] ** 2, axis=-1)), traj.info.cost]), traj


def rows(polish: int) -> None:
    t0 = time.perf_counter()
    _, traj = values(*POINT, polish)
    active = int(jnp.sum(traj.multipliers.hull > 0)) + int(jnp.sum(traj.multipliers.sample > 0))
    status = ov.planning.SolverStatus(int(traj.info.status)).name
    print(
        f"polish_iterations = {polish}: status {status}, "
        f"{int(traj.info.num_iterations)} inner iterations, {active} active rows, worst "
        f"violation {float(traj.info.max_violation):.1e} m, stationarity residual "
        f"{float(traj.info.gradient_norm):.1e} (first solve {time.perf_counter() - t0:.0f} s)"
    )
    grads = jax.jacrev(lambda *a: values(*a, polish)[0], argnums=(0, 1, 2))(*POINT)
    fds = {}  # (input, step) -> (2,) central differences of both quantities
    for i in range(len(NAMES)):
        for eps in STEPS:
            hi, lo = list(POINT), list(POINT)
            hi[i] += eps
            lo[i] -= eps
            diff = values(*hi, polish)[0] - values(*lo, polish)[0]
            fds[i, eps] = np.asarray(diff) / (2 * eps)
    for q, quantity in enumerate(QUANTITIES):
        print(f"{quantity}:")
        print("| input | AD (KKT rule) | " + " | ".join(f"CD {e:g}" for e in STEPS) + " | "
              + " | ".join(f"rel. diff. {e:g}" for e in STEPS) + " |")  # fmt: skip
        print("|---" * (2 + 2 * len(STEPS)) + "|")
        for i, name in enumerate(NAMES):
            g = float(grads[i][q])
            cd = [float(fds[i, e][q]) for e in STEPS]
            rel = [abs(g - f) / abs(f) for f in cd]
            print(
                f"| {name} | {g:.8g} | " + " | ".join(f"{f:.8g}" for f in cd) + " | "
                + " | ".join(f"{r:.1e}" for r in rel) + " |"
            )  # fmt: skip


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cores", type=int, default=1, help="pin to this many cores (0: all)")
    args = parser.parse_args()
    print(pin_for_benchmark(args.cores))
    print(f"JAX {jax.__version__}, {jax.devices()}")
    for polish in (0, 3):
        rows(polish)


if __name__ == "__main__":
    with report("constrained_gradient"):
        main()
