"""One experiment description: :class:`SweepConfig`, what a sweep (and every level
of a study) flies — the scenario (the vehicle's fixed one or the moving platform),
controller and mode, fidelity, constraints, parameters (defaults or a tuned file),
seeds and final times or speeds — validated as a whole when it is built, so that
every combination is either applied (and recorded by :func:`sweep_settings` in
``results.json``) or refused before the first trial with a one-line error naming
the option.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import math

import jax

from ..perception.features import DETECTORS, check_max_features
from ..planning.constraint_io import constraint_to_dict
from ..planning.constraints import check_constraints, violated_at
from ..planning.field_of_view import FieldOfView
from ..simulation.moving import MovingScenario
from ..simulation.sensing import SensorErrors
from ..simulation.types import VEHICLES, MPCOptions, Scenario
from ..vehicles.protocol import check_vehicle_shapes
from .dispatch import check_workers
from .parameters import check_tuned_sweep, tuned_settings
from .scenarios import (
    MOVING_MEET_TIME,
    MOVING_MEET_TOLERANCE,
    MOVING_SPEEDS,
    default_final_times,
    moving_loop_options,
    moving_methods,
)

__all__ = [
    "DEFAULT_METHODS",
    "FIDELITIES",
    "FOV_CONSTRAINT",
    "FOV_METHOD",
    "METHODS",
    "MODES",
    "SCENARIOS",
    "SweepConfig",
    "check_scenario_constraints",
    "config_from_settings",
    "method_options",
    "moving_methods",
    "sweep_settings",
]

METHODS = ("ovs", "pbvs", "pbvs-fov", "ibvs")
"""OVS and PBVS (the planner with and without its image term), PBVS with a hard
field-of-view constraint (:data:`FOV_CONSTRAINT`) and the IBVS baseline (quadrotor,
MPC mode)."""
FOV_METHOD = "pbvs-fov"
"""PBVS whose every plan keeps features in view as a hard constraint: the paper's
question sharpened — is OVS's soft image term better than a hard visibility rule?"""
FOV_CONSTRAINT = FieldOfView(margin_px=10.0, min_features=16)
"""The constraint :data:`FOV_METHOD` adds to every plan, fixed before any of its
results: at least 16 of the planner's features (twice the failure rule's 8) at least
10 px (RANSAC's inlier threshold) inside the image, at every time of the plan."""


def method_options(options: MPCOptions, method: str) -> MPCOptions:
    """The loop options ``method`` flies with: ``options``, plus
    :data:`FOV_CONSTRAINT` among the constraints for :data:`FOV_METHOD`."""
    if method != FOV_METHOD:
        return options
    return options.replace(constraints=(*options.constraints, FOV_CONSTRAINT))


