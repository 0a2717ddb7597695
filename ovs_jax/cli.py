"""The ``ovs`` command line: plan, render, tune and run the paper's speed sweep.

An edge module: argument parsing and printing only; the work is done by the
library (``ovs_jax``). Every command turns on float64 first (the numerics are
validated in it).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.metadata
import math
import sys
from pathlib import Path

import cv2
import jax
import numpy as np

from .experiments.figures import format_table
from .experiments.problems import facade_problem
from .experiments.recording import SweepRecorder
from .experiments.sweep import PAPER_FINAL_TIMES, TRACK_FINAL_TIMES, SweepConfig, run_sweep
from .geometry.camera import Camera
from .geometry.rotations import rotation_from_rpy
from .planning.optimize import optimize_trajectory
from .planning.research import tune_weights
from .planning.solver import SolverStatus
from .runtime import limit_cpu_cores
from .simulation.types import MPCOptions
from .world.render import render, scene_arrays
from .world.scene import load_scene

__all__ = ["build_parser", "main"]


def _demo(args: argparse.Namespace) -> int:
    problem = facade_problem(args.features, args.seed, t_f=args.tf)
    start, goal = problem.start, problem.goal
    m = args.features
    print(
        f"start {np.asarray(start.position)} -> goal {np.asarray(goal.position)}, "
        f"t_f = {args.tf} s, {m} facade features (synthetic, no images)"
    )
    ovs_weights = problem.weights
    for name, weights in (
        ("OVS", ovs_weights),
        ("PBVS", dataclasses.replace(ovs_weights, image=0.0)),
    ):
        traj = optimize_trajectory(*problem.arguments(), weights=weights)
        info = traj.info
        status = SolverStatus(int(info.status)).name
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


def _render(args: argparse.Namespace) -> int:
    scene = load_scene(args.scene)
    camera = Camera.default().replace(pitch=math.radians(args.camera_pitch))
    rot = rotation_from_rpy(
        math.radians(args.roll), math.radians(args.pitch), math.radians(args.yaw)
    )
    view = render(scene_arrays(scene), camera, np.asarray(args.position, float), rot)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), np.asarray(view.bgr)):
        print(f"ovs: error: cannot write {out}", file=sys.stderr)
        return 1
    depth = np.asarray(view.depth)
    finite = np.isfinite(depth)
    far = float(depth[finite].max()) if finite.any() else 1.0
    scaled = np.where(finite, 255.0 * (1.0 - np.clip(depth / far, 0, 1)), 0).astype(np.uint8)
    depth_png = out.with_name(out.stem + "_depth" + out.suffix)
    cv2.imwrite(str(depth_png), cv2.applyColorMap(scaled, cv2.COLORMAP_VIRIDIS))
    np.save(out.with_name(out.stem + "_depth.npy"), depth)
    print(
        f"wrote {out}, {depth_png} (viridis: near = bright, sky = darkest) and "
        f"{out.with_name(out.stem + '_depth.npy')} (metres, inf = sky); "
        f"depth {float(depth[finite].min()):.2f}–{far:.2f} m"
    )
    return 0


def _tune(args: argparse.Namespace) -> int:
    problem = facade_problem(args.features, args.seed)
    m = args.features
    print(
        f"tuning H{' and R_T' if args.thrust_weight else ''} on t_f = {args.tf} s, "
        f"{m} synthetic facade features, RMS thrust budget {args.budget} N, "
        f"{args.steps} optax adam steps (lr {args.lr})"
    )
    res = tune_weights(
        *problem.arguments()[:5],
        np.asarray(args.tf, float),
        thrust_budget=args.budget,
        steps=args.steps,
        learning_rate=args.lr,
        tune_thrust_weight=args.thrust_weight,
        num_control_points=args.control_points,
        num_segments=args.segments,
    )
    print("step  objective  max err[px]  worst RMS T[N]        H       R_T")
    for i, h in enumerate(res.history):
        print(
            f"{i:4d} {h['objective']:10.2f} {h['max_pixel_error']:12.1f} "
            f"{h['rms_thrust']:14.3f} {h['image']:9.5f} {h['thrust']:9.4f}"
        )
    print(
        f"before: H = {float(res.initial_weights.image):.5f}, "
        f"R_T = {float(np.asarray(res.initial_weights.control)[3]):.4f}"
    )
    print(
        f"after:  H = {float(res.weights.image):.5f}, "
        f"R_T = {float(np.asarray(res.weights.control)[3]):.4f}"
    )
    return 0


def _sweep(args: argparse.Namespace) -> int:
    if args.cores < 0:
        print("ovs: error: --cores must be >= 0", file=sys.stderr)
        return 2
    if args.cores > 0:
        try:
            limit_cpu_cores(args.cores)
        except (ValueError, OSError) as exc:
            print(f"ovs: error: --cores: {exc}", file=sys.stderr)
            return 2
    if args.devices != "1":
        devices = "all" if args.devices == "all" else int(args.devices)
    else:
        devices = 1
    tfs = args.tf or (TRACK_FINAL_TIMES if args.mode == "track" else PAPER_FINAL_TIMES)
    try:
        config = SweepConfig(
            fidelity=args.fidelity,
            mode=args.mode,
            final_times=tuple(tfs),
            methods=tuple(args.methods),
            seeds=args.seeds,
            scene=args.scene,
            detector=args.detector,
            max_features=None if args.max_features == 0 else args.max_features,
            options=MPCOptions(force_noise_std=args.noise),
            devices=devices,
            batch_size=args.batch_size,
        )
    except ValueError as e:
        print(f"ovs: error: {e}", file=sys.stderr)
        return 2
    recorder = None
    if args.rerun:
        recorder = SweepRecorder(args.rerun)
    rows = run_sweep(
        config, args.out, resume=args.resume, progress=not args.no_progress, recorder=recorder
    )
    if recorder is not None:
        recorder.close()
    print(format_table(rows, config.mode))
    print(f"wrote {args.out}/results.json, table.md, image_error.png, trajectories.png")
    if args.rerun:
        print(f"wrote {args.rerun} (open it with: rerun {args.rerun})")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``ovs``."""
    parser = argparse.ArgumentParser(
        prog="ovs",
        description="Optimal visual servoing (Sheckells et al., IROS 2016) in JAX: plan, "
        "render, tune and run the paper's speed sweep.",
    )
    parser.add_argument(
        "--version", action="version", version=f"ovs {importlib.metadata.version('ovs_jax')}"
    )
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="plan OVS and PBVS trajectories to a goal and print them")
    demo.add_argument("--tf", type=float, default=3.0, help="final time [s] (default 3.0)")
    demo.add_argument("--features", type=int, default=100, help="number of features")
    demo.add_argument("--rows", type=int, default=9, help="rows of the printed table")
    demo.add_argument("--seed", type=int, default=0)
    demo.set_defaults(func=_demo)
    ren = sub.add_parser("render", help="render the camera view of a pose in the scene")
    ren.add_argument(
        "--position",
        type=float,
        nargs=3,
        default=[8.0, 2.0, 2.0],
        metavar=("X", "Y", "Z"),
        help="body position [m] (default: the goal)",
    )
    ren.add_argument("--yaw", type=float, default=0.0, help="yaw [deg]")
    ren.add_argument("--roll", type=float, default=0.0, help="roll [deg]")
    ren.add_argument("--pitch", type=float, default=0.0, help="body pitch [deg]")
    ren.add_argument(
        "--camera-pitch",
        type=float,
        default=0.0,
        help="camera mount pitch [deg] (0 front, 90 down)",
    )
    ren.add_argument("--scene", default=None, help="scene JSON file (default: the packaged one)")
    ren.add_argument("--out", default="view.png", help="output PNG (depth written beside it)")
    ren.set_defaults(func=_render)
    tune = sub.add_parser("tune", help="tune the OVS weights with optax (implicit gradients)")
    tune.add_argument(
        "--tf", type=float, nargs="+", default=[3.6, 3.2, 2.8], help="final times of the batch [s]"
    )
    tune.add_argument("--budget", type=float, default=6.5, help="RMS thrust budget [N]")
    tune.add_argument("--steps", type=int, default=5)
    tune.add_argument("--lr", type=float, default=0.3, help="adam learning rate (log-weights)")
    tune.add_argument("--thrust-weight", action="store_true", help="also tune R_T")
    tune.add_argument("--features", type=int, default=50)
    tune.add_argument("--control-points", type=int, default=20)
    tune.add_argument("--segments", type=int, default=64)
    tune.add_argument("--seed", type=int, default=0)
    tune.set_defaults(func=_tune)
    sw = sub.add_parser(
        "sweep",
        help="closed-loop OVS vs PBVS over speeds (paper Tables I–II; III with --mode track)",
    )
    sw.add_argument("--fidelity", choices=("rendered", "ideal"), default="rendered")
    sw.add_argument(
        "--mode", choices=("mpc", "track"), default="mpc", help="mpc: §III; track: plan once, §IV"
    )
    sw.add_argument(
        "--tf",
        type=float,
        nargs="+",
        default=None,
        help="final times [s] (default: 4.0 3.8 3.6 3.4 3.2 3.0 2.8; track: 6.0 5.0 4.0 3.5)",
    )
    sw.add_argument("--methods", nargs="+", choices=("ovs", "pbvs"), default=["ovs", "pbvs"])
    sw.add_argument("--seeds", type=int, default=1, help="force-noise seeds per cell")
    sw.add_argument("--out", default="sweep", help="output folder (default ./sweep)")
    sw.add_argument("--resume", action="store_true", help="continue the sweep in --out")
    sw.add_argument("--noise", type=float, default=1.0, help="force noise σ [N] (default 1)")
    sw.add_argument("--detector", choices=("sift", "orb"), default="sift")
    sw.add_argument(
        "--max-features", type=int, default=1000, help="keypoints per image (0: unlimited)"
    )
    sw.add_argument("--devices", default="1", help="ideal fidelity: 1, N or 'all' JAX devices")
    sw.add_argument(
        "--batch-size", type=int, default=None, help="ideal fidelity: trials per jitted call"
    )
    sw.add_argument("--scene", default=None, help="scene JSON file (default: the packaged one)")
    sw.add_argument("--rerun", default=None, metavar="FILE.rrd", help="write a Rerun recording")
    sw.add_argument("--no-progress", action="store_true", help="no progress bar")
    sw.add_argument(
        "--cores",
        type=int,
        default=0,
        help="pin the process to this many CPU cores (0: all; 1 is faster for the "
        "rendered loop's small per-frame programs on 2-core machines)",
    )
    sw.set_defaults(func=_sweep)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``ovs`` console script."""
    jax.config.update("jax_enable_x64", True)
    args = build_parser().parse_args(argv)
    tf = getattr(args, "tf", None)
    tfs = tf if isinstance(tf, list) else [1.0 if tf is None else tf]
    if min(tfs) <= 0:
        print("ovs: error: --tf must be > 0", file=sys.stderr)
        return 2
    if getattr(args, "seeds", 1) < 1:
        print("ovs: error: --seeds must be >= 1", file=sys.stderr)
        return 2
    if getattr(args, "features", 1) < 1:
        print("ovs: error: --features must be >= 1", file=sys.stderr)
        return 2
    return int(args.func(args))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
