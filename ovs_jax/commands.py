"""The work of the ``ovs`` commands (:mod:`ovs_jax.cli` parses their arguments).

An edge module: it calls the library and prints; every command runs in float64
(the numerics are validated in it). Each function takes the parsed
``argparse.Namespace`` and returns the exit status.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import cv2
import numpy as np

from .experiments.closed_loop import run_closed_loop_tuning
from .experiments.committed import CLEARANCE, HEADLINE, RESULT_SETS, page_with_tables
from .experiments.committed import command as committed_command
from .experiments.figures import (
    format_table,
    moving_table,
    readme_with_headline,
)
from .experiments.folders import check_writable_folder
from .experiments.plans import (
    TUNE_PLANNER_DEFAULTS,
    Plan,
    check_planner_tuning,
    plan,
    with_defaults,
)
from .experiments.problems import facade_problem
from .experiments.recording import SweepRecorder
from .experiments.results import TrialsRaised
from .experiments.studies import run_study_plan
from .experiments.sweep import (
    run_sweep,
    with_image_weight,
)
from .geometry.camera import Camera
from .geometry.rotations import rotation_from_rpy
from .planning.constraints import MinAltitude, violated_at
from .planning.optimize import optimize_trajectory
from .planning.research import tune_weights
from .planning.solver import SolverStatus
from .robot.bags import BagTopics, read_flight, replay_flight, write_flight
from .robot.cameras import RecordedCamera, write_frame_folder
from .robot.flights import rendered_flight, rendered_world, write_replay_recording
from .robot.mavlink import Offboard, fly_offboard
from .robot.sitl import SitlQuadrotor
from .runtime import enable_compilation_cache, limit_cpu_cores
from .simulation.options import MPCOptions
from .simulation.servo import Servo
from .simulation.types import Scenario
from .vehicles.quadrotor.weights import Weights
from .world.render import render, scene_arrays
from .world.scene import load_scene

__all__ = [
    "COMMANDS",
    "USER_ERRORS",
    "Plan",
    "TrialsRaised",
    "plan",
    "demo",
    "regenerate",
    "render_view",
    "study",
    "sweep",
    "tune",
]

USER_ERRORS = (ValueError, TypeError, OSError, cv2.error)
"""What a command may raise on bad input (SceneError is a ValueError): reported by
:func:`ovs_jax.cli.main` in one line, without a traceback unless ``--debug``."""


def demo(args: argparse.Namespace) -> int:
    """``ovs demo``: plan OVS and PBVS to the default goal on synthetic features and
    print both plans."""
    problem = facade_problem(args.features, args.seed, t_f=args.tf)
    start, goal = problem.start, problem.goal
    m = args.features
    print(
        f"start {np.asarray(start.position)} -> goal {np.asarray(goal.position)}, "
        f"t_f = {args.tf} s, {m} facade features (synthetic, no images)"
    )
    print("(the first solve compiles the planner: up to a minute)", file=sys.stderr, flush=True)
    ovs_weights = problem.weights
    for name, weights in (
        ("OVS", ovs_weights),
        ("PBVS", with_image_weight(ovs_weights, 0.0)),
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


def render_view(args: argparse.Namespace) -> int:
    """``ovs render``: the camera view and depth of a body pose in a scene, as files."""
    out = Path(args.out)
    if not cv2.haveImageWriter(str(out)):
        raise ValueError(f"--out {out}: OpenCV cannot write this image format (use .png)")
    scene = load_scene(args.scene, allow_paths=args.allow_path)
    camera = Camera.default().replace(pitch=math.radians(args.camera_pitch))
    rot = rotation_from_rpy(
        math.radians(args.roll), math.radians(args.pitch), math.radians(args.yaw)
    )
    view = render(scene_arrays(scene), camera, np.asarray(args.position, float), rot)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OSError(f"--out {out}: cannot create its folder: {exc.strerror}") from exc
    if not cv2.imwrite(str(out), np.asarray(view.bgr)):
        raise OSError(f"cannot write {out}")
    depth = np.asarray(view.depth)
    finite = np.isfinite(depth)
    far = float(depth[finite].max()) if finite.any() else 1.0
    scaled = np.where(finite, 255.0 * (1.0 - np.clip(depth / far, 0, 1)), 0).astype(np.uint8)
    depth_png = out.with_name(out.stem + "_depth" + out.suffix)
    cv2.imwrite(str(depth_png), cv2.applyColorMap(scaled, cv2.COLORMAP_VIRIDIS))
    depth_npy = out.with_name(out.stem + "_depth.npy")
    np.save(depth_npy, depth)
    seen = (
        f"depth {float(depth[finite].min()):.2f}–{far:.2f} m"
        if finite.any()
        else "nothing in view (every pixel is sky)"
    )
    print(
        f"wrote {out}, {depth_png} (viridis: near = bright, sky = darkest) and "
        f"{depth_npy} (metres, inf = sky); {seen}"
    )
    return 0


def tune(args: argparse.Namespace) -> int:
    """``ovs tune``: tune the OVS weights with optax through the implicit gradients;
    with ``--closed-loop``, tune OVS, PBVS and IBVS on closed-loop trials
    (:func:`tune_closed_loop`)."""
    if args.closed_loop:
        return tune_closed_loop(args)
    check_planner_tuning(args)
    v = with_defaults(args, TUNE_PLANNER_DEFAULTS)
    problem = facade_problem(v["features"], v["seed"])
    tf = args.tf or [3.6, 3.2, 2.8]
    print(
        f"tuning H{' and R_T' if args.thrust_weight else ''} on t_f = {tf} s, "
        f"{v['features']} synthetic facade features, RMS thrust budget {v['budget']} N, "
        f"{v['steps']} optax adam steps (lr {args.lr})"
    )
    print("(the first step compiles the solve and its gradient: minutes)", file=sys.stderr)
    res = tune_weights(
        *problem.arguments()[:5],
        np.asarray(tf, float),
        thrust_budget=v["budget"],
        steps=v["steps"],
        learning_rate=args.lr,
        tune_thrust_weight=args.thrust_weight,
        num_control_points=v["control_points"],
        num_segments=v["segments"],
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


def tune_closed_loop(args: argparse.Namespace) -> int:
    """``ovs tune --closed-loop``:
    :func:`~ovs_jax.experiments.closed_loop.run_closed_loop_tuning` (its output folder
    claimed before any work)."""
    p = plan(args)
    config = p.config
    check_writable_folder(p.out)  # before any work (the run claims it in full)
    print(
        f"closed-loop tuning of {', '.join(config.methods)}: {config.batch} training trials "
        f"(t_f {list(config.final_times)} s × seeds {list(config.seeds)}"
        + ("" if config.minibatch is None else f", minibatches of {config.minibatch}")
        + "), trial evaluations per method: "
        + ", ".join(f"{t} {config.budget_of(t)}" for t in config.tuners)
        + "; "
        + (
            f"held-out seeds 0..{config.held_out_seeds - 1}"
            if config.held_out_seeds
            else "no held-out sweep"
        )
    )
    print("(each method compiles its trial and its gradient first: minutes)", file=sys.stderr)
    run_closed_loop_tuning(config, p.out, resume=args.resume, overwrite=args.overwrite)
    print(f"wrote {Path(p.out) / 'parameters.json'}")
    if config.held_out_seeds:
        print((Path(p.out) / "table.md").read_text())
    return 0


def sweep(args: argparse.Namespace) -> int:
    """``ovs sweep``: the closed-loop speed sweep (:func:`ovs_jax.run_sweep`), the
    moving platform's with ``--scenario moving``; validated first (:func:`plan`)."""
    p = plan(args)
    config = p.config
    _pin_cores(args)
    enable_compilation_cache()  # workers and later runs load what this one compiles
    recorder = None
    if args.rerun:
        recorder = args.rerun if config.scenario == "moving" else SweepRecorder(args.rerun)
    try:
        rows = run_sweep(
            config,
            p.out,
            resume=args.resume,
            overwrite=args.overwrite,
            progress=not args.no_progress,
            recorder=recorder,
            execution=p.execution,
        )
    finally:
        if isinstance(recorder, SweepRecorder):
            recorder.close()
    if config.scenario == "moving":
        print(moving_table(rows, config))
        print(f"wrote {p.out}/results.json, table.md, paths.png")
    else:
        print(format_table(rows, config.mode))
        print(f"wrote {p.out}/results.json, table.md, image_error.png, trajectories.png")
    if args.rerun:
        print(f"wrote {args.rerun} (open it with: rerun {args.rerun})")
    return 0