DEFAULT_METHODS = ("ovs", "pbvs")
FIDELITIES = ("rendered", "ideal")
MODES = ("mpc", "track")


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """What :func:`run_sweep` runs.

    Attributes:
      fidelity: ``"rendered"`` (images, OpenCV, RANSAC) or ``"ideal"`` (jitted,
        ground-truth landmark projections).
      mode: ``"mpc"`` (re-plan at 10 Hz, paper §III) or ``"track"`` (plan once,
        track with a velocity controller with position feedback, paper §IV).
      vehicle: ``"quadrotor"`` (the paper's scenario), ``"car"`` (the car scenario
        in the street scene, docs/design.md §10) or a user's vehicle
        ``"package.module:ClassName"`` (its ``sweep_scenario()``: start, goal, final
        times, scene; docs/vehicles.md).
      errors: the measurement errors of every trial
        (:class:`~ovs_jax.simulation.SensorErrors`: pixel and depth noise, a wrong
        camera calibration; default none).
      image_weight: OVS's image weight H (None: the vehicle's default).
      tuned: a tuned-parameters file (``ovs tune --closed-loop``;
        :mod:`ovs_jax.experiments.parameters`): its methods fly its weights and
        gains instead of the defaults (quadrotor, ideal fidelity, mpc mode).
      final_times: t_f values [s]; ``s_nom = |Δp| / t_f`` (None: the vehicle's
        seven, :data:`PAPER_FINAL_TIMES` or :data:`CAR_FINAL_TIMES`).
      methods: subset of :data:`METHODS` (``pbvs-fov``: PBVS with
        :data:`FOV_CONSTRAINT`; IBVS: quadrotor, mpc mode;
        :mod:`ovs_jax.servoing.ibvs`).
      seeds: number of force-noise seeds per (method, t_f) (seeds 0..n-1).
      scene: scene JSON path (None: the vehicle's packaged scene).
      detector, max_features: feature front end (rendered fidelity).
      options: :class:`~ovs_jax.MPCOptions` (None: the fidelity's defaults,
        :meth:`~ovs_jax.MPCOptions.for_fidelity`: the rendered loop re-plans to
        convergence, the ideal one with 2 real-time iterations).
      devices: ideal fidelity: 1, a count or ``"all"`` (shard trials over devices).
      batch_size: ideal fidelity: trials per jitted call (None: :data:`IDEAL_CHUNK`
        per device); results are written after each call.
      num_landmarks: goal-image landmarks (ground-truth error; ideal features).
      allow_paths: folders the scene's ``"file"`` textures may also come from
        (:func:`ovs_jax.load_scene`).
      workers: worker processes on this machine, each pinned to its own CPU (1: in
        this process). A trial's result depends only on its own seed, so it is the
        same whatever the number of workers.
      cluster: None, ``"local"`` (a Dask cluster of ``workers`` processes started
        here) or the address of a Dask scheduler (e.g. ``"tcp://10.0.0.5:8786"``);
        needs the ``cluster`` extra (:mod:`ovs_jax.experiments.dispatch`).
    """

    fidelity: str = "rendered"
    mode: str = "mpc"
    final_times: tuple[float, ...] | None = None
    methods: tuple[str, ...] = DEFAULT_METHODS
    seeds: int = 1
    scene: str | None = None
    detector: str = "sift"
    max_features: int | None = 1000
    options: MPCOptions | None = None
    devices: int | str = 1
    batch_size: int | None = None
    num_landmarks: int = 100
    allow_paths: tuple[str, ...] = ()
    workers: int = 1
    cluster: str | None = None
    vehicle: str = "quadrotor"
    errors: SensorErrors = dataclasses.field(default_factory=SensorErrors)
    image_weight: float | None = None
    tuned: str | None = None
    scenario: str = "paper"
    speeds: tuple[float, ...] | None = None
    yaw_rate: float = 0.0

    def __post_init__(self):
        if self.fidelity not in FIDELITIES:
            raise ValueError(f"fidelity must be one of {FIDELITIES}, got {self.fidelity!r}")
        if self.scenario not in SCENARIOS:
            raise ValueError(f"scenario must be one of {SCENARIOS}, got {self.scenario!r}")
        if self.scenario == "moving":
            self._check_moving()
        elif self.speeds is not None or self.yaw_rate != 0:
            raise ValueError(
                "speeds (--speeds) and yaw_rate (--yaw-rate) belong to the moving scenario "
                "(--scenario moving)"
            )
        if self.options is None:
            default = (
                moving_loop_options()
                if self.scenario == "moving"
                else MPCOptions.for_fidelity(self.fidelity)
            )
            object.__setattr__(self, "options", default)
        if self.vehicle not in VEHICLES:  # a bad --vehicle is a one-line error, here
            scenario = Scenario.for_vehicle(self.vehicle)
            vehicle = scenario.vehicle
            check_vehicle_shapes(
                vehicle, vehicle.default_weights(), vehicle.hover_start(scenario.start)
            )
        if self.final_times is None and self.scenario == "paper":
            object.__setattr__(self, "final_times", default_final_times(self.vehicle))
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        bad = [m for m in self.methods if m not in METHODS]
        if bad or not self.methods:
            raise ValueError(f"methods must be a non-empty subset of {METHODS}, got {self.methods}")
        if "ibvs" in self.methods and (self.vehicle != "quadrotor" or self.mode != "mpc"):
            raise ValueError(
                "ibvs runs for the quadrotor in mpc mode (a velocity command at every "
                f"frame), not for vehicle={self.vehicle!r}, mode={self.mode!r}"
            )
        if not isinstance(self.errors, SensorErrors):
            raise TypeError(
                f"errors must be an ovs_jax.SensorErrors, got {type(self.errors).__name__}"
            )
        if self.mode == "track" and self.errors != SensorErrors():
            raise ValueError("measurement errors are modelled in mpc mode, not in track mode")
        if self.image_weight is not None and not (
            math.isfinite(float(self.image_weight)) and float(self.image_weight) >= 0
        ):
            raise ValueError(f"image_weight must be finite and >= 0, got {self.image_weight}")
        if self.tuned is not None:
            check_tuned_sweep(self.tuned, self.vehicle, self.fidelity, self.mode, self.methods)
            object.__setattr__(self, "tuned", str(self.tuned))
        if self.final_times is not None:
            tfs = tuple(float(t) for t in self.final_times)
            if not tfs or not all(math.isfinite(t) and t > 0 for t in tfs):
                raise ValueError(f"final_times must be finite and > 0, got {self.final_times}")
            object.__setattr__(self, "final_times", tfs)
        object.__setattr__(self, "methods", tuple(self.methods))
        if int(self.seeds) < 1:
            raise ValueError(f"seeds must be >= 1, got {self.seeds}")
        if self.batch_size is not None and int(self.batch_size) < 1:
            raise ValueError(f"batch_size must be >= 1 or None, got {self.batch_size}")
        if self.detector not in DETECTORS:
            raise ValueError(f"detector must be one of {DETECTORS}, got {self.detector!r}")
        check_max_features(self.max_features)
        if self.fidelity == "ideal" and (self.detector, self.max_features) != ("sift", 1000):
            raise ValueError(
                "detector (--detector) and max_features (--max-features) choose the rendered "
                "fidelity's OpenCV front end; the ideal fidelity measures ground-truth "
                "landmarks"
            )
        if self.devices != "all" and (
            isinstance(self.devices, bool)
            or not isinstance(self.devices, int)
            or not 1 <= self.devices <= jax.device_count()
        ):
            raise ValueError(
                f"devices must be 'all' or a count in 1..{jax.device_count()} (the JAX "
                f"devices here), got {self.devices!r}"
            )
        if self.fidelity == "rendered" and (self.devices != 1 or self.batch_size is not None):
            raise ValueError(
                "devices (--devices) and batch_size (--batch-size) shape the ideal "
                "fidelity's jitted batches; rendered trials run one at a time (--workers)"
            )
        if int(self.num_landmarks) < 1:
            raise ValueError(f"num_landmarks must be >= 1, got {self.num_landmarks}")
        object.__setattr__(self, "allow_paths", tuple(str(p) for p in self.allow_paths))
        _, cluster = check_workers(self.workers, self.cluster)
        if cluster is not None and importlib.util.find_spec("distributed") is None:
            raise ValueError(
                "cluster needs Dask distributed, which is not installed: "
                "pip install 'ovs_jax[cluster]'"
            )
        object.__setattr__(self, "cluster", cluster)
        if self.scenario == "paper":
            check_scenario_constraints(
                self.options.constraints, Scenario.for_vehicle(self.vehicle), self.final_times
            )
            if self.options.constraints and set(self.methods) == {"ibvs"}:
                raise ValueError(
                    "constraints (--clearance, --control-bounds) bind plans, and ibvs flies "
                    "none (a velocity command at every frame): run a planning method too "
                    "or leave them out"
                )
        else:
            for speed in self.speeds:  # checks each speed's platform motion
                self.moving_scenario(speed)

    def _check_moving(self) -> None:
        """Refuse, in one line naming the option, what the moving scenario does not fly
        (its own vehicle, speeds, meeting time, weights and packaged scene)."""
        speeds = MOVING_SPEEDS if self.speeds is None else tuple(self.speeds)
        if not speeds or not all(math.isfinite(float(v)) and float(v) >= 0 for v in speeds):
            raise ValueError(f"speeds must be finite and >= 0, got {self.speeds}")
        object.__setattr__(self, "speeds", tuple(float(v) for v in speeds))
        if not math.isfinite(float(self.yaw_rate)):
            raise ValueError(f"yaw_rate must be finite, got {self.yaw_rate}")
        refusals = (  # (what, does it apply, why not)
            ("vehicle (--vehicle)", self.vehicle != "quadrotor", "it flies the quadrotor"),
            ("mode (--mode)", self.mode != "mpc", "it re-plans (mpc)"),
            (
                "tuned (--tuned)",
                self.tuned is not None,
                "tuned files hold the static scenario's parameters",
            ),
            (
                "final_times (--tf)",
                self.final_times is not None,
                "the platform is met at t_f = 4 s; sweep --speeds instead",
            ),
            (
                "image_weight",
                self.image_weight is not None,
                "it flies OVS at H = 0.001 and at the paper's H",
            ),
            (
                "scene (--scene) and allow_paths (--allow-path)",
                self.scene is not None or bool(self.allow_paths),
                "it flies its packaged road",
            ),
            (
                "devices (--devices) and batch_size (--batch-size)",
                self.devices != 1 or self.batch_size is not None,
                "one batch per speed and method",
            ),
            (
                "constraints (--clearance, --control-bounds)",
                self.options is not None and bool(self.options.constraints),
                "its loop plans without hard constraints",
            ),
            (
                "methods (--methods pbvs-fov)",
                FOV_METHOD in self.methods,
                "its loop plans without hard constraints",
            ),
        )
        for name, bad, why in refusals:
            if bad:
                raise ValueError(f"{name} does not apply to the moving scenario: {why}")

    def execution(self) -> dict:
        """How the trials run (recorded in ``results.json`` beside the settings; their
        results do not depend on it): workers, cluster, devices, batch size."""
        return {
            "workers": int(self.workers),
            "cluster": self.cluster,
            "devices": self.devices,
            "batch_size": self.batch_size,
        }

    def trials(self) -> list[tuple[str, float, int]]:
        """All (method, t_f, seed) of the sweep, in run order (the paper scenario's;
        the moving scenario's trials are (method, speed, seed):
        :meth:`moving_scenario`)."""
        if self.scenario == "moving":
            return [
                (m, v, s)
                for v in self.speeds
                for m in moving_methods(self.methods)
                for s in range(self.seeds)
            ]
        return [
            (m, t, s) for t in self.final_times for m in self.methods for s in range(self.seeds)
        ]

    def moving_scenario(self, speed: float) -> MovingScenario:
        """The moving scenario's :class:`~ovs_jax.simulation.moving.MovingScenario` at
        platform ``speed`` [m/s]: this sweep's yaw rate, met at
        :data:`~ovs_jax.experiments.scenarios.MOVING_MEET_TIME`, followed for the
        loop's ``margin``."""
        if self.scenario != "moving":
            raise ValueError("moving_scenario is the moving scenario's")
        return MovingScenario(
            speed=float(speed),
            yaw_rate=float(self.yaw_rate),
            meet_time=MOVING_MEET_TIME,
            follow_time=float(self.options.margin),
        )


