"""The ``ovs`` command line: plan, render, tune and run the paper's speed sweep.

An edge module: argument parsing, errors and interrupts. It imports only the standard
library, so that ``ovs --help`` answers at once and Ctrl-C is handled from the start;
:func:`main` installs the interrupt handling, then loads the library
(:mod:`ovs_jax.commands`) and runs the command.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import sys

from .cli_args import (
    at_least,
    choice,
    devices,
    iterations,
    latency,
    non_negative_float,
    opt,
    positive,
    positive_float,
    tuner_trials,
    vehicle_spec,
    workers,
)
from .experiments.committed import RESULT_SETS
from .runtime import interrupt_exits

__all__ = ["build_parser", "main"]


class _Parser(argparse.ArgumentParser):
    """Usage errors in one line, ``ovs: error: ...``, exit status 2."""

    def error(self, message):
        self.exit(2, f"ovs: error: {message} (see '{self.prog} --help')\n")


_METHODS = ("ovs", "pbvs", "pbvs-fov", "ibvs")


_EXPERIMENT = (
    opt(
        "--vehicle",
        "quadrotor (the paper's scenario), car (the street scene) or "
        "package.module:ClassName: your own flat vehicle and its sweep_scenario() "
        "(docs/vehicles.md)",
        type=vehicle_spec,
        default="quadrotor",
    ),
    opt(
        "--fidelity",
        "rendered: images, OpenCV features, RANSAC PnP; ideal: ground-truth landmark "
        "projections in jitted batches (default: sweep rendered, study ideal)",
        choices=("rendered", "ideal"),
    ),
    opt(
        "--tf",
        "final times [s] (default the vehicle's: 4.0 3.8 3.6 3.4 3.2 3.0 2.8; track: 6.0 "
        "5.0 4.0 3.5; car: 8.0 7.0 6.0 5.0 4.0 3.5 3.0)",
        type=positive_float,
        nargs="+",
    ),
    opt(
        "--methods",
        "methods to fly (sweep: ovs pbvs; study: ovs pbvs ibvs, tradeoff: ovs; ibvs flies "
        "the quadrotor in mpc mode)",
        nargs="+",
        choices=_METHODS,
    ),
    opt("--seeds", "force-noise seeds per cell (sweep 1, study 32)", type=positive),
    opt(
        "--tuned",
        "fly the tuned parameters of FILE (ovs tune --closed-loop's parameters.json; "
        "quadrotor, ideal fidelity, mpc mode); every flown method must be in it",
        metavar="FILE",
    ),
    opt(
        "--clearance",
        "plan with a hard ground clearance: every plan keeps z(t) >= METRES for all t "
        "(ovs_jax.planning.MinAltitude; default none: the paper's unconstrained plans)",
        type=positive_float,
        metavar="METRES",
    ),
    opt(
        "--control-bounds",
        "plan within the vehicle's own control limits as hard constraints "
        "(ovs_jax.planning.constraints.vehicle_control_bounds)",
        action="store_true",
    ),
    opt("--out", "output folder (default ./sweep; study: ./study_NAME)"),
    opt(
        "--workers",
        "worker processes, each on its own core: N or 'auto' (default: one per core for "
        "rendered trials; 1 for ideal ones and with --rerun)",
        type=workers,
        default="auto",
    ),
    opt("--devices", "ideal fidelity: 1, N or 'all' JAX devices", type=devices, default=1),
    opt(
        "--batch-size",
        "ideal fidelity: trials per jitted call (default 32 per device)",
        type=positive,
    ),
    opt("--no-progress", "no progress bar", action="store_true"),
    opt("--cores", "pin the process to this many CPU cores (0: all)", type=at_least(0), default=0),
)
"""The options ``ovs sweep`` and ``ovs study`` share (their parent parser)."""

_SCENE = (
    opt("--scene", "scene JSON file (default: the packaged one)"),
    opt(
        "--allow-path",
        "a folder the scene's textures may also come from (besides the scene file's own "
        "folder); repeatable",
        action="append",
        default=[],
        metavar="DIR",
    ),
)

_DEMO = (
    opt("--tf", "final time [s] (default 3.0)", type=positive_float, default=3.0),
    opt("--features", "number of synthetic facade features", type=positive, default=100),
    opt("--rows", "rows of the printed table", type=positive, default=9),
    opt("--seed", "seed of the synthetic features", type=int, default=0),
)

_RENDER = (
    opt(
        "--position",
        "body position [m] (default: the goal)",
        type=float,
        nargs=3,
        default=[8.0, 2.0, 2.0],
        metavar=("X", "Y", "Z"),
    ),
    opt("--yaw", "yaw [deg]", type=float, default=0.0),
    opt("--roll", "roll [deg]", type=float, default=0.0),
    opt("--pitch", "body pitch [deg]", type=float, default=0.0),
    opt("--camera-pitch", "camera mount pitch [deg] (0 front, 90 down)", type=float, default=0.0),
    opt("--out", "output PNG (depth written beside it)", default="view.png"),
)

_TUNE_BOTH = (
    opt(
        "--tf",
        "training final times [s] (default 3.6 3.2 2.8; closed loop: 4.0 2.8)",
        type=positive_float,
        nargs="+",
    ),
    opt("--lr", "adam learning rate (log-weights)", type=positive_float, default=0.3),
)

_TUNE_PLANNER = (
    opt("--budget", "RMS thrust budget [N] (default 6.5)", type=positive_float),
    opt("--steps", "optax adam steps (default 5)", type=positive),
    opt("--thrust-weight", "also tune R_T", action="store_true"),
    opt("--features", "number of synthetic facade features (default 50)", type=positive),
    opt("--control-points", "Bézier control points n_k (default 20)", type=at_least(9)),
    opt("--segments", "cost samples N along the plan (default 64)", type=at_least(2)),
    opt("--seed", "seed of the synthetic features (default 0)", type=int),
)

_TUNE_LOOP = (
    opt(
        "--closed-loop",
        "tune OVS, PBVS and IBVS on whole ideal trials with the same trial budget, then "
        "sweep held-out seeds",
        action="store_true",
    ),
    opt(
        "--methods",
        "methods to tune (default ovs pbvs ibvs; pbvs-fov: PBVS with the hard field-of-view "
        "constraint)",
        nargs="+",
        choices=_METHODS,
    ),
    opt(
        "--gradient",
        "implicit: train on tight re-plans, implicit gradients (default); unrolled: on the "
        "loop as the sweep flies it (2 real-time iterations per re-plan), unrolled",
        choices=("implicit", "unrolled"),
    ),
    opt(
        "--clearance",
        "train and sweep with a hard ground clearance of METRES in every plan (default none)",
        type=positive_float,
        metavar="METRES",
    ),
    opt(
        "--tuners",
        "tuners, each with the same budget (default gradient search)",
        nargs="+",
        choices=("gradient", "search", "cma"),
    ),
    opt(
        "--batching",
        "a training batch's trials all at once or one after the other (faster gradients)",
        choices=("vmap", "map"),
    ),
    opt(
        "--trials",
        "trial evaluations per method and tuner, a multiple of tf × training seeds or of "
        "--minibatch (16)",
        type=positive,
    ),
    opt(
        "--training-seeds", "training seeds, disjoint from the held-out (100)", type=int, nargs="+"
    ),
    opt(
        "--minibatch",
        "trials per evaluation, drawn from tf × training seeds (a divisor of them; default: "
        "all); each tuner's final weights are re-scored on them all",
        type=positive,
    ),
    opt(
        "--tuner-trials",
        "a tuner's own trial budget instead of --trials (e.g. gradient=64 search=512, for "
        "equal wall time; the table then shows each tuner's wall time)",
        type=tuner_trials,
        nargs="+",
        metavar="TUNER=N",
    ),
    opt("--frames", "frames of a training trial (default: to the largest --tf)", type=positive),
    opt("--workers", "processes, methods tuned in parallel (default 1)", type=positive),
    opt("--held-out-seeds", "held-out sweep seeds (default 32; 0: none)", type=int),
    opt("--out", "output folder (default tuned)"),
)

_SWEEP = (
    opt(
        "--mode",
        "mpc: re-plan at 10 Hz (§III); track: plan once and track (§IV)",
        choices=("mpc", "track"),
        default="mpc",
    ),
    opt(
        "--scenario",
        "paper: the vehicle's fixed scenario (default); moving: meet a platform carried "
        "by a car (quadrotor, mpc mode, both fidelities, ovs pbvs ibvs; docs/moving.md)",
        choices=("paper", "moving"),
        default="paper",
    ),
    opt(
        "--speeds",
        "moving scenario: platform speeds [m/s] (default 0.5 1 2 3)",
        type=non_negative_float,
        nargs="+",
    ),
    opt(
        "--yaw-rate",
        "moving scenario: the car's yaw rate [rad/s] (default 0: a straight road)",
        type=float,
    ),
    opt(
        "--cluster",
        "run the trials on a Dask cluster: 'local' (one started here, of --workers "
        "processes) or a scheduler address (pip install 'ovs_jax[cluster]')",
        metavar="ADDRESS",
    ),
    opt("--noise", "force noise σ [N] (default 1)", type=float, default=1.0),
    opt(
        "--iterations",
        "warm re-plans: K real-time iterations (exactly K, branch-free) or 'converge' (to "
        "the tolerance, at most 10); default: rendered converge, ideal 2",
        type=iterations,
    ),
    opt(
        "--detector",
        "rendered fidelity: OpenCV keypoints (default sift; orb is faster)",
        choices=("sift", "orb"),
    ),
    opt(
        "--max-features",
        "rendered fidelity: keypoints per image (default 1000; 0: unlimited)",
        type=at_least(0),
    ),
    opt("--rerun", "write a Rerun recording", metavar="FILE.rrd"),
)

_STUDY = (
    opt(
        "name",
        "noise: pixel noise σ (px); depth: relative depth noise (%%); calibration: focal "
        "length (%%) and principal point (px) errors; tradeoff: OVS's image weight H",
        choices=("noise", "depth", "calibration", "tradeoff"),
    ),
    opt(
        "--levels",
        "the swept values (noise: σ px, default 0 0.5 1 2 4; depth: %%, default 0 2 5 10; "
        "tradeoff: H, default 0 1e-4 3e-4 1e-3 3e-3 1e-2 3e-2 1e-1)",
        type=float,
        nargs="+",
    ),
    opt(
        "--focal-errors",
        "calibration: focal-length errors %%, each with both signs (default 0 2 5 10)",
        type=float,
        nargs="+",
    ),
    opt(
        "--principal-errors",
        "calibration: principal-point errors px, each with both signs (default 0 5 10)",
        type=float,
        nargs="+",
    ),
)

_REGENERATE = (
    opt(
        "sets",
        f"which result sets (default all: {', '.join(RESULT_SETS)})",
        nargs="*",
        metavar="SET",
    ),
    opt("--root", "the folder of the result sets (default docs)", default="docs"),
    opt("--readme", "the README whose result tables are rewritten", default="README.md"),
    opt("--list", "print each set's command and run nothing", action="store_true"),
)


_STORAGE = (
    opt(
        "--storage",
        "rosbag2 storage (default sqlite3)",
        choices=("sqlite3", "mcap"),
        default="sqlite3",
    ),
)

_TOPICS = (
    opt("--image-topic", "sensor_msgs/Image (rgb8, bgr8, mono8)", default="/camera/image"),
    opt("--depth-topic", "sensor_msgs/Image (32FC1 m, 16UC1 mm)", default="/camera/depth"),
    opt("--camera-info-topic", "sensor_msgs/CameraInfo", default="/camera/camera_info"),
    opt("--state-topic", "nav_msgs/Odometry or PoseStamped", default="/odom"),
    opt("--goal-topic", "the goal image (sensor_msgs/Image)", default="/goal/image"),
)

_RECORD = (
    opt("--out", "the new bag folder (default flight.bag)", default="flight.bag"),
    opt("--tf", "final time [s] (default 4.0)", type=positive_float, default=4.0),
    opt("--method", "ovs or pbvs (default ovs)", choices=("ovs", "pbvs"), default="ovs"),
    opt("--seed", "force-noise seed (default 0)", type=int, default=0),
    opt("--frames", "stop after this many frames (default: the whole trial)", type=positive),
    opt("--folder", "write a frame folder (read by fly --camera)", action="store_true"),
)

_TF_AFTER_FIRST = opt("--tf", "final time [s] after the first frame (default 4.0)",
                       type=positive_float, default=4.0)  # fmt: skip

_REPLAY = (
    opt("bag", "the ROS 2 bag to replay (a folder)"),
    opt("--out", "the new bag of the servo's outputs (default replay.bag)", default="replay.bag"),
    _TF_AFTER_FIRST,
    opt("--rerun", "also write a Rerun recording (.rrd) of the replay", metavar="RRD"),
)


_SITL = (
    opt(
        "--url",
        "where the vehicle listens (default udpin:127.0.0.1:14580)",
        default="udpin:127.0.0.1:14580",
    ),  # fmt: skip
    opt("--duration", "seconds to run (default: until Ctrl-C)", type=positive_float),
)

_FLY = (
    opt("--mavlink", "the autopilot's link, e.g. udpout:127.0.0.1:14580", required=True),
    opt(
        "--camera",
        "the camera: 'rendered' (default: the default scene rendered at the reported "
        "pose), or a ROS 2 bag or frame folder played at its own rate (its goal image and "
        "camera; it does not see the vehicle move)",
        default="rendered",
        metavar="SOURCE",
    ),
    _TF_AFTER_FIRST,
    opt("--duration", "seconds of offboard flight (default 6)", type=positive_float, default=6.0),
    opt(
        "--timeout",
        "seconds to wait for the autopilot (default 5)",
        type=positive_float,
        default=5.0,
    ),  # fmt: skip
    opt(
        "--deadline",
        "a re-plan that ends later than this after its frame is not flown [s] (default: "
        "the re-plan period, 0.1; 'inf': never late)",
        type=float,
    ),
    choice(
        "--replan-from",
        "where re-plans start: the flown plan's state or the estimate",
        ("reference", "state"),
    ),  # fmt: skip
    opt(
        "--latency",
        "when a re-plan starts after its frame: 'measured' (default: the median of the "
        "last ticks' durations; the first plan when it is ready) or a lead [s]",
        type=latency,
        default="measured",
    ),
    opt(
        "--unconverged",
        "also fly re-plans that stopped short of convergence (the simulator's rule; "
        "default: only converged re-plans are flown)",
        action="store_true",
    ),
    opt(
        "--goal-jump",
        "a goal pose whose goal lies more than this [m] from the last one flown is not "
        "flown unless 3 in a row do (default 1; 0: every goal pose is flown)",
        type=non_negative_float,
        default=1.0,
    ),
    choice(
        "--on-loss",
        "the failsafe's last stage: land, or autopilot (stop streaming: "
        "the autopilot's own offboard-loss failsafe)",
        ("land", "autopilot"),
    ),  # fmt: skip
    opt(
        "--clearance",
        "plan with a hard ground clearance: every plan keeps z(t) >= METRES for all t, z "
        "up from the autopilot's local origin (PX4: its home); a re-plan from below it is "
        "not flown (default none)",
        type=positive_float,
        metavar="METRES",
    ),
)


def _add(parser, options) -> argparse.ArgumentParser:
    """Add the ``options`` (a table of :func:`opt`) to ``parser`` (or a group); returns it."""
    for flags, kwargs in options:
        parser.add_argument(*flags, **kwargs)
    return parser


def _resume_or_overwrite(parser, what: str) -> None:
    """``--resume`` and ``--overwrite``, which exclude each other."""
    again = parser.add_mutually_exclusive_group()
    again.add_argument("--resume", action="store_true", help=f"continue the same {what} in --out")
    again.add_argument("--overwrite", action="store_true", help=f"replace the {what} in --out")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``ovs``: one subcommand per job (its name in
    ``args.command``, set with ``set_defaults``); ``sweep`` and ``study`` share their
    experiment options through a parent parser, ``--resume`` and ``--overwrite``
    exclude each other."""
    parser = _Parser(
        prog="ovs",
        description="Optimal visual servoing (Sheckells et al., IROS 2016) in JAX: plan, "
        "render, tune and run the paper's speed sweep.",
    )
    version = f"ovs {importlib.metadata.version('ovs_jax')}"
    parser.add_argument("--version", action="version", version=version)
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def parent(options, resume=False):  # a fresh one per command: parents share actions
        p = _add(argparse.ArgumentParser(add_help=False), options)
        if resume:
            _resume_or_overwrite(p, "run")
        return p

    def command(name: str, help: str, options=(), parents=()) -> argparse.ArgumentParser:
        p = _add(sub.add_parser(name, help=help, parents=list(parents)), options)
        p.set_defaults(command=name)
        return p

    command("demo", "plan OVS and PBVS trajectories to a goal and print them", _DEMO)
    command("render", "render the camera view of a pose in the scene", _RENDER, [parent(_SCENE)])
    tune = command("tune", "tune weights with optax: the planner's (implicit gradients) or, "
                   "with --closed-loop, OVS, PBVS and IBVS on closed-loop trials",
                   _TUNE_BOTH)  # fmt: skip
    _add(tune.add_argument_group("the planner's weights (without --closed-loop)"), _TUNE_PLANNER)
    loop = _add(tune.add_argument_group("closed loop (--closed-loop)"), _TUNE_LOOP)
    _resume_or_overwrite(loop, "tuning")
    sweep = command("sweep", "closed-loop OVS vs PBVS over speeds (paper Tables I–II; III with "
                    "--mode track; --scenario moving: meet a moving platform)", _SWEEP,
                    [parent(_EXPERIMENT, resume=True), parent(_SCENE)])  # fmt: skip
    sweep.set_defaults(seeds=1, fidelity="rendered")
    study = command("study", "Monte Carlo studies over speeds: pixel noise, depth noise, "
                    "calibration error, the effort-visibility trade-off (OVS, PBVS and IBVS)",
                    _STUDY, [parent(_EXPERIMENT, resume=True)])  # fmt: skip
    study.set_defaults(seeds=32, fidelity="ideal")
    command("record", "write a rendered trial as a ROS 2 bag (images, depth, odometry, plans)",
            _RECORD, [parent(_STORAGE), parent(_TOPICS)])  # fmt: skip
    command("replay", "run the servo over a ROS 2 bag's frames; write its outputs to a new bag",
            _REPLAY, [parent(_STORAGE), parent(_TOPICS)])  # fmt: skip
    command("sitl", "run the simulated quadrotor as a MAVLink vehicle (PX4-like offboard)", _SITL)
    command("fly", "fly the servo offboard over MAVLink, the camera the rendered world at the "
            "reported pose, a ROS 2 bag or a frame folder", _FLY, [parent(_TOPICS)])  # fmt: skip
    reg = command(
        "regenerate",
        "run again the commands of the result folders the repository commits (docs/...) "
        "and rewrite the README's result tables from them",
        _REGENERATE,
    )
    reg.set_defaults(parser=parser)  # each set's command is parsed by this parser
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``ovs`` console script.

    Returns the exit status: 0 on success, 1 when trials raised (each error's line on
    stderr, ``ovs: trial failed: ...``; the trials that ran are written), 2 on bad
    input (one ``ovs: error: ...`` line on stderr; ``--debug`` shows the traceback
    instead), 130 after Ctrl-C (SIGINT; a sweep's finished trials stay, ``--resume``).
    """
    args = build_parser().parse_args(argv)
    resumable = args.command in ("sweep", "study")
    note = "interrupted" + (" (finished trials are on disk; --resume continues)" * resumable)
    with interrupt_exits(130, note):
        # The library loads here, after the interrupt handling is in place (a Ctrl-C
        # while JAX imports would otherwise be lost in one of its callbacks).
        import jax

        from . import commands

        jax.config.update("jax_enable_x64", True)
        try:
            return int(commands.COMMANDS[args.command](args))
        except commands.TrialsRaised as exc:
            if args.debug:
                raise
            for line in exc.lines():
                print(f"ovs: trial failed: {line}", file=sys.stderr)
            print(f"ovs: error: {' '.join(str(exc).split(';')[0].split())}", file=sys.stderr)
            return 1
        except commands.USER_ERRORS as exc:
            if args.debug:
                raise
            message = " ".join(str(exc).split()) or type(exc).__name__
            print(f"ovs: error: {message}", file=sys.stderr)
            return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
