"""python-control's kinematic-car lane change, through ovs_jax and through
``control.flatsys.point_to_point``, in one run (``ovs_jax.experiments.parity``).

Both solve the same problem: L = 3 m, x0 = (0, -2, 0), u0 = (10, 0), xf = (100, 2, 0),
uf = (10, 0), Tf = 10 s, the input cost ``∫ (u - u_f)ᵀ diag(0.1, 1) (u - u_f) dt``,
p, ṗ, p̈ fixed at both ends, a 20-point Bézier basis and 65 time points. Printed:
the largest boundary-condition error of each solution, the cost of each on one
yardstick (the trapezoid integral of the input cost on 2001 points), and the median
solve time after compilation, the two solvers called in turn (interleaved, round by
round) so that they see the same machine phases, with their ratio.

Then (b): a warm MPC re-plan of the car with the image term (M = 100 facade points,
the default ``MPCOptions``: 2 real-time iterations), 0.1 s into its first plan, next
to the same re-plan of the quadrotor, both through prepared re-planners
(``ovs_jax.simulation.Replanner``), timed interleaved.

Run:  python benchmarks/flatsys_parity.py [--rounds 3] [--cores 1]
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax
from report import report

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

import ovs_jax as ov  # noqa: E402
from ovs_jax.experiments import parity  # noqa: E402
from ovs_jax.runtime import pin_for_benchmark  # noqa: E402


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3, help="timed solves of each")
    parser.add_argument("--cores", type=int, default=1, help="pin to this many cores (0: all)")
    args = parser.parse_args()
    print(pin_for_benchmark(args.cores))
    import control

    problem = parity.LANE_CHANGE
    print(
        f"JAX {jax.__version__}, python-control {control.__version__}; "
        f"n_k = {problem.num_control_points}, {problem.num_segments + 1} time points"
    )
    t0 = time.perf_counter()
    ours = jax.block_until_ready(parity.solve_with_ovs_jax(problem))
    print(f"ovs_jax compile + first solve: {time.perf_counter() - t0:.1f} s")
    solvers = {
        "ovs_jax": lambda: jax.block_until_ready(parity.solve_with_ovs_jax(problem)),
        "python-control": lambda: parity.solve_with_python_control(problem),
    }
    times = {name: [] for name in solvers}
    out = {}
    for _ in range(args.rounds):
        for name, solve in solvers.items():
            t0 = time.perf_counter()
            out[name] = solve()
            times[name].append(time.perf_counter() - t0)
    ours, theirs = out["ovs_jax"], out["python-control"]

    grid = np.linspace(0.0, problem.t_f, 2001)
    u_ours, flat = parity.ovs_jax_inputs(ours, grid)
    u_theirs = theirs.eval(grid)[1].T
    z0, z1 = (np.asarray(z) for z in (theirs.eval([0.0])[0], theirs.eval([problem.t_f])[0]))
    # python-control's boundary check: its states and inputs at the ends.
    bc_theirs = max(
        np.abs(z0[:, 0] - np.asarray(problem.x0)).max(),
        np.abs(z1[:, 0] - np.asarray(problem.xf)).max(),
        np.abs(u_theirs[0] - np.asarray(problem.u0)).max(),
        np.abs(u_theirs[-1] - np.asarray(problem.uf)).max(),
    )
    cost_ours = parity.input_cost(u_ours, grid, problem)
    cost_theirs = parity.input_cost(u_theirs, grid, problem)
    t_ours, t_theirs = (statistics.median(times[k]) for k in ("ovs_jax", "python-control"))

    print(
        f"status: ovs_jax {ov.SolverStatus(int(ours.info.status)).name}, "
        f"{int(ours.info.num_iterations)} iterations; python-control success={theirs.success}"
    )
    print("| figure | ovs_jax | python-control | ratio |")
    print("|---|---|---|---|")
    print(
        f"| boundary conditions, largest error (p, ṗ, p̈ / x, u) | "
        f"{parity.boundary_errors(flat[0], flat[-1], problem):.1e} | {bc_theirs:.1e} | |"
    )
    print(
        f"| input cost ∫(u-u_f)ᵀR(u-u_f)dt (2001-point trapezoid) | {cost_ours:.6g} | "
        f"{cost_theirs:.6g} | {cost_ours / cost_theirs:.4f} |"
    )
    print(
        f"| solve time after compilation, median of {args.rounds} (interleaved) | "
        f"{t_ours * 1e3:.2f} ms | {t_theirs * 1e3:.0f} ms | {t_theirs / t_ours:.0f}x faster |"
    )
    rt = replan_times(max(30, 10 * args.rounds))
    print(
        f"\n(b) warm re-plan with the image term, M = 100, 2 real-time iterations, "
        f"median: car {rt['car'] * 1e3:.2f} ms, quadrotor {rt['quadrotor'] * 1e3:.2f} ms "
        f"(car / quadrotor {rt['car'] / rt['quadrotor']:.2f})"
    )


def replan_times(rounds: int):
    """(b): median warm re-plan times [s] of the car and the quadrotor, interleaved."""
    from ovs_jax.experiments.problems import facade_features
    from ovs_jax.simulation import Replanner

    cam = ov.Camera.default()
    out = {}
    for name, scenario in (("car", ov.Scenario.car()), ("quadrotor", ov.Scenario.default())):
        vehicle = scenario.vehicle
        pts, _ = facade_features(100)
        pts = pts.copy()
        pts[:, 2] -= 2.0 - float(scenario.goal.position[2])  # facade at the camera height
        pix = np.asarray(
            ov.geometry.camera.project_points(cam, pts, scenario.goal.position, np.eye(3)).pixels
        )
        planner = Replanner(vehicle, cam, vehicle.default_weights(), ov.MPCOptions())
        features = planner.features(pts, pix)
        first = planner.plan(scenario.start, scenario.goal, features, 4.0)
        st = jax.tree_util.tree_map(lambda a: a[0], first.at(0.1)[0])
        st = st.replace(velocity=st.velocity + np.array([0.02, -0.02, 0.0]))

        def call(planner=planner, st=st, goal=scenario.goal, features=features, first=first):
            return jax.block_until_ready(planner.replan(st, goal, features, 3.9, first, 0.1))

        call()  # compile
        out[name] = call
    times = {k: [] for k in out}
    for _ in range(rounds):
        for k, call in out.items():
            t0 = time.perf_counter()
            call()
            times[k].append(time.perf_counter() - t0)
    return {k: statistics.median(v) for k, v in times.items()}


if __name__ == "__main__":
    with report("flatsys_parity"):
        main()
