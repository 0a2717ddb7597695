"""What a sweep of each vehicle flies by default: the final times and scenes of the
built-in vehicles, and a user's vehicle's own ``sweep_scenario()``."""

from __future__ import annotations

import dataclasses

from ..vehicles.base import SweepScenario
from ..vehicles.loading import load_vehicle
from ..world.scene import DEFAULT_SCENE, PACKAGED_SCENES, STREET_SCENE, packaged_scene_path

__all__ = [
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
