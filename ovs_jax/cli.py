"""The ``ovs`` command line: plan, render, tune and run the paper's speed sweep.

An edge module: argument parsing, errors and interrupts. It imports only the standard
library, so that ``ovs --help`` answers at once and Ctrl-C is handled from the start;
:func:`main` installs the interrupt handling, then loads the library
(:mod:`ovs_jax.commands`) and runs the command.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import math
import sys

from .experiments.committed import RESULT_SETS
from .runtime import interrupt_exits

__all__ = ["build_parser", "main"]


def _word_or_count(word: str, count: str = "a count"):
    """An argument type: the keyword ``word`` (returned as is) or an integer ≥ 1."""

    def parse(text: str):
        if text == word:
            return text
        try:
            n = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"must be {word!r} or {count} >= 1, got {text!r}"
            ) from None
        if n < 1:
            raise argparse.ArgumentTypeError(f"must be {word!r} or {count} >= 1, got {n}")
        return n

    parse.__name__ = f"{word!r} or {count} >= 1"
    return parse


_devices = _word_or_count("all")
"""``--devices``: 'all' or a positive count."""
_workers = _word_or_count("auto")
"""``--workers``: 'auto' or a count ≥ 1."""
_iterations = _word_or_count("converge", "an integer")
"""``--iterations``: 'converge' or a real-time iteration budget ≥ 1."""
_iterations.__name__ = "'converge' or K >= 1"


def _at_least(minimum: int):
    def parse(text: str) -> int:
        try:
            n = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
        if n < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {n}")
        return n

    parse.__name__ = f"integer >= {minimum}"
    return parse


def _vehicle(text: str) -> str:
    """``--vehicle``: 'quadrotor', 'car' or 'package.module:ClassName' (checked here for
    its form; the module is imported when the command runs)."""
    if text in ("quadrotor", "car"):
        return text
    module, sep, name = text.partition(":")
    if not sep or not module or not name.isidentifier():
        raise argparse.ArgumentTypeError(
            f"must be 'quadrotor', 'car' or 'package.module:ClassName', got {text!r}"
        )
    return text


def _positive_float(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if not (math.isfinite(x) and x > 0):
        raise argparse.ArgumentTypeError(f"must be finite and > 0, got {text}")
    return x


class _Parser(argparse.ArgumentParser):
    """Usage errors in one line, ``ovs: error: ...``, exit status 2."""

    def error(self, message):
        self.exit(2, f"ovs: error: {message} (see '{self.prog} --help')\n")


def _clearance_argument(parser) -> None:
    parser.add_argument(
        "--clearance",
        type=_positive_float,
        default=None,
        metavar="METRES",
        help="plan with a hard ground clearance: every plan keeps z(t) >= METRES for all "
        "t (ovs_jax.planning.MinAltitude; default: none, the paper's unconstrained plans)",
    )
    parser.add_argument(
        "--control-bounds",
        action="store_true",
        help="plan within the vehicle's own control limits as hard constraints "
        "(ovs_jax.planning.constraints.vehicle_control_bounds: the car's steering angle; "
        "the quadrotor's thrust range and tilt)",
    )


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``ovs``."""
    parser = _Parser(
        prog="ovs",
        description="Optimal visual servoing (Sheckells et al., IROS 2016) in JAX: plan, "
        "render, tune and run the paper's speed sweep.",
    )
    parser.add_argument(
        "--version", action="version", version=f"ovs {importlib.metadata.version('ovs_jax')}"
    )
    parser.add_argument(
        "--debug", action="store_true", help="show the Python traceback of an error"
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    positive = _at_least(1)
    demo = sub.add_parser("demo", help="plan OVS and PBVS trajectories to a goal and print them")
    demo.add_argument(
        "--tf", type=_positive_float, default=3.0, help="final time [s] (default 3.0)"
    )
    demo.add_argument(
        "--features", type=positive, default=100, help="number of synthetic facade features"
    )
    demo.add_argument("--rows", type=positive, default=9, help="rows of the printed table")
    demo.add_argument("--seed", type=int, default=0, help="seed of the synthetic features")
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
    _scene_options(ren)
    ren.add_argument("--out", default="view.png", help="output PNG (depth written beside it)")
    tune = sub.add_parser("tune", help="tune the OVS weights with optax (implicit gradients)")
    tune.add_argument(
        "--tf",
        type=_positive_float,
        nargs="+",
        default=None,
        help="final times of the batch [s] (default 3.6 3.2 2.8; closed loop: 4.0 2.8)",
    )
    tune.add_argument("--budget", type=_positive_float, default=6.5, help="RMS thrust budget [N]")
    tune.add_argument("--steps", type=positive, default=5, help="optax adam steps")
    tune.add_argument(
        "--lr", type=_positive_float, default=0.3, help="adam learning rate (log-weights)"
    )
    tune.add_argument("--thrust-weight", action="store_true", help="also tune R_T")
    tune.add_argument(
        "--features", type=positive, default=50, help="number of synthetic facade features"
    )
    tune.add_argument(
        "--control-points", type=_at_least(9), default=20, help="Bézier control points n_k"
    )
    tune.add_argument(
        "--segments", type=_at_least(2), default=64, help="cost samples N along the plan"
    )
    tune.add_argument("--seed", type=int, default=0, help="seed of the synthetic features")
    loop = tune.add_argument_group(
        "closed loop",
        "--closed-loop: tune OVS, PBVS and IBVS on whole ideal trials (--tf: training "
        "final times) with the same trial budget, then sweep held-out seeds",
    )
    loop.add_argument("--closed-loop", action="store_true", help="tune on closed-loop trials")
    loop.add_argument(
        "--methods", nargs="+", default=["ovs", "pbvs", "ibvs"], help="methods to tune"
    )
    loop.add_argument(
        "--trials",
        type=positive,
        default=16,
        help="trial evaluations per method and tuner (a multiple of tf × training seeds)",
    )
    loop.add_argument(
        "--training-seeds",
        type=int,
        nargs="+",
        default=[100],
        help="training seeds (disjoint from the held-out 0..N-1)",
    )
    loop.add_argument(
        "--frames",
        type=positive,
        default=None,
        help="frames of a training trial (default: enough to reach the largest --tf)",
    )
    loop.add_argument(
        "--workers", type=positive, default=1, help="processes (methods tuned in parallel)"
    )
    loop.add_argument(
        "--held-out-seeds", type=int, default=32, help="held-out sweep seeds (0: none)"
    )
    loop.add_argument("--out", default="tuned", help="output folder (closed loop)")
    loop.add_argument(
        "--overwrite", action="store_true", help="replace an existing parameters.json"
    )
    loop.add_argument(
        "--resume",
        action="store_true",
        help="keep the methods an existing parameters.json (same settings) holds",
    )
    sw = sub.add_parser(
        "sweep",
        help="closed-loop OVS vs PBVS over speeds (paper Tables I–II; III with --mode track)",
    )
    sw.add_argument(
        "--tuned",
        default=None,
        metavar="FILE",
        help="fly the methods' tuned parameters of FILE (ovs tune --closed-loop's "
        "parameters.json; ideal fidelity) instead of the defaults",
    )
    sw.add_argument(
        "--vehicle",
        type=_vehicle,
        default="quadrotor",
        help="quadrotor: the paper's scenario; car: the kinematic car in the street scene "
        "(its own speeds, 1.0-2.75 m/s); package.module:ClassName: your own flat vehicle "
        "and its sweep_scenario() (docs/vehicles.md) (default quadrotor)",
    )
    sw.add_argument(
        "--fidelity",
        choices=("rendered", "ideal"),
        default="rendered",
        help="rendered: images, OpenCV features, RANSAC PnP (the paper's setup); ideal: "
        "ground-truth landmark projections, all trials in jitted batches (default rendered)",
    )
    sw.add_argument(
        "--mode", choices=("mpc", "track"), default="mpc", help="mpc: §III; track: plan once, §IV"
    )
    sw.add_argument(
        "--scenario",
        choices=("paper", "moving"),
        default="paper",
        help="paper: the vehicle's fixed scenario (default); moving: meet a platform carried "
        "by a car at --speeds (quadrotor, ideal fidelity, ovs and pbvs)",
    )
    sw.add_argument(
        "--speeds",
        type=_positive_float,
        nargs="+",
        default=None,
        help="moving scenario: platform speeds [m/s] (default 0.5 1 2 3)",
    )
    sw.add_argument(
        "--yaw-rate",
        type=float,
        default=0.0,
        help="moving scenario: the car's yaw rate [rad/s] (default 0: a straight road)",
    )
    sw.add_argument(
        "--tf",
        type=_positive_float,
        nargs="+",
        default=None,
        help="final times [s] (default: 4.0 3.8 3.6 3.4 3.2 3.0 2.8; track: 6.0 5.0 4.0 3.5; "
        "car: 8.0 7.0 6.0 5.0 4.0 3.5 3.0)",
    )
    sw.add_argument(
        "--methods",
        nargs="+",
        choices=("ovs", "pbvs", "ibvs"),
        default=["ovs", "pbvs"],
        help="which methods to fly (default ovs pbvs; ibvs: the image-based baseline, "
        "quadrotor and mpc mode only)",
    )
    sw.add_argument("--seeds", type=positive, default=1, help="force-noise seeds per cell")
    sw.add_argument("--out", default="sweep", help="output folder (default ./sweep)")
    sw.add_argument("--resume", action="store_true", help="continue the sweep in --out")
    sw.add_argument(
        "--overwrite", action="store_true", help="replace the sweep in --out (its results.json)"
    )
    sw.add_argument(
        "--workers",
        type=_workers,
        default="auto",
        help="worker processes, each on its own core: N, or 'auto' (default: one per core "
        "for rendered trials; 1 for ideal ones, which are jitted batches or cheap, and "
        "with --rerun, whose camera views are logged in this process)",
    )
    sw.add_argument(
        "--cluster",
        default=None,
        metavar="ADDRESS",
        help="run the trials on a Dask cluster: 'local' (one started here, of --workers "
        "processes) or a scheduler address such as tcp://host:8786 (pip install "
        "'ovs_jax[cluster]')",
    )
    sw.add_argument("--noise", type=float, default=1.0, help="force noise σ [N] (default 1)")
    _clearance_argument(sw)
    sw.add_argument(
        "--iterations",
        type=_iterations,
        default=None,
        help="warm re-plans: K real-time iterations (exactly K, branch-free) or 'converge' "
        "(to the tolerance, at most 10); default: the fidelity's (rendered: converge; "
        "ideal: 2)",
    )
    sw.add_argument(
        "--detector",
        choices=("sift", "orb"),
        default="sift",
        help="rendered fidelity: OpenCV keypoints (default sift; orb is faster)",
    )
    sw.add_argument(
        "--max-features",
        type=_at_least(0),
        default=1000,
        help="keypoints per image (0: unlimited)",
    )
    sw.add_argument(
        "--devices",
        type=_devices,
        default=1,
        help="ideal fidelity: 1, N or 'all' JAX devices",
    )
    sw.add_argument(
        "--batch-size",
        type=positive,
        default=None,
        help="ideal fidelity: trials per jitted call (default 32 per device)",
    )
    _scene_options(sw)
    sw.add_argument("--rerun", default=None, metavar="FILE.rrd", help="write a Rerun recording")
    sw.add_argument("--no-progress", action="store_true", help="no progress bar")
    sw.add_argument(
        "--cores",
        type=_at_least(0),
        default=0,
        help="pin the process to this many CPU cores (0: all; 1 is faster for the "
        "rendered loop's small per-frame programs on 2-core machines)",
    )
    st = sub.add_parser(
        "study",
        help="Monte Carlo studies: pixel noise, depth noise, calibration error, the "
        "effort-visibility trade-off (OVS, PBVS and IBVS over speeds)",
    )
    st.add_argument(
        "--tuned",
        default=None,
        metavar="FILE",
        help="fly the methods' tuned parameters of FILE (ovs tune --closed-loop's "
        "parameters.json; ideal fidelity) instead of the defaults",
    )
    st.add_argument(
        "name",
        choices=("noise", "depth", "calibration", "tradeoff"),
        help="noise: pixel noise σ (px); depth: relative depth noise (%%); calibration: "
        "focal length (%%) and principal point (px) errors; tradeoff: OVS's image weight H",
    )
    st.add_argument(
        "--levels",
        type=float,
        nargs="+",
        default=None,
        help="the swept values (noise: σ px, default 0 0.5 1 2 4; depth: %%, default 0 2 5 "
        "10; tradeoff: H, default 0 1e-4 3e-4 1e-3 3e-3 1e-2 3e-2 1e-1)",
    )
    st.add_argument(
        "--focal-errors",
        type=float,
        nargs="+",
        default=None,
        help="calibration: focal-length errors %%, each with both signs (default 0 2 5 10)",
    )
    st.add_argument(
        "--principal-errors",
        type=float,
        nargs="+",
        default=None,
        help="calibration: principal-point errors px, each with both signs (default 0 5 10)",
    )
    st.add_argument("--seeds", type=positive, default=32, help="seeds per cell (default 32)")
    _clearance_argument(st)
    st.add_argument(
        "--tf",
        type=_positive_float,
        nargs="+",
        default=None,
        help="final times [s] (default the paper's 4.0 3.8 3.6 3.4 3.2 3.0 2.8)",
    )
    st.add_argument(
        "--methods",
        nargs="+",
        choices=("ovs", "pbvs", "ibvs"),
        default=None,
        help="default ovs pbvs ibvs (tradeoff: ovs)",
    )
    st.add_argument(
        "--fidelity",
        choices=("rendered", "ideal"),
        default="ideal",
        help="ideal (default): jitted batches; rendered: images and OpenCV (spot checks)",
    )
    st.add_argument(
        "--vehicle",
        type=_vehicle,
        default="quadrotor",
        help="quadrotor (default), car or package.module:ClassName (as for ovs sweep; IBVS "
        "flies the quadrotor only)",
    )
    st.add_argument("--out", default=None, help="output folder (default ./study_NAME)")
    st.add_argument("--resume", action="store_true", help="continue the study in --out")
    st.add_argument("--overwrite", action="store_true", help="run the study in --out again")
    st.add_argument(
        "--batch-size",
        type=positive,
        default=None,
        help="ideal fidelity: trials per jitted call (default 32 per device)",
    )
    st.add_argument(
        "--workers",
        type=_workers,
        default="auto",
        help="worker processes (default: one per core for rendered trials, 1 for ideal)",
    )
    st.add_argument(
        "--devices", type=_devices, default=1, help="ideal fidelity: 1, N or 'all' JAX devices"
    )
    st.add_argument("--no-progress", action="store_true", help="no progress bar")
    st.add_argument(
        "--cores",
        type=_at_least(0),
        default=0,
        help="pin the process to this many CPU cores (0: all)",
    )
    reg = sub.add_parser(
        "regenerate",
        help="run again the commands of the result folders the repository commits "
        "(docs/sweep, docs/sweep_track, docs/sweep_car*, docs/studies/*) and rewrite the "
        "README's headline table from docs/sweep",
    )
    reg.add_argument(
        "sets",
        nargs="*",
        metavar="SET",
        help=f"which result sets (default all: {', '.join(RESULT_SETS)})",
    )
    reg.add_argument("--root", default="docs", help="the folder of the result sets (default docs)")
    reg.add_argument(
        "--readme", default="README.md", help="the README whose headline table is rewritten"
    )
    reg.add_argument("--list", action="store_true", help="print each set's command and run nothing")
    reg.set_defaults(parser=parser)  # each set's command is parsed by this parser
    return parser


def _scene_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scene", default=None, help="scene JSON file (default: the packaged one)")
    parser.add_argument(
        "--allow-path",
        action="append",
        default=[],
        metavar="DIR",
        help="a folder the scene's textures may also come from (besides the scene "
        "file's own folder); repeatable",
    )


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``ovs`` console script.

    Returns the exit status: 0 on success, 2 on bad input (one ``ovs: error: ...``
    line on stderr; ``--debug`` shows the traceback instead), 130 after Ctrl-C
    (SIGINT; finished sweep trials are on disk, ``--resume`` continues).
    """
    args = build_parser().parse_args(argv)
    note = "interrupted (finished sweep trials are on disk; --resume continues)"
    with interrupt_exits(130, note):
        # The library loads here, after the interrupt handling is in place (a Ctrl-C
        # while JAX imports would otherwise be lost in one of its callbacks).
        import jax

        from . import commands

        jax.config.update("jax_enable_x64", True)
        try:
            return int(commands.COMMANDS[args.command](args))
        except commands.USER_ERRORS as exc:
            if args.debug:
                raise
            message = " ".join(str(exc).split()) or type(exc).__name__
            print(f"ovs: error: {message}", file=sys.stderr)
            return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
