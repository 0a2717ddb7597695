"""The ``ovs`` command line (an edge module: argument parsing and printing only)."""

from __future__ import annotations

import argparse
import sys


def _demo(args: argparse.Namespace) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    import ovs_jax as ov

    rng = np.random.default_rng(args.seed)
    camera = ov.Camera.default()
    start = ov.State.at_rest([0.0, 0.0, 2.0])
    goal = ov.HoverGoal(np.array([8.0, 2.0, 2.0]), 0.0)
    m = args.features
    # Synthetic landmarks on a facade 10 m beyond the goal, seen from the goal camera.
    points = np.stack([np.full(m, 18.0), rng.uniform(-2, 6, m), rng.uniform(0.2, 5, m)], 1)
    pixels = ov.project_points(camera, points, goal.position, ov.yaw_rotation(0.0)).pixels
    print(
        f"start {np.asarray(start.position)} -> goal {np.asarray(goal.position)}, "
        f"t_f = {args.tf} s, {m} facade features (synthetic, no images)"
    )
    for name, weights in (("OVS", ov.Weights()), ("PBVS", ov.Weights.pbvs())):
        traj = ov.optimize_trajectory(start, goal, points, pixels, camera, args.tf, weights=weights)
        info = traj.info
        status = ov.SolverStatus(int(info.status)).name
        print(
            f"\n{name}: {status} after {int(info.num_iterations)} iterations, "
            f"cost {float(info.initial_cost):.2f} -> {float(info.cost):.2f}"
        )
        print(
            f"  image error mean {float(traj.image_error.mean()):.1f} px, max "
            f"{float(traj.image_error.max()):.1f} px; RMS thrust "
            f"{float(np.sqrt(np.mean(np.square(traj.thrust)))):.2f} N; RMS |torque| "
            f"{float(np.sqrt(np.mean(np.sum(np.square(traj.torque), -1)))):.4f} N·m"
        )
        print("     t[s]    x[m]    y[m]    z[m]  |v|[m/s]  pitch[°]   T[N]   |τ|[N·m]  err[px]")
        idx = np.linspace(0, traj.times.shape[0] - 1, args.rows).round().astype(int)
        for k in idx:
            r = np.asarray(traj.rotation[k])
            pitch = np.degrees(np.arcsin(np.clip(-r[2, 0], -1, 1)))
            p = np.asarray(traj.position[k])
            print(
                f"  {float(traj.times[k]):7.3f} {p[0]:7.3f} {p[1]:7.3f} {p[2]:7.3f} "
                f"{float(np.linalg.norm(traj.velocity[k])):8.3f} {pitch:9.2f} "
                f"{float(traj.thrust[k]):6.3f} {float(np.linalg.norm(traj.torque[k])):10.5f} "
                f"{float(traj.image_error[k]):8.1f}"
            )
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``ovs``."""
    parser = argparse.ArgumentParser(prog="ovs", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="plan OVS and PBVS trajectories to a goal and print them")
    demo.add_argument("--tf", type=float, default=3.0, help="final time [s] (default 3.0)")
    demo.add_argument("--features", type=int, default=100, help="number of features")
    demo.add_argument("--rows", type=int, default=9, help="rows of the printed table")
    demo.add_argument("--seed", type=int, default=0)
    demo.set_defaults(func=_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``ovs`` console script."""
    args = build_parser().parse_args(argv)
    if getattr(args, "tf", 1.0) <= 0:
        print("ovs: error: --tf must be > 0", file=sys.stderr)
        return 2
    if getattr(args, "features", 1) < 1:
        print("ovs: error: --features must be >= 1", file=sys.stderr)
        return 2
    return int(args.func(args))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
