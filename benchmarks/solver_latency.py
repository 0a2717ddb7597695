"""Solver latency on the paper-size problem (n_k = 20, N = 64, M = 100), CPU.

Prints median wall times (after compilation) and their ratios, all measured in
this run ((a) and (c) interleaved, call by call, so that both see the same
machine phases):
  (a) exact structured Gauss–Newton, warm-started as in MPC re-planning
      (previous plan shifted by 0.1 s, the state perturbed as by force noise),
  (b) a cold solve to convergence,
  (c) the same warm-started GN with a forward-difference Jacobian (the paper's method),
  (d) scipy.optimize.least_squares on the same residual from the same warm start,
  (e) 7 speeds in one batched (vmapped) call vs 7 sequential calls,
  (f) the ceiling of (c)/(a): (a) with max_iterations = 0 (input checks, boundary
      conditions, warm-start fit, the initial normal equations, the outputs; timed
      interleaved with (a) and (c)). Even if every iteration of (a) took no time,
      (c)/(a) could not exceed (c)/(f).

By default the process is pinned to one core (``--cores 1``, see
``ovs_jax.limit_cpu_cores``): XLA's 2-thread CPU runtime is slower on programs this
small; every variant, scipy included, runs under the same setting. ``--cores 0``
uses every core.

Run:  python benchmarks/solver_latency.py [--repeats 30] [--cores 1]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import ovs_jax as ov  # noqa: E402
from ovs_jax.experiments.problems import facade_problem  # noqa: E402
from ovs_jax.planning.discretization import discretize  # noqa: E402
from ovs_jax.planning.optimize import prepare  # noqa: E402
from ovs_jax.vehicles import StartDerivatives  # noqa: E402


def timed(fn, repeats):
    out = jax.block_until_ready(fn())  # warm-up (and compile)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def timed_interleaved(fns, rounds, calls):
    """Median time per call of each function, the functions called in turn
    (``calls[name]`` calls per round), so that all of them see the same machine
    phases: this machine's speed drifts by up to 2x within minutes, which a
    back-to-back measurement would fold into the ratio."""
    outs = {k: jax.block_until_ready(f()) for k, f in fns.items()}
    times = {k: [] for k in fns}
    for _ in range(rounds):
        for k, f in fns.items():
            for _ in range(calls[k]):
                t0 = time.perf_counter()
                outs[k] = jax.block_until_ready(f())
                times[k].append(time.perf_counter() - t0)
    return {k: (statistics.median(v), outs[k]) for k, v in times.items()}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--cores", type=int, default=1, help="pin to this many cores (0: all)")
    args = parser.parse_args()
    if args.cores > 0:
        print(f"pinned to CPUs {ov.limit_cpu_cores(args.cores)}")
    else:
        print(f"all CPUs: {sorted(os.sched_getaffinity(0))}")
    m = 100
    problem = facade_problem(m)  # the shared problem of the tests and `ovs demo`
    start, goal, pts, pix, cam, t_f = problem.arguments()
    print(f"devices: {jax.devices()}; n_k = 20, N = 64, M = {m}")

    t0 = time.perf_counter()
    plan = jax.block_until_ready(
        ov.optimize_trajectory(start, goal, pts, pix, cam, t_f, max_iterations=100)
    )
    print(f"compile + first cold solve: {time.perf_counter() - t0:.1f} s")

    # The MPC re-plan: 0.1 s into the plan, state perturbed (force noise ~ 1 N for 0.1 s).
    off = 0.1
    st, u = plan.at(off)
    flat = plan.flat_outputs(off)[0]
    s1 = jax.tree_util.tree_map(lambda a: a[0], st)
    s1 = s1.replace(velocity=s1.velocity + np.array([0.05, -0.05, 0.03]))
    tdot = float(ov.Quadrotor().mass * jnp.dot(s1.rotation[:, 2], flat[3, :3]))
    warm_kw = dict(
        init=plan,
        init_offset=off,
        start_derivatives=StartDerivatives(
            thrust=u[0, 3],
            thrust_rate=tdot,
            yaw_acceleration=float(flat[2, 3]),
            yaw_jerk=float(flat[3, 3]),
        ),
        max_iterations=10,
        rtol=1e-3,
    )

    def warm(jacobian="exact", **changes):
        return ov.optimize_trajectory(
            s1, goal, pts, pix, cam, t_f - off, jacobian=jacobian, **{**warm_kw, **changes}
        )

    t0 = time.perf_counter()
    jax.block_until_ready(warm())
    compile_a = time.perf_counter() - t0
    # (a), (c) and (f) interleaved: 4 warm calls per forward-difference call, per round.
    rounds = max(3, args.repeats // 2)
    res = timed_interleaved(
        {
            "a": warm,
            "c": lambda: warm("forward_difference"),
            "f": lambda: warm(max_iterations=0),
        },
        rounds,
        {"a": 4, "c": 1, "f": 2},
    )
    (ta, ra), (tc, rc), (tf0, _) = res["a"], res["c"], res["f"]
    tb, rb = timed(
        lambda: ov.optimize_trajectory(start, goal, pts, pix, cam, t_f, max_iterations=100),
        max(3, args.repeats // 4),
    )

    # (d) scipy on the same residual h(ξ), from the same warm start.
    from scipy.optimize import least_squares

    prepared = prepare(s1, goal, pts, pix, cam, t_f - off, **warm_kw)
    prob = discretize(prepared.problem, prepared.config)
    shape = prob.s_init.shape
    h = jax.jit(lambda x: prob.residual_vector(x.reshape(shape)))
    h(np.asarray(prob.s_init).ravel())

    def scipy_solve():  # same relative tolerance as (a)
        return least_squares(
            lambda x: np.asarray(h(x)),
            np.asarray(prob.s_init).ravel(),
            method="trf",
            ftol=1e-3,
            max_nfev=2000,
        )

    td, rd = timed(scipy_solve, 3)

    speeds = jnp.array([4.0, 3.8, 3.6, 3.4, 3.2, 3.0, 2.8])
    batch = lambda: ov.optimize_trajectory(start, goal, pts, pix, cam, speeds)  # noqa: E731
    t0 = time.perf_counter()
    jax.block_until_ready(batch())
    compile_e = time.perf_counter() - t0
    te_batch, _ = timed(batch, 3)

    def sequential():
        return [ov.optimize_trajectory(start, goal, pts, pix, cam, float(s)) for s in speeds]

    te_seq, _ = timed(sequential, 3)

    print(f"\ncompile: warm-start solver {compile_a:.1f} s, batched sweep {compile_e:.1f} s")
    print(
        f"(a) exact structured GN, warm start (MPC re-plan): {ta * 1e3:8.2f} ms median "
        f"({int(ra.info.num_iterations)} iterations, cost {float(ra.info.initial_cost):.2f}"
        f" -> {float(ra.info.cost):.2f}) = {1 / ta:.0f} Hz"
    )
    print(
        f"(b) cold solve to convergence:                  {tb * 1e3:8.2f} ms "
        f"({int(rb.info.num_iterations)} iterations)"
    )
    print(
        f"(c) forward-difference GN, same warm start:     {tc * 1e3:8.2f} ms "
        f"({int(rc.info.num_iterations)} iterations, cost -> {float(rc.info.cost):.2f})"
    )
    print(
        f"(d) scipy least_squares (trf, 2-point):         {td * 1e3:8.2f} ms "
        f"({rd.nfev} evaluations, cost -> {rd.cost:.2f})"
    )
    print(f"(e) 7 speeds batched: {te_batch * 1e3:.1f} ms; sequential: {te_seq * 1e3:.1f} ms")
    print(f"(f) (a) with 0 iterations (fixed work + initial normal equations): {tf0 * 1e3:.2f} ms")
    print("\nratios (same run):")
    print(f"  (c)/(a) forward-difference vs exact: {tc / ta:6.1f}x  (target >= 20x)")
    print(f"  (d)/(a) scipy vs exact:              {td / ta:6.1f}x")
    print(f"  (e) sequential / batched:            {te_seq / te_batch:6.2f}x")
    print(f"  (c)/(f) ceiling of (c)/(a):          {tc / tf0:6.1f}x  (iterations of (a) free)")
    print(f"  (a) target <= 5 ms: {'met' if ta <= 5e-3 else 'NOT met'} ({ta * 1e3:.2f} ms)")


if __name__ == "__main__":
    main()
