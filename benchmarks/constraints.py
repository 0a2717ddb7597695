"""Hard constraints: what they cost and how they compare, CPU, in one run.

(a) The warm MPC re-plan at paper size (n_k = 20, N = 64, M = 100 facade features;
    the previous plan shifted by 0.1 s, the state perturbed as by force noise) through
    prepared re-planners (``ovs_jax.simulation.Replanner``), without constraints and
    with the ground (``MinAltitude(0.5)``), the ground and the quadrotor's control
    bounds (thrust 1.2–15 N, tilt ≤ 60°), and those and the field of view, each
    warm-started from a plan of its own kind (the constrained one with its
    multipliers): k = 2 real-time iterations (one augmented-Lagrangian update) and
    converged re-plans; at t_f = 4 s with every feature kept in view
    (``FieldOfView()``), at t_f = 3 s with 50 of the 100 (no 3 s plan keeps them all).
    Timed interleaved, call by call; medians and ratios.
(b) The facade plans' lowest points (2,001 times) at H ∈ {0.01, 0.03, 0.1}, t_f = 4 s,
    without and with ``MinAltitude(0.5)``.
(c) python-control's kinematic-car lane change with one circular obstacle between
    the lanes (``ovs_jax.experiments.parity``): this planner with a ``Cylinder``
    constraint against ``control.flatsys.point_to_point(...,
    trajectory_constraints=[...])`` on the same Bézier basis and time points: median
    solve time (interleaved, with the unconstrained lane change and a second obstacle),
    the input cost of each on one yardstick (trapezoid on 40,001 points) and the worst
    obstacle violation on that grid.

By default the process is pinned to one core (``--cores 1``).

(d) The facade plans with ``FieldOfView(5.0)`` (20 and 100 features) with one and with
    four rows per sample (``binding``).

Run:  python benchmarks/constraints.py [--rounds 20] [--pc-rounds 3] [--cores 1] [--parts abcd]
"""

from __future__ import annotations

import argparse
import functools
import math
import statistics
import time

import jax
from report import report

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

import ovs_jax as ov  # noqa: E402
from ovs_jax.experiments import parity  # noqa: E402
from ovs_jax.experiments.problems import facade_problem  # noqa: E402
from ovs_jax.planning import ControlBounds, FieldOfView, MinAltitude  # noqa: E402
from ovs_jax.runtime import pin_for_benchmark  # noqa: E402
from ovs_jax.simulation import Replanner  # noqa: E402

GROUND = MinAltitude(0.5)
BOUNDS = ControlBounds(thrust=(1.2, 15.0), tilt=math.pi / 3)
FOV_ALL = FieldOfView(0.0)  # feasible at t_f = 4 s (at 3 s no plan keeps every feature)
FOV_K = FieldOfView(0.0, min_features=50)
OFFSET = 0.1  # [s] flown on the previous plan


def interleaved(fns: dict, rounds: int) -> dict:
    """Median seconds per call of each function, called in turn, round by round."""
    for f in fns.values():
        jax.block_until_ready(f())
    times = {k: [] for k in fns}
    for _ in range(rounds):
        for k, f in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(f())
            times[k].append(time.perf_counter() - t0)
    return {k: statistics.median(v) for k, v in times.items()}


def replan_rows(rounds: int) -> None:
    fns, colds = {}, {}
    for t_f, fov in ((4.0, FOV_ALL), (3.0, FOV_K)):
        problem = facade_problem(100, t_f=t_f)
        start, goal, pts, pix, cam, _ = problem.arguments()
        vehicle = ov.vehicles.default_vehicle()
        weights = ov.Weights()
        features = ov.planning.Features(pts, pix, np.ones(len(pts)))
        horizon = t_f - OFFSET
        sets = (
            ("none", ()),
            ("ground", (GROUND,)),
            ("ground + control bounds", (GROUND, BOUNDS)),
            (f"ground + {fov_label(fov)} + control bounds", (GROUND, fov, BOUNDS)),
        )
        for name, cons in sets:
            first = ov.optimize_trajectory(*problem.arguments(), constraints=cons)
            colds[(t_f, name)] = first
            st, _ = first.at(OFFSET)
            s1 = jax.tree_util.tree_map(lambda a: a[0], st)
            s1 = s1.replace(velocity=s1.velocity + np.array([0.05, -0.05, 0.03]))
            for mode, rti in (("k = 2 real-time", 2), ("converged", None)):
                options = ov.MPCOptions(realtime_iterations=rti, constraints=cons)
                planner = Replanner(vehicle, cam, weights, options, lean=True)

                def call(planner=planner, s1=s1, first=first, goal=goal, f=features, h=horizon):
                    return planner.replan(s1, goal, f, h, first, OFFSET)

                fns[(t_f, name, mode)] = call
    floor = fov_floor_calls(colds[(4.0, f"ground + {fov_label(FOV_ALL)} + control bounds")])
    fns.update(floor)
    for (t_f, name), first in colds.items():
        if name != "none":
            print(
                f"t_f = {t_f} s, {name}: cold plan status {int(first.info.status)}, worst "
                f"violation {float(first.info.max_violation):.2e}"
            )
    t0 = time.perf_counter()
    res = interleaved(fns, rounds)
    print(f"(compile + {rounds} rounds: {time.perf_counter() - t0:.0f} s)")
    print("| t_f | warm re-plan | constraints | time | ratio to unconstrained |")
    print("|---|---|---|---|---|")
    for t_f, name, mode in fns:
        if mode == "floor":
            continue
        b, a = res[(t_f, name, mode)], res[(t_f, "none", mode)]
        print(f"| {t_f} s | {mode} | {name} | {b * 1e3:.2f} ms | {b / a:.2f}× |")
    print_fov_floor(res)


