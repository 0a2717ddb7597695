"""Solver latency on the paper-size problem (n_k = 20, N = 64, M = 100), CPU.

Prints median wall times (after compilation) and their ratios, all measured in this
run, the contenders timed interleaved, call by call, so that they see the same
machine phases (this machine's speed drifts by up to 2x within minutes):

  (a) the prepared re-planner (``ovs_jax.simulation.Replanner``), warm MPC re-plan
      (previous plan shifted by 0.1 s, the state perturbed as by force noise),
      converged mode (to rtol 1e-3, at most 10 iterations), returning lean plans as
      the closed loops use it (``lean=True``: curves, positions, status); the same
      with full plans (every sampled state, control and the image error); and the
      same re-plan through the one-shot ``optimize_trajectory`` (input checks,
      packing, full plan);
  (b) the prepared re-planner with k = 1 and k = 2 real-time iterations, and k = 0
      (the fixed cost: boundary conditions, warm-start fit, outputs);
  (c) per-iteration cost, exact structured normal equations vs a forward-difference
      Jacobian (the paper's method): (t(k = 2) - t(k = 0)) / 2 of real-time
      iterations, fixed cost excluded (k = 2 evaluates the normal equations twice and
      the cost once, k = 0 the cost once: the difference is two iterations' normal
      equations and steps); each compiled as ``optimize_trajectory``
      compiles it (the forward-difference solve with XLA's default options, under
      which it runs faster; ``ovs_jax.compilation``);
  (d) optimistix.LevenbergMarquardt on the public residual
      (``ovs_jax.planning.least_squares.residual``) of the same re-plan, from the
      same warm start, to the cost (a) reaches: the fewest max_steps that get there;
      scipy.optimize.least_squares likewise;
  (e) a cold solve to convergence;
  (f) 7 speeds in one batched (vmapped) one-shot call vs 7 sequential calls;
  (g) the bounds of this design on (a) and (b), from (b): a real-time iteration
      (k = 1: the fixed cost, the normal equations at the start, a step, the cost of
      the trial point) does all that k = 0 does (the fixed cost and a cost
      evaluation) and more; the converged re-plan (2 iterations: normal equations
      and a trial cost each) all that k = 2 does (normal equations twice, one trial
      cost) and more.

By default the process is pinned to one core (``--cores 1``, see
``ovs_jax.limit_cpu_cores``): XLA's 2-thread CPU runtime is slower on programs this
small; every variant, optimistix and scipy included, runs under the same setting.

Run:  python benchmarks/solver_latency.py [--repeats 30] [--cores 1]
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time

import jax
from report import report

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import ovs_jax as ov  # noqa: E402
from ovs_jax.experiments.problems import facade_problem  # noqa: E402
from ovs_jax.planning.discretization import discretize  # noqa: E402
from ovs_jax.planning.least_squares import cost as ls_cost  # noqa: E402
from ovs_jax.planning.least_squares import residual  # noqa: E402
from ovs_jax.runtime import pin_for_benchmark  # noqa: E402
from ovs_jax.simulation import Replanner  # noqa: E402
from ovs_jax.simulation.mpc import ReplanInputs, mpc_problem  # noqa: E402
from ovs_jax.vehicles import StartDerivatives  # noqa: E402


def timed(fn, repeats):
    out = jax.block_until_ready(fn())  # warm-up (and compile)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def timed_interleaved(fns, rounds, calls=None):
    """Median time per call of each function, the functions called in turn
    (``calls[name]`` calls per round)."""
    calls = calls or {}
    outs = {k: jax.block_until_ready(f()) for k, f in fns.items()}
    times = {k: [] for k in fns}
    for _ in range(rounds):
        for k, f in fns.items():
            for _ in range(calls.get(k, 1)):
                t0 = time.perf_counter()
                outs[k] = jax.block_until_ready(f())
                times[k].append(time.perf_counter() - t0)
    return {k: (statistics.median(v), outs[k]) for k, v in times.items()}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--cores", type=int, default=1, help="pin to this many cores (0: all)")
    args = parser.parse_args()
    print(pin_for_benchmark(args.cores))
    m = 100
    problem = facade_problem(m)  # the shared problem of the tests and `ovs demo`
    start, goal, pts, pix, cam, t_f = problem.arguments()
    vehicle = ov.vehicles.default_vehicle()
    print(f"JAX {jax.__version__}, {jax.devices()}; n_k = 20, N = 64, M = {m}")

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
    horizon = t_f - off
    features = ov.planning.Features(pts, pix, np.ones(m))
    weights = ov.Weights()

    def replanner(iterations, lean=True):
        rti = None if iterations == "converge" else iterations
        options = ov.MPCOptions(realtime_iterations=rti)
        return Replanner(vehicle, cam, weights, options, lean=lean)

    planners = {k: replanner(k) for k in ("converge", 0, 1, 2)}
    planners["full"] = replanner("converge", lean=False)

    def prepared(k):
        return lambda: planners[k].replan(s1, goal, features, horizon, plan, off)

    # The same re-plan through the one-shot API (checks and packing per call).
    tdot = float(vehicle.mass * jnp.dot(s1.rotation[:, 2], flat[3, :3]))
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

    def one_shot():
        return ov.optimize_trajectory(s1, goal, pts, pix, cam, horizon, **warm_kw)

    def fixed(k, jacobian):
        kw = {**warm_kw, "max_iterations": k, "fixed_iterations": True, "jacobian": jacobian}
        return lambda: ov.optimize_trajectory(s1, goal, pts, pix, cam, horizon, **kw)

    rounds = max(3, args.repeats // 2)
    t0 = time.perf_counter()
    jax.block_until_ready([prepared(k)() for k in planners])
    print(f"compile the prepared re-planners: {time.perf_counter() - t0:.1f} s")
    res = timed_interleaved(
        {
            "prepared": prepared("converge"),
            "full": prepared("full"),
            "one_shot": one_shot,
            "k0": prepared(0),
            "k1": prepared(1),
            "k2": prepared(2),
        },
        rounds * 2,
    )
    ta, ra = res["prepared"]
    t_one, _ = res["one_shot"]
    t_full, _ = res["full"]
    tk0, tk1, tk2 = res["k0"][0], res["k1"][0], res["k2"][0]
    it_k = (tk2 - tk0) / 2

    per_iter = timed_interleaved(
        {
            "ex0": fixed(0, "exact"),
            "ex2": fixed(2, "exact"),
            "fd0": fixed(0, "forward_difference"),
            "fd2": fixed(2, "forward_difference"),
        },
        rounds,
    )
    it_exact = (per_iter["ex2"][0] - per_iter["ex0"][0]) / 2
    it_fd = (per_iter["fd2"][0] - per_iter["fd0"][0]) / 2

    # (d) optimistix and scipy on the public residual of the same re-plan, same start.
    options = ov.MPCOptions()
    inputs = ReplanInputs(
        state=s1,
        goal=goal,
        features=features,
        camera=cam,
        horizon=jnp.asarray(horizon),
        weights=weights,
        vehicle=vehicle,
        previous=plan,
        age=jnp.asarray(off),
    )
    disc = jax.jit(lambda i: discretize(mpc_problem(i), options.planner_config(vehicle, True)))(
        inputs
    )
    y0 = disc.s_init.reshape(-1)
    target = float(ra.info.cost)
    # the same start: the public cost at y0 is the re-planner's initial cost (which its
    # float32 image sums, MPCOptions.warm_image_precision, give to ~1e-7 relative)
    assert abs(float(ls_cost(y0, disc)) - float(ra.info.initial_cost)) <= 1e-6 * target
    optx_row, scipy_row = _optimistix(disc, y0, target, rounds), _scipy(disc, y0, target)

    tb, rb = timed(
        lambda: ov.optimize_trajectory(start, goal, pts, pix, cam, t_f, max_iterations=100),
        max(3, args.repeats // 4),
    )
    speeds = jnp.array([4.0, 3.8, 3.6, 3.4, 3.2, 3.0, 2.8])
    batch = lambda: ov.optimize_trajectory(start, goal, pts, pix, cam, speeds)  # noqa: E731
    jax.block_until_ready(batch())
    te = timed_interleaved(
        {
            "batch": batch,
            "seq": lambda: [ov.optimize_trajectory(start, goal, pts, pix, cam, s) for s in speeds],
        },
        3,
    )

    print(
        f"\nwarm re-plan: cost {float(ra.info.initial_cost):.3f} -> {target:.3f} in "
        f"{int(ra.info.num_iterations)} iterations (converged mode)"
    )
    print(f"(a) prepared re-planner, converged mode:   {ta * 1e3:7.2f} ms median  (target <= 1.0)")
    print(f"    the same, full plans:                   {t_full * 1e3:7.2f} ms")
    print(
        f"    one-shot optimize_trajectory, same:     {t_one * 1e3:7.2f} ms  -> prepared "
        f"{t_one / ta:.2f}x faster"
    )
    print(f"(b) prepared, k = 1 real-time iteration:   {tk1 * 1e3:7.2f} ms  (target <= 0.6)")
    print(f"    prepared, k = 2:                        {tk2 * 1e3:7.2f} ms")
    print(f"    prepared, k = 0 (fixed cost only):      {tk0 * 1e3:7.2f} ms")
    print(
        f"(c) per iteration, fixed cost excluded: exact {it_exact * 1e3:.2f} ms, "
        f"forward differences {it_fd * 1e3:.2f} ms -> {it_fd / it_exact:.1f}x (target >= 20x)"
    )
    print(
        f"(g) bounds: k = 1 does what k = 0 does and one iteration: >= {tk0 * 1e3:.2f} ms "
        f"(target 0.6); converged (2 iterations) does what k = 2 does and one cost "
        f"evaluation: >= {tk2 * 1e3:.2f} ms (target 1.0); one iteration "
        f"(t(k = 2) - t(k = 0)) / 2 = {it_k * 1e3:.2f} ms"
    )
    print(f"(d) optimistix LM to cost <= {target:.3f}: {optx_row}")
    print(f"    -> vs (a): {optx_row.time / ta:.0f}x (target >= 100x)")
    print(
        f"    scipy least_squares (trf, 2-point): {scipy_row}  -> vs (a): "
        f"{scipy_row.time / ta:.0f}x"
    )
    print(
        f"(e) cold solve to convergence: {tb * 1e3:.1f} ms ({int(rb.info.num_iterations)} "
        "iterations)"
    )
    print(
        f"(f) 7 speeds batched: {te['batch'][0] * 1e3:.1f} ms; sequential: "
        f"{te['seq'][0] * 1e3:.1f} ms -> {te['seq'][0] / te['batch'][0]:.2f}x"
    )


@dataclasses.dataclass
class _Row:
    time: float
    steps: int
    cost: float

    def __str__(self):
        return f"{self.time * 1e3:.1f} ms, {self.steps} steps, cost {self.cost:.3f}"


def _optimistix(disc, y0, target, rounds) -> _Row:
    """The fewest ``max_steps`` of optimistix.LevenbergMarquardt that reach ``target``
    (a doubling search), timed."""
    import optimistix as optx

    solver = optx.LevenbergMarquardt(rtol=1e-12, atol=1e-12)
    for steps in (1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024):
        fn = jax.jit(
            lambda y, a, steps=steps: (
                optx.least_squares(residual, solver, y, a, max_steps=steps, throw=False).value
            )
        )
        y = jax.block_until_ready(fn(y0, disc))
        cost = float(ls_cost(y, disc))
        if cost <= target * (1 + 1e-9):
            break
    t, _ = timed_interleaved({"optx": lambda: fn(y0, disc)}, max(3, rounds // 2))["optx"]
    return _Row(t, steps, cost)


def _scipy(disc, y0, target) -> _Row:
    from scipy.optimize import least_squares

    h = jax.jit(residual)
    h(y0, disc)
    t0 = time.perf_counter()
    out = least_squares(
        lambda y: np.asarray(h(y, disc)), np.asarray(y0), method="trf", ftol=1e-3, max_nfev=2000
    )
    return _Row(time.perf_counter() - t0, int(out.nfev), float(out.cost))


if __name__ == "__main__":
    with report("solver_latency"):
        main()