SCENARIOS = ("paper", "moving")
"""The sweep's scenarios: the vehicle's fixed one (the paper's, the car's, a user's
``sweep_scenario()``) and the moving platform (docs/moving.md)."""


def check_scenario_constraints(constraints, scenario: Scenario, final_times) -> None:
    """Refuse, before any trial and without compiling anything, hard constraints that
    the scenario's vehicle cannot take (each constraint's ``check``) or that its start
    or goal position violates (the constraints with a host-side
    ``position_violation``: ``MinAltitude``, ``Cylinder``, ``Box``): no plan could
    meet them, the boundary conditions fix those points. What depends on a plan's
    controls or its measured features (``ControlBounds``, ``FieldOfView``) is
    checked by each solve (``optimize_trajectory`` refuses a violating start).

    Raises:
      ValueError: naming the constraint and why (``MinAltitude needs a vehicle with
        an altitude flat output``; ``MinAltitude is violated at the start by ...``).
    """
    if not constraints:
        return
    try:
        check_constraints(tuple(constraints), scenario.vehicle)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"constraints (--clearance, --control-bounds): {exc}") from None
    ends = (("start", scenario.start.position), ("goal", scenario.goal.position))
    for c in constraints:
        for end, position in ends:
            if (violated := violated_at((c,), position)) is not None:
                name, excess = violated
                raise ValueError(
                    f"constraints (--clearance, --control-bounds): {name} is violated at the "
                    f"{end} by {excess:.4g}: no plan can meet it, the {end} is fixed"
                )