FLOOR_REPEATS = 5  # slack passes per call of the floor's longer program


def fov_floor_calls(plan) -> dict:
    """The field of view's irreducible work in a k = 2 re-plan, timed with the
    re-plans: one pass of the M slacks (:meth:`FieldOfView.slacks`) over the N + 1
    samples and over the dense check's 10 N times of a plan, each as the marginal
    cost of a pass inside one program (a jitted loop of 1 and of ``FLOOR_REPEATS``
    dependent passes, so that the call's own fixed cost cancels)."""
    problem = facade_problem(100, t_f=4.0)
    _, _, pts, _, cam, _ = problem.arguments()
    vehicle = ov.vehicles.default_vehicle()
    pts, mask = np.asarray(pts), np.ones(len(pts))
    n = ov.MPCOptions().num_segments

    def slacks(flats):
        def one(flat):
            state, u = vehicle.flat_to_state_and_controls(flat)
            sample = ov.planning.ConstraintSample(flat, state, u, vehicle, cam, pts, mask)
            return FOV_ALL.slacks(sample)

        return jax.vmap(one)(flats)

    def passes(flats, repeats):
        def body(_, acc):  # each pass depends on the last: none is shared or dropped
            return acc + jax.numpy.min(slacks(flats + 1e-12 * acc))

        return jax.lax.fori_loop(0, repeats, body, jax.numpy.zeros((), flats.dtype))

    out = {}
    for label, count in (("samples", n + 1), ("dense", 10 * n)):
        flats = jax.numpy.asarray(plan.flat_outputs(np.linspace(0.0, 4.0, count)))
        for repeats in (1, FLOOR_REPEATS):
            fn = jax.jit(functools.partial(passes, repeats=repeats))
            out[(4.0, f"{label} x{repeats}", "floor")] = lambda f=flats, fn=fn: fn(f)
    return out


def print_fov_floor(res) -> None:
    """The floor of the field of view's ratio: the unconstrained re-plan, what the
    ground and the control bounds add, and the slack passes a k = 2 re-plan cannot do
    without (two linearizations and the trial point's cost, each one pass over the
    M features at the samples, and the dense check's pass at 10 N times)."""
    none = res[(4.0, "none", "k = 2 real-time")]
    gb = res[(4.0, "ground + control bounds", "k = 2 real-time")]

    def per_pass(label):
        many, one = (res[(4.0, f"{label} x{r}", "floor")] for r in (FLOOR_REPEATS, 1))
        return (many - one) / (FLOOR_REPEATS - 1)

    at_samples, dense = per_pass("samples"), per_pass("dense")
    floor = gb + 3 * at_samples + dense
    print(
        f"field of view floor, t_f = 4 s: one pass of the 100 features' slacks at the 65 "
        f"samples {at_samples * 1e3:.3f} ms, at the 640 dense times {dense * 1e3:.3f} ms; "
        f"ground + bounds {gb * 1e3:.2f} ms + 3 passes at the samples + one dense = "
        f"{floor * 1e3:.2f} ms = {floor / none:.2f}× the unconstrained"
    )


def fov_label(fov) -> str:
    if fov.min_features is None:
        return "FOV (every feature)"
    return f"FOV ({fov.min_features} of the features)"


def floor_rows() -> None:
    problem = facade_problem(100, t_f=4.0)
    times = np.linspace(0.0, 4.0, 2001)
    print("| H | lowest z, unconstrained | lowest z, MinAltitude(0.5) | status | cost ratio |")
    print("|---|---|---|---|---|")
    for h in (0.01, 0.03, 0.1):
        out = []
        for cons in ((), (MinAltitude(0.5),)):
            traj = ov.optimize_trajectory(
                *problem.arguments(), weights=ov.Weights(image=h), constraints=cons
            )
            z = float(np.asarray(traj.at(times)[0].position[:, 2]).min())
            out.append((z, traj))
        (z0, t0_), (z1, t1) = out
        ratio = float(t1.info.cost) / float(t0_.info.cost)
        status = ov.planning.SolverStatus(int(t1.info.status)).name
        print(f"| {h} | {z0:.3f} m | {z1:.3f} m | {status} | {ratio:.3f} |")


