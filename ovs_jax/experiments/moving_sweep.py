"""The moving-target sweep (``ovs sweep --scenario moving``): OVS and PBVS meet a
platform carried by a car at several speeds (docs/design.md §15): in ideal fidelity
in jitted batches, in rendered fidelity one trial at a time. An edge module: it runs
the trials, writes ``results.json``, ``table.md`` and ``paths.png``.

Per trial: the relative position and velocity errors at the meeting time t_f
(:func:`~ovs_jax.simulation.moving.meeting_errors`), the rms position error while
following, the time to meet (the first time the relative position error is below
``meet_tolerance``), the fewest landmarks in view, failure (the loop's rule: fewer
than ``min_features`` in view, the ground, a diverged state) and the effort.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ..simulation.ideal import records_from_ideal, stack_trees
from ..simulation.moving import MovingScenario, meeting_errors, moving_scene, moving_trials_fn
from ..simulation.moving_rendered import (
    moving_renderer,
    platform_goal_image,
    run_rendered_moving_trial,
)
from ..simulation.sensing import SensorErrors
from ..simulation.types import MPCOptions
from ..validation import check_int, check_positive
from ..vehicles.defaults import default_vehicle
from .figures import METHOD_STYLES
from .provenance import provenance_line
from .recording import TIMELINE
from .results import results_document, write_json_atomic
from .scenarios import with_image_weight

__all__ = [
    "MOVING_IMAGE_WEIGHT",
    "MOVING_METHODS",
    "MOVING_MIN_HORIZON",
    "MOVING_SPEEDS",
    "MovingSweepConfig",
    "moving_loop_options",
    "moving_records",
    "moving_row",
    "moving_table",
    "run_moving_sweep",
    "write_moving_recording",
]

MOVING_SPEEDS = (0.5, 1.0, 2.0, 3.0)
"""The platform speeds of the moving-target sweep [m/s]."""
MOVING_MIN_HORIZON = 0.3
"""The re-planning horizon's floor for a moving target [s] (the static scenarios' is
1 s): the plans keep the meeting time until 0.3 s before it, so the end conditions
(the target's pose and velocity) hold at t_f; of 0.3, 0.6 and 1 s on the training
seeds the one with the smallest meeting errors (docs/design.md §15)."""

MOVING_IMAGE_WEIGHT = 0.001
"""OVS's image weight H in the moving-target scenario, tuned on training seeds
(``benchmarks/moving_image_weight.py``: seeds 100–115 at 1, 2 and 3 m/s; of 0.01,
0.003, 0.001 and 0.0003 the one that lost the platform in none of the 48 trials).
The paper's H = 0.01 flies as ``ovs_paper``."""
MOVING_METHODS = ("ovs", "ovs_paper", "pbvs", "ibvs")
"""The moving sweep's methods: OVS with :data:`MOVING_IMAGE_WEIGHT`, OVS with the
paper's weights (H = 0.01), PBVS (H = 0), IBVS with the target's velocity fed forward."""
METHOD_LABELS = {
    "ovs": "OVS (H = 0.001)",
    "ovs_paper": "OVS (H = 0.01)",
    "pbvs": "PBVS",
    "ibvs": "IBVS + feedforward",
}


@dataclasses.dataclass(frozen=True)
class MovingSweepConfig:
    """What a moving-target sweep flies.

    Attributes:
      speeds: platform speeds [m/s].
      yaw_rate: the car's yaw rate [rad/s] (0: a straight road; else a constant turn).
      methods: of :data:`MOVING_METHODS`.
      seeds: force-noise seeds per cell.
      meet_time: t_f [s]; follow_time: how long the vehicle follows after it [s].
      meet_tolerance: the relative position error that counts as met [m].
      fidelity: ``"ideal"`` (the landmarks' true projections, jitted batches) or
        ``"rendered"`` (rendered images, OpenCV features and the RANSAC PnP, one trial
        at a time: :func:`~ovs_jax.simulation.moving_rendered.run_rendered_moving_trial`).
      options: the loop's :class:`~ovs_jax.MPCOptions` (default: the defaults with
        :data:`MOVING_MIN_HORIZON`, :func:`moving_loop_options`).
      errors: the measurement errors of every trial (:class:`~ovs_jax.SensorErrors`).
      detector, max_features: the rendered fidelity's feature front end.
    """

    speeds: tuple = MOVING_SPEEDS
    yaw_rate: float = 0.0
    methods: tuple = MOVING_METHODS
    seeds: int = 32
    meet_time: float = 4.0
    follow_time: float = 2.0
    meet_tolerance: float = 0.10
    fidelity: str = "ideal"
    options: MPCOptions | None = None
    errors: SensorErrors = dataclasses.field(default_factory=SensorErrors)
    detector: str = "sift"
    max_features: int | None = 1000

    def __post_init__(self):
        if not self.speeds:
            raise ValueError("MovingSweepConfig.speeds is empty")
        for s in self.speeds:
            check_positive(s, "MovingSweepConfig.speeds", allow_zero=True)
        bad = [m for m in self.methods if m not in MOVING_METHODS]
        if bad or not self.methods:
            raise ValueError(
                f"the moving-target sweep flies {MOVING_METHODS}, got {list(self.methods)}"
            )
        check_int(self.seeds, "MovingSweepConfig.seeds", minimum=1)
        check_positive(self.meet_tolerance, "MovingSweepConfig.meet_tolerance")
        if self.fidelity not in ("ideal", "rendered"):
            raise ValueError(
                f"MovingSweepConfig.fidelity must be 'ideal' or 'rendered', got {self.fidelity!r}"
            )

    def scenario(self, speed: float) -> MovingScenario:
        """The :class:`~ovs_jax.simulation.moving.MovingScenario` of one speed."""
        return MovingScenario(
            speed=float(speed),
            yaw_rate=float(self.yaw_rate),
            meet_time=float(self.meet_time),
            follow_time=float(self.follow_time),
        )

    def loop_options(self) -> MPCOptions:
        """The loop's options: ``options`` (or the defaults with
        :data:`MOVING_MIN_HORIZON`), the trial running ``meet_time + follow_time``."""
        base = self.options or moving_loop_options()
        return base.replace(margin=float(self.follow_time))

    def settings(self) -> dict:
        """What the sweep's results depend on (``results.json``'s settings)."""
        return {
            "speeds": [float(v) for v in self.speeds],
            "yaw_rate": float(self.yaw_rate),
            "methods": list(self.methods),
            "seeds": int(self.seeds),
            "meet_time": float(self.meet_time),
            "follow_time": float(self.follow_time),
            "meet_tolerance": float(self.meet_tolerance),
            "fidelity": self.fidelity,
            "options": self.loop_options().to_dict(),
            "errors": self.errors.as_dict(),
            "detector": self.detector if self.fidelity == "rendered" else None,
            "max_features": self.max_features if self.fidelity == "rendered" else None,
        }


def moving_loop_options(**changes) -> MPCOptions:
    """The moving scenario's loop options: the defaults with the horizon floor
    :data:`MOVING_MIN_HORIZON`, and ``changes``."""
    return MPCOptions(**{"min_horizon": MOVING_MIN_HORIZON, **changes})


def moving_records(trace, scenario, options, method, seeds, tolerance, fidelity) -> list:
    """The :class:`~ovs_jax.simulation.TrialRecord` s of one batch of moving-target
    trials (host trace, leading dim: seeds), built as every trial's record is
    (:func:`~ovs_jax.simulation.loop.trial_record`, against the scenario's
    :meth:`~ovs_jax.simulation.moving.MovingScenario.meeting_scenario`), with the
    meeting errors (:func:`~ovs_jax.simulation.moving.meeting_errors`; None where a
    value does not exist) as their ``extra`` metrics."""
    err = meeting_errors(trace, scenario, options, tolerance)
    b = len(seeds)
    records = records_from_ideal(
        trace,
        [method] * b,
        [scenario.meet_time] * b,
        list(seeds),
        scenario.meeting_scenario(),
        options,
        controller="ibvs" if method == "ibvs" else "mpc",
        fidelity=fidelity,
    )
    for i, rec in enumerate(records):
        rec.extra = {
            key: (float(values[i]) if np.isfinite(float(values[i])) else None)
            for key, values in err.items()
        }
    return records


def moving_row(rec, scenario) -> dict:
    """A moving-target trial's ``results.json`` row from its record: method, platform
    speed and yaw rate, seed, failure, the fewest features counted, the re-plans not
    flown, the meeting errors and the effort."""
    counts = np.asarray(rec.num_inliers)
    return {
        "method": rec.method,
        "speed": float(scenario.speed),
        "yaw_rate": float(scenario.yaw_rate),
        "seed": int(rec.seed),
        "failed": bool(rec.failed),
        "failure_time": rec.failure_time,
        "min_features": int(counts.min()) if counts.size else 0,
        "refused_replans": int(rec.replan_failures),
        **rec.extra,
        **rec.effort,
    }


def run_moving_sweep(
    config: MovingSweepConfig,
    out=None,
    *,
    progress: bool = False,
    rerun=None,
    execution: dict | None = None,
) -> list[dict]:
    """Fly the sweep: per speed and method one jitted batch of ``seeds`` trials (one
    compiled program for every speed and method: the target's motion and the weights
    are data). Writes ``results.json``, ``table.md`` and ``paths.png`` to ``out``
    (when given) and a Rerun recording of seed 0's flights beside the platform's to
    ``rerun`` (a ``.rrd`` path, when given: :func:`write_moving_recording`);
    ``execution`` is recorded in ``results.json``. Returns the trial rows (the output
    folder is not checked here: :func:`ovs_jax.run_sweep` with ``scenario="moving"``
    claims it first)."""
    options = config.loop_options()
    vehicle = default_vehicle()
    base = vehicle.default_weights()
    weights = {
        "ovs": with_image_weight(base, MOVING_IMAGE_WEIGHT),
        "ovs_paper": base,
        "pbvs": with_image_weight(base, 0.0),
        "ibvs": base,  # unused by IBVS (the batch's signature)
    }
    seeds = list(range(config.seeds))
    first = config.scenario(config.speeds[0])
    fly = _rendered_batches if config.fidelity == "rendered" else _ideal_batches
    rows, paths = [], {}
    for speed, method, trace in fly(config, options, weights, seeds, first):
        scenario = config.scenario(speed)
        records = moving_records(
            trace, scenario, options, method, seeds, config.meet_tolerance, config.fidelity
        )
        rows += [moving_row(rec, scenario) for rec in records]
        flown = np.asarray(trace.rows.positions[0]).reshape(-1, 3)
        paths[(method, speed)] = np.concatenate([trace.start_position[0][None], flown])
        if progress:
            print(f"  {method} {speed} m/s: {config.seeds} trials", flush=True)
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        doc = results_document(
            rows, settings=config.settings(), kind="moving-sweep", execution=execution
        )
        write_json_atomic(out / "results.json", doc)
        (out / "table.md").write_text(moving_table(rows, config) + "\n")
        _write_paths(out / "paths.png", paths, config)
    if rerun is not None:
        write_moving_recording(rerun, paths, config, options.control_period)
    return rows


def _ideal_batches(config, options, weights, seeds, first):
    """Per speed and method, the host trace of one jitted batch of the seeds' trials
    (one compiled program for all: the target's motion and the weights are data)."""
    keys = jnp.stack([jax.random.PRNGKey(s) for s in seeds])
    errors = stack_trees([config.errors] * len(seeds), jnp.result_type(float))
    num_replans = options.num_replans(first.meet_time)
    fns = {
        kind: moving_trials_fn(options, num_replans, first.offset, kind) for kind in ("mpc", "ibvs")
    }
    for speed in config.speeds:
        scenario = config.scenario(speed)
        fixed = moving_scene(scenario)
        t_f = jnp.full(len(seeds), scenario.meet_time)
        for method in config.methods:
            w = stack_trees([weights[method]] * len(seeds))
            fn = fns["ibvs" if method == "ibvs" else "mpc"]
            yield speed, method, jax.tree_util.tree_map(np.asarray, fn(t_f, w, keys, errors, fixed))


def _rendered_batches(config, options, weights, seeds, first):
    """Per speed and method, the seeds' rendered trials (one at a time, one renderer and
    goal image for all) stacked as one host trace."""
    renderer = moving_renderer()
    goal_image = platform_goal_image(
        first, detector=config.detector, max_features=config.max_features
    )
    for speed in config.speeds:
        scenario = config.scenario(speed)
        for method in config.methods:
            kind = "ibvs" if method == "ibvs" else "mpc"
            traces = [
                run_rendered_moving_trial(
                    scenario,
                    weights[method],
                    seed,
                    method=kind,
                    options=options,
                    renderer=renderer,
                    goal_image=goal_image,
                    errors=config.errors,
                    detector=config.detector,
                    max_features=config.max_features,
                )
                for seed in seeds
            ]
            yield speed, method, jax.tree_util.tree_map(lambda *a: np.stack(a), *traces)


STYLES = {**METHOD_STYLES, "ovs_paper": "-."}


def _cell(values, digits: int = 3) -> str:
    values = [v for v in values if v is not None]
    if not values:
        return "—"
    return f"{np.mean(values):.{digits}f} ± {np.std(values):.{digits}f}"


def moving_table(rows: list[dict], config: MovingSweepConfig) -> str:
    """The sweep's Markdown table: one row per method and speed, ``mean ± std`` over
    the seeds that did not fail before t_f; successes (no failure in the whole
    trial), the meeting errors, the time to meet, the following error, the fewest
    landmarks in view and the rms thrust."""
    head = (
        "| method | speed (m/s) | success | position error at t_f (m) | velocity error "
        "at t_f (m/s) | time to meet (s) | following rms (m) | fewest features | "
        "rms thrust (N) |\n|---|---|---|---|---|---|---|---|---|"
    )
    lines = [head]
    for method in config.methods:
        for speed in config.speeds:
            cell = [r for r in rows if r["method"] == method and r["speed"] == float(speed)]
            ok = sum(not r["failed"] for r in cell)
            lines.append(
                f"| {METHOD_LABELS[method]} | {speed:g} | {ok}/{len(cell)} | "
                f"{_cell([r['position'] for r in cell])} | "
                f"{_cell([r['velocity'] for r in cell])} | "
                f"{_cell([r['time_to_meet'] for r in cell], 2)} | "
                f"{_cell([r['follow_position'] for r in cell])} | "
                f"{min(r['min_features'] for r in cell)} | "
                f"{_cell([r['rms_thrust'] for r in cell], 2)} |"
            )
    road = "straight road" if config.yaw_rate == 0 else f"constant turn, {config.yaw_rate:g} rad/s"
    lines.append(
        f"\n{config.fidelity.capitalize()} fidelity, {road}, t_f = {config.meet_time:g} s, "
        f"{config.seeds} seeds per cell, then {config.follow_time:g} s of following. "
        f"{provenance_line()}"
    )
    return "\n".join(lines)


def _write_paths(path: Path, paths: dict, config: MovingSweepConfig) -> None:
    """``paths.png``: from above, seed 0's flown path of each method and speed beside
    the platform's."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 5))
    cmap = plt.get_cmap("viridis")
    times = np.linspace(0.0, config.meet_time + config.follow_time, 200)
    for i, speed in enumerate(config.speeds):
        color = cmap(i / max(len(config.speeds) - 1, 1))
        target = config.scenario(speed).target_path(times)
        ax.plot(target[:, 0], target[:, 1], color=color, lw=4, alpha=0.3)
        for method in config.methods:
            p = paths[(method, speed)]
            ax.plot(p[:, 0], p[:, 1], STYLES[method], color=color, label=f"{method} {speed:g}")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal")
    ax.set_title("vehicle (lines) and platform (wide) paths, seed 0")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_moving_recording(path, paths: dict, config: MovingSweepConfig, dt: float) -> None:
    """A Rerun recording (``.rrd`` at ``path``) of a moving sweep: per speed the
    platform's path (``world/platform_<v>/path``, static) and its box along the
    timeline ``sim_time`` (``world/platform_<v>/box``), and per method seed 0's flown
    path (``world/<method>_<v>/flown``) and position (``.../vehicle``); ``paths``
    maps ``(method, speed)`` to the flown positions ``(K, 3)`` at the control period
    ``dt`` [s]."""
    import rerun as rr

    rec = rr.RecordingStream("ovs_jax_moving")
    rec.save(str(path))
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    colors = {"ovs": [30, 120, 255], "ovs_paper": [120, 60, 220], "pbvs": [255, 140, 0]}
    step = max(int(round(0.1 / dt)), 1)
    for speed in config.speeds:
        scenario = config.scenario(speed)
        length, width, height = scenario.box
        times = np.arange(0.0, scenario.duration + 1e-9, 0.1)
        target = scenario.target_path(times)
        lift = np.array([0.0, 0.0, scenario.floor + height / 2])
        name = f"world/platform_{speed:g}"
        rec.log(f"{name}/path", rr.LineStrips3D([target], colors=[120, 120, 120]), static=True)
        for t, c in zip(times, target, strict=True):
            rec.set_time(TIMELINE, duration=float(t))
            yaw = float(scenario.yaw_rate) * float(t)
            rec.log(
                f"{name}/box",
                rr.Boxes3D(
                    centers=[c + lift],
                    half_sizes=[[length / 2, width / 2, height / 2]],
                    rotation_axis_angles=[rr.RotationAxisAngle(axis=[0, 0, 1], radians=yaw)],
                    colors=[200, 200, 200],
                ),
            )
        for method in config.methods:
            flown = paths[(method, speed)]
            entity = f"world/{method}_{speed:g}"
            color = colors.get(method, [0, 160, 0])
            rec.log(f"{entity}/flown", rr.LineStrips3D([flown], colors=color), static=True)
            for k in range(0, flown.shape[0], step):
                rec.set_time(TIMELINE, duration=float(k * dt))
                rec.log(f"{entity}/vehicle", rr.Points3D([flown[k]], colors=color, radii=0.15))
    rec.flush()
    rec.disconnect()