def study(args: argparse.Namespace) -> int:
    """``ovs study NAME``: a Monte Carlo study (:func:`ovs_jax.experiments.run_study`),
    validated first (:func:`plan`)."""
    p = plan(args)
    _pin_cores(args)
    enable_compilation_cache()
    rows = run_study_plan(
        p.config,
        p.out,
        resume=args.resume,
        overwrite=args.overwrite,
        progress=not args.no_progress,
        execution=p.execution,
    )
    print(
        f"{len(rows)} trials; wrote {p.out}/results.json, table.md, success_rate.png, "
        "image_error.png"
        + (", pareto_thrust.png, pareto_torque.png" if args.name == "tradeoff" else "")
    )
    return 0


def _pin_cores(args) -> None:
    """``--cores N``: pin this process to N CPU cores."""
    if args.cores > 0:
        try:
            limit_cpu_cores(args.cores)
        except (ValueError, OSError) as exc:
            raise ValueError(f"--cores: {exc}") from exc


def regenerate(args: argparse.Namespace) -> int:
    """``ovs regenerate``: run the command of each committed result set
    (:data:`ovs_jax.experiments.committed.RESULT_SETS`) into its folder under
    ``--root`` (each parsed by ``args.parser``, the ``ovs`` parser), then rewrite the
    README's headline table from the sweep's results and every marked table of the
    docs pages (:func:`~ovs_jax.experiments.figures.page_with_tables`)."""
    names = list(args.sets) or list(RESULT_SETS)
    unknown = [n for n in names if n not in RESULT_SETS]
    if unknown:
        raise ValueError(f"unknown result sets {unknown}; the sets: {', '.join(RESULT_SETS)}")
    argvs = {name: committed_command(name, args.root) for name in names}
    for name, argv in argvs.items():
        print(f"{name}: ovs {' '.join(argv)}", flush=True)
    if args.list:
        return 0
    for name, argv in argvs.items():
        print(f"\n== {name} ==", flush=True)
        status = COMMANDS[argv[0]](args.parser.parse_args(argv))
        if status:
            return status
    readme = Path(args.readme)
    results = Path(args.root) / HEADLINE / "results.json"
    clearance = Path(args.root) / CLEARANCE / "results.json"
    if readme.exists() and results.exists():
        text = readme_with_headline(
            readme.read_text(encoding="utf-8"),
            results,
            clearance if clearance.exists() else None,
        )
        readme.write_text(text)
        print(f"rewrote the result tables of {readme} from {results} and {clearance}")
    for page in sorted(Path(args.root).glob("*.md")):
        text = page.read_text(encoding="utf-8")
        new = page_with_tables(text, args.root)
        if new != text:
            page.write_text(new, encoding="utf-8")
            print(f"rewrote the marked result tables of {page}")
    return 0