def binding_rows() -> None:
    """Facade plans with ``FieldOfView(5.0)`` (t_f = 4 s, H = 0.01) for 20 and 100
    features with r = 1 and 4 rows per sample (``binding``): status, iterations,
    worst violation and cost against the unconstrained plan."""
    print("| features | binding | status | iterations | worst violation | cost ratio |")
    print("|---|---|---|---|---|---|")
    for m in (20, 100):
        problem = facade_problem(m, t_f=4.0)
        weights = ov.Weights(image=0.01)
        free = ov.optimize_trajectory(*problem.arguments(), weights=weights)
        for binding in (1, 4):
            fov = FieldOfView(5.0, binding=binding)
            traj = ov.optimize_trajectory(*problem.arguments(), weights=weights, constraints=(fov,))
            status = ov.planning.SolverStatus(int(traj.info.status)).name
            print(
                f"| {m} | {binding} | {status} | {int(traj.info.num_iterations)} | "
                f"{float(traj.info.max_violation):.1e} px | "
                f"{float(traj.info.cost) / float(free.info.cost):.4f} |"
            )


def lane_change_rows(rounds: int, pc_rounds: int) -> None:
    import control

    obstacle, other = parity.OBSTACLE, parity.Obstacle((40.0, 1.0), 2.5)
    times = np.linspace(0.0, parity.LANE_CHANGE.t_f, 40_001)
    ours = parity.solve_with_ovs_jax(obstacle=obstacle)
    second = parity.solve_with_ovs_jax(obstacle=other)
    u, flat = parity.ovs_jax_inputs(ours, times)
    t_ours = interleaved(
        {
            "free": lambda: parity.solve_with_ovs_jax(),
            "ours": lambda: parity.solve_with_ovs_jax(obstacle=obstacle),
            "other": lambda: parity.solve_with_ovs_jax(obstacle=other),
        },
        rounds,
    )
    theirs, t_theirs = None, []
    for _ in range(pc_rounds):
        t0 = time.perf_counter()
        theirs = parity.solve_with_python_control(obstacle=obstacle)
        t_theirs.append(time.perf_counter() - t0)
        jax.block_until_ready(parity.solve_with_ovs_jax(obstacle=obstacle))  # interleave
    x, uu = theirs.eval(times)
    a, b = t_ours["ours"], statistics.median(t_theirs)
    print(
        f"python-control {control.__version__}; obstacle at {obstacle.center}, radius "
        f"{obstacle.radius} m; {parity.LANE_CHANGE.num_segments + 1} time points; cold "
        "solves (the same zero start each call)"
    )
    print(
        "| planner | median time | ratio to unconstrained | input cost | "
        "worst violation (40,001 points) |"
    )
    print("|---|---|---|---|---|")
    print(f"| ovs_jax, no obstacle | {t_ours['free'] * 1e3:.1f} ms | 1.00× | – | – |")
    print(
        f"| ovs_jax (Cylinder, augmented Lagrangian) | {a * 1e3:.1f} ms | "
        f"{a / t_ours['free']:.2f}× | {parity.input_cost(u, times):.3e} | "
        f"{parity.obstacle_violation(flat[:, 0]):.2e} m |"
    )
    u2, flat2 = parity.ovs_jax_inputs(second, times)
    print(
        f"| ovs_jax, obstacle at {other.center}, radius {other.radius} m | "
        f"{t_ours['other'] * 1e3:.1f} ms | {t_ours['other'] / t_ours['free']:.2f}× | "
        f"{parity.input_cost(u2, times):.3e} | "
        f"{parity.obstacle_violation(flat2[:, 0], other):.2e} m |"
    )
    print(
        f"| python-control point_to_point (SLSQP) | {b:.2f} s | – | "
        f"{parity.input_cost(uu.T, times):.3e} | {parity.obstacle_violation(x[:2].T):.2e} m |"
    )
    print(
        f"speed-up: {b / a:.0f}×; ovs_jax status {int(ours.info.status)} and "
        f"{int(second.info.status)}"
    )


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=20, help="timed calls of each re-plan")
    parser.add_argument("--pc-rounds", type=int, default=3, help="python-control solves")
    parser.add_argument("--cores", type=int, default=1, help="pin to this many cores (0: all)")
    parser.add_argument(
        "--parts",
        default="abcd",
        help="parts to run: a (re-plans), b (facade lowest points), c (lane change), "
        "d (field of view rows per sample)",
    )
    args = parser.parse_args()
    print(pin_for_benchmark(args.cores))
    print(f"JAX {jax.__version__}, {jax.devices()}")
    if "a" in args.parts:
        print("\n(a) warm re-plans, paper size")
        replan_rows(args.rounds)
    if "b" in args.parts:
        print("\n(b) lowest point of the facade plans, t_f = 4 s")
        floor_rows()
    if "c" in args.parts:
        print("\n(c) lane change with an obstacle")
        lane_change_rows(args.rounds, args.pc_rounds)
    if "d" in args.parts:
        print("\n(d) field of view: rows per sample")
        binding_rows()


if __name__ == "__main__":
    with report("constraints"):
        main()
