"""What a sweep of each scenario flies by default: the final times and scenes of the
built-in vehicles, a user's vehicle's own ``sweep_scenario()``, and the moving
platform's speeds, meeting time, methods and weights."""

from __future__ import annotations

import dataclasses

from ..simulation.options import MPCOptions
from ..vehicles.base import SweepScenario
from ..vehicles.loading import load_vehicle
from ..world.scene import DEFAULT_SCENE, PACKAGED_SCENES, STREET_SCENE, packaged_scene_path

__all__ = [
    "MOVING_FOLLOW_TIME",
    "MOVING_IMAGE_WEIGHT",
    "MOVING_MEET_TIME",
    "MOVING_MEET_TOLERANCE",
    "MOVING_METHODS",
    "MOVING_METHOD_LABELS",
    "MOVING_MIN_HORIZON",
    "MOVING_SPEEDS",
    "moving_loop_options",
    "moving_methods",
    "moving_weights",
    "CAR_FINAL_TIMES",
    "PAPER_FINAL_TIMES",
    "TRACK_FINAL_TIMES",
    "VEHICLE_SCENES",
    "default_final_times",
    "sweep_scenario",
    "vehicle_scene_path",
    "with_image_weight",
]

PAPER_FINAL_TIMES = (4.0, 3.8, 3.6, 3.4, 3.2, 3.0, 2.8)
"""The seven t_f of the paper's Tables I–II [s]."""
TRACK_FINAL_TIMES = (6.0, 5.0, 4.0, 3.5)
"""The four t_f of the paper's Table III (§IV, plan once and track) [s]."""
CAR_FINAL_TIMES = (8.0, 7.0, 6.0, 5.0, 4.0, 3.5, 3.0)
"""The car sweep's seven t_f [s]: 1.0-2.75 m/s over the 8.2 m of its scenario."""
DEFAULT_FINAL_TIMES = {"quadrotor": PAPER_FINAL_TIMES, "car": CAR_FINAL_TIMES}
VEHICLE_SCENES = {"quadrotor": DEFAULT_SCENE, "car": STREET_SCENE}
"""The packaged scene of each vehicle's fixed scenario."""


def sweep_scenario(vehicle: str) -> SweepScenario:
    """The :class:`~ovs_jax.vehicles.SweepScenario` of a user's vehicle
    ``"package.module:ClassName"`` (:func:`~ovs_jax.vehicles.loading.load_vehicle`)."""
    spec = load_vehicle(vehicle).sweep_scenario()
    if not isinstance(spec, SweepScenario):
        raise ValueError(
            f"{vehicle}.sweep_scenario() must return an ovs_jax.vehicles.SweepScenario, got "
            f"{type(spec).__name__}"
        )
    return spec


def default_final_times(vehicle: str) -> tuple[float, ...]:
    """A vehicle's default final times: :data:`PAPER_FINAL_TIMES` (quadrotor),
    :data:`CAR_FINAL_TIMES` (car), or its ``sweep_scenario().final_times``."""
    if vehicle in DEFAULT_FINAL_TIMES:
        return DEFAULT_FINAL_TIMES[vehicle]
    return tuple(float(t) for t in sweep_scenario(vehicle).final_times)


def with_image_weight(weights, image: float):
    """``weights`` (a dataclass or NamedTuple with an ``image`` field) with H = ``image``."""
    if hasattr(weights, "_replace"):
        return weights._replace(image=image)
    return dataclasses.replace(weights, image=image)


def vehicle_scene_path(vehicle: str) -> str:
    """The scene file a sweep of ``vehicle`` flies in by default: a built-in vehicle's
    packaged scene, or the scene of a user's vehicle's ``sweep_scenario()`` (a packaged
    scene's name or a path)."""
    if vehicle in VEHICLE_SCENES:
        return str(packaged_scene_path(VEHICLE_SCENES[vehicle]))
    scene = sweep_scenario(vehicle).scene
    return str(packaged_scene_path(scene)) if scene in PACKAGED_SCENES else str(scene)


MOVING_SPEEDS = (0.5, 1.0, 2.0, 3.0)
"""The platform speeds of the moving-target sweep [m/s]."""
MOVING_MEET_TIME = 4.0
"""The moving-target sweep's t_f, when the plan meets the platform [s]."""
MOVING_FOLLOW_TIME = 2.0
"""How long the vehicle follows the platform after t_f [s]."""
MOVING_MEET_TOLERANCE = 0.10
"""The relative position error that counts as met (the time to meet) [m]."""
MOVING_MIN_HORIZON = 0.3
"""The re-planning horizon's floor for a moving target [s] (the static scenarios' is
1 s): the plans keep the meeting time until 0.3 s before it, so the end conditions
(the target's pose and velocity) hold at t_f; of 0.3, 0.6 and 1 s on the training
seeds the one with the smallest meeting errors (docs/design.md)."""
MOVING_IMAGE_WEIGHT = 0.001
"""OVS's image weight H in the moving-target scenario, tuned on training seeds
(``benchmarks/moving_image_weight.py``: seeds 100–115 at 1, 2 and 3 m/s; of 0.01,
0.003, 0.001 and 0.0003 the one that lost the platform in none of the 48 trials).
The paper's H = 0.01 flies as ``ovs_paper``."""
MOVING_METHODS = ("ovs", "ovs_paper", "pbvs", "ibvs")
"""The moving sweep's methods: OVS with :data:`MOVING_IMAGE_WEIGHT`, OVS with the
paper's weights (H = 0.01), PBVS (H = 0), IBVS with the target's velocity fed forward."""
MOVING_METHOD_LABELS = {
    "ovs": "OVS (H = 0.001)",
    "ovs_paper": "OVS (H = 0.01)",
    "pbvs": "PBVS",
    "ibvs": "IBVS + feedforward",
}
"""The moving sweep table's name of each method."""


def moving_loop_options(**changes) -> MPCOptions:
    """The moving scenario's loop options: the defaults with the horizon floor
    :data:`MOVING_MIN_HORIZON`, the trial running :data:`MOVING_FOLLOW_TIME` past t_f
    (``margin``: the follow time of its trials), and ``changes``."""
    return MPCOptions(
        **{"min_horizon": MOVING_MIN_HORIZON, "margin": MOVING_FOLLOW_TIME, **changes}
    )


def moving_weights(vehicle) -> dict:
    """Each moving-sweep method's cost weights for ``vehicle``: OVS with
    :data:`MOVING_IMAGE_WEIGHT`, ``ovs_paper`` the defaults, PBVS with H = 0, IBVS
    the defaults (unused: the batch's signature)."""
    base = vehicle.default_weights()
    return {
        "ovs": with_image_weight(base, MOVING_IMAGE_WEIGHT),
        "ovs_paper": base,
        "pbvs": with_image_weight(base, 0.0),
        "ibvs": base,
    }


def moving_methods(methods) -> tuple:
    """The moving sweep's methods for ``methods``: ``ovs`` flies OVS with the
    scenario's tuned H and with the paper's (``ovs_paper``)."""
    out = []
    for m in methods:
        out += ["ovs", "ovs_paper"] if m == "ovs" else [m]
    return tuple(out)