def _topics(args: argparse.Namespace) -> BagTopics:
    return BagTopics(
        image=args.image_topic,
        depth=args.depth_topic,
        camera_info=args.camera_info_topic,
        state=args.state_topic,
        goal_image=args.goal_topic,
    )


def _new_bag(path) -> Path:
    """A bag's output folder, checked before any work: new, in a writable folder."""
    out = Path(path)
    if out.exists():
        raise ValueError(f"{out} exists: a bag is written only into a new folder")
    check_writable_folder(out.parent if str(out.parent) else Path("."))
    return out


def _print_failsafe(events) -> None:
    """Each failsafe event, one line on stderr."""
    for e in events:
        print(
            f"ovs: failsafe at {e.t:.2f} s: {e.previous} -> {e.mode} ({e.reason})", file=sys.stderr
        )


def record(args: argparse.Namespace) -> int:
    """``ovs record``: a rendered trial of the default scenario as a ROS 2 bag
    (:func:`~ovs_jax.robot.flights.rendered_flight`, :func:`~ovs_jax.robot.bags.write_flight`)."""
    out = _new_bag(args.out)
    if args.folder and (args.storage != "sqlite3" or _topics(args) != BagTopics()):
        raise ValueError("--folder writes a frame folder: --storage and the topics do not apply")
    enable_compilation_cache()
    weights = Weights.pbvs() if args.method == "pbvs" else None
    flight, _ = rendered_flight(args.tf, weights=weights, seed=args.seed, max_frames=args.frames)
    if args.folder:
        write_frame_folder(out, flight.camera, flight.goal_image, flight.frames)
    else:
        write_flight(out, flight.camera, flight.frames, goal_image=flight.goal_image,
                     storage=args.storage, topics=_topics(args))  # fmt: skip
    kind = "frame folder" if args.folder else args.storage
    print(
        f"wrote {out} ({kind}): {len(flight.frames)} frames of {args.method} at t_f = {args.tf:g} s"
    )
    return 0


def replay(args: argparse.Namespace) -> int:
    """``ovs replay BAG``: the servo over a bag's frames, its goal poses, plans and
    setpoints written to a new bag (and a Rerun recording with ``--rerun``)."""
    out = _new_bag(args.out)
    enable_compilation_cache()
    flight = read_flight(args.bag, topics=_topics(args))
    for line in flight.dropped:
        print(f"ovs: dropped {line}", file=sys.stderr)
    if not flight.frames:
        raise ValueError(f"{args.bag}: no frame with an image, its depth and a state")
    frames, ticks, events = replay_flight(flight, t_f=args.tf, deadline=math.inf)
    _print_failsafe(events)
    write_flight(out, flight.camera, frames, goal_image=flight.goal_image, storage=args.storage,
                 events=events)  # fmt: skip
    if args.rerun:
        write_replay_recording(args.rerun, frames)
    for f, t in zip(frames, ticks, strict=True):
        if t.reason:
            print(f"ovs: kept the plan at {f.t:.2f} s: {t.reason}", file=sys.stderr)
    print(f"wrote {out}: {len(frames)} ticks, {sum(t.replanned for t in ticks)} re-plans flown")
    return 0