def sweep_settings(config: SweepConfig) -> dict:
    """What a sweep's results depend on: its per-trial settings besides ``(method,
    t_f, seed)`` and its ``"plan"`` (methods, final times, seeds); a resumed
    ``results.json`` must have been written with the same. The moving scenario's:
    its speeds, yaw rate, methods (:func:`moving_methods`), seeds, meeting time,
    follow time (the loop's margin), meeting tolerance, fidelity, options, errors and
    the rendered front end."""
    if config.scenario == "moving":
        rendered = config.fidelity == "rendered"
        return {
            "scenario": "moving",
            "speeds": [float(v) for v in config.speeds],
            "yaw_rate": float(config.yaw_rate),
            "methods": list(moving_methods(config.methods)),
            "seeds": int(config.seeds),
            "meet_time": MOVING_MEET_TIME,
            "follow_time": float(config.options.margin),
            "meet_tolerance": MOVING_MEET_TOLERANCE,
            "fidelity": config.fidelity,
            "options": config.options.to_dict(),
            "errors": config.errors.as_dict(),
            "detector": config.detector if rendered else None,
            "max_features": config.max_features if rendered else None,
        }
    return {
        "vehicle": config.vehicle,
        "fidelity": config.fidelity,
        "mode": config.mode,
        "options": config.options.to_dict(),
        "scene": config.scene,
        "detector": config.detector if config.fidelity == "rendered" else None,
        "max_features": config.max_features if config.fidelity == "rendered" else None,
        "num_landmarks": config.num_landmarks,
        "allow_paths": list(config.allow_paths),
        "errors": config.errors.as_dict(),
        "image_weight": config.image_weight,
        **({} if config.tuned is None else tuned_settings(config.tuned)),
        **(
            {"method_constraints": {FOV_METHOD: [constraint_to_dict(FOV_CONSTRAINT)]}}
            if FOV_METHOD in config.methods
            else {}
        ),
        "plan": {
            "methods": list(config.methods),
            "final_times": list(config.final_times),
            "seeds": int(config.seeds),
        },
    }


def config_from_settings(settings: dict, **overrides) -> SweepConfig:
    """The :class:`SweepConfig` whose :func:`sweep_settings` are ``settings`` (a
    ``results.json``'s ``"settings"``), with ``overrides`` (e.g. ``final_times``,
    ``methods``, ``seeds``, ``workers``): to run again trials of a stored sweep."""
    s = dict(settings)
    if s.get("scenario") == "moving" or "speeds" in s:
        raise ValueError(
            "config_from_settings rebuilds a static scenario's sweep, not a moving one"
        )
    fields = dict(
        vehicle=s["vehicle"],
        fidelity=s["fidelity"],
        mode=s["mode"],
        options=MPCOptions.from_dict(s["options"]),
        scene=s["scene"],
        num_landmarks=s["num_landmarks"],
        allow_paths=tuple(s["allow_paths"]),
        errors=SensorErrors(**s["errors"]),
        image_weight=s["image_weight"],
        tuned=s.get("tuned"),
    )
    if s["fidelity"] == "rendered":
        fields.update(detector=s["detector"], max_features=s["max_features"])
    return SweepConfig(**{**fields, **overrides})