def sitl(args: argparse.Namespace) -> int:
    """``ovs sitl``: the simulated quadrotor as a MAVLink vehicle (:mod:`ovs_jax.robot.sitl`)."""
    vehicle = SitlQuadrotor(args.url)
    print(f"SITL quadrotor on {args.url} (Ctrl-C stops it)", flush=True)
    try:
        vehicle.run(args.duration)
    finally:
        vehicle.conn.close()
        s = vehicle.state
        print(
            f"stopped at position {np.round(np.asarray(s.position), 3).tolist()} m, speed "
            f"{float(np.linalg.norm(np.asarray(s.velocity))):.3f} m/s; {vehicle.setpoints} "
            f"setpoints received, the longest gap {vehicle.max_setpoint_gap * 1e3:.0f} ms "
            f"({vehicle.max_sent_gap * 1e3:.0f} ms as sent)",
            flush=True,
        )
    return 0


def _fly_camera(args: argparse.Namespace):
    """``ovs fly``'s camera source: ``(camera, goal image, camera(state) -> (image,
    depth))``, checked before anything connects."""
    source = None if args.camera == "rendered" else Path(args.camera)
    if source is not None and not source.exists():
        raise ValueError(f"--camera {source}: no such bag or frame folder")
    folder = source is not None and (source / "camera.json").exists()
    if (source is None or folder) and _topics(args) != BagTopics():
        raise ValueError(
            f"the topics apply to a bag camera (--camera BAG), not the "
            f"{'frame folder' if folder else 'rendered one'}"
        )
    if source is None:
        scenario, goal_view, camera = rendered_world()
        return scenario.camera, goal_view.bgr, camera
    if folder:
        recorded = RecordedCamera.from_folder(source)
    else:
        recorded = RecordedCamera.from_bag(source, topics=_topics(args))
    return recorded.camera, recorded.goal_image, recorded


def fly(args: argparse.Namespace) -> int:
    """``ovs fly``: the servo flown offboard over MAVLink
    (:func:`~ovs_jax.robot.mavlink.fly_offboard`), its camera the default scene rendered
    at the pose the autopilot reports (its goal the default scenario's) or a recording
    (:class:`~ovs_jax.robot.cameras.RecordedCamera`: a bag or a frame folder)."""
    options = None
    if args.clearance is not None:
        constraints = (MinAltitude(args.clearance),)
        goal = Scenario.default().goal.position if args.camera == "rendered" else None
        if goal is not None and violated_at(constraints, goal) is not None:
            raise ValueError(  # its goal is the default scenario's: no plan reaches it
                f"--clearance {args.clearance:g}: the rendered world's goal is at z = "
                f"{float(goal[2]):g} m, below it"
            )
        options = MPCOptions.for_fidelity("rendered", constraints=constraints)
    camera_model, goal_image, camera = _fly_camera(args)
    servo = Servo(goal_image, camera_model, t_f=args.tf, deadline=args.deadline,
                  replan_from=args.replan_from, goal_jump=args.goal_jump or None,
                  latency=args.latency, converged_only=not args.unconverged,
                  options=options)  # fmt: skip
    link = Offboard(args.mavlink, timeout=args.timeout)
    try:
        log = fly_offboard(
            link, servo, camera, duration=args.duration, failsafe={"loss": args.on_loss}
        )
    finally:
        link.close()
    _print_failsafe(log.events)
    flown = sum(t.replanned for t in log.ticks)
    late = sum(bool(t.reason and t.reason.startswith("late")) for t in log.ticks)
    floor = "" if args.clearance is None else f", every plan z >= {args.clearance:g} m"
    print(
        f"flew {len(log.ticks)} frames: {flown} re-plans flown, {late} too late for the "
        f"deadline (--deadline); {log.setpoints} setpoints streamed{floor}"
    )
    return 0


COMMANDS = {
    "demo": demo,
    "render": render_view,
    "tune": tune,
    "sweep": sweep,
    "study": study,
    "record": record,
    "replay": replay,
    "sitl": sitl,
    "fly": fly,
    "regenerate": regenerate,
}
"""The function of each ``ovs`` command."""
