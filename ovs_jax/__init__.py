"""ovs_jax: optimal visual servoing for differentially flat vehicles, in JAX.

After Sheckells, Garimella & Kobilarov, "Optimal Visual Servoing for
Differentially Flat Underactuated Systems", IROS 2016.

The main jobs are at the top level; the pipeline stages are namespaces, each
depending only on the ones before it:
:mod:`~ovs_jax.geometry` → :mod:`~ovs_jax.vehicles` → :mod:`~ovs_jax.planning`,
:mod:`~ovs_jax.perception`, :mod:`~ovs_jax.world`, :mod:`~ovs_jax.servoing` →
:mod:`~ovs_jax.simulation` →
:mod:`~ovs_jax.experiments`; :mod:`~ovs_jax.robot` holds the frame conventions of
autopilots.
"""

import importlib
from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as _version
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # for type checkers and IDEs; at run time the names load on first use
    from . import experiments as experiments
    from . import geometry as geometry
    from . import perception as perception
    from . import planning as planning
    from . import robot as robot
    from . import servoing as servoing
    from . import simulation as simulation
    from . import vehicles as vehicles
    from . import world as world
    from .experiments import SweepConfig as SweepConfig
    from .experiments import run_study as run_study
    from .experiments import run_sweep as run_sweep
    from .geometry import Camera as Camera
    from .perception import GoalPose as GoalPose
    from .perception import estimate_goal_pose as estimate_goal_pose
    from .planning import PlanningProblem as PlanningProblem
    from .planning import SolverStatus as SolverStatus
    from .planning import Trajectory as Trajectory
    from .planning import optimize_trajectory as optimize_trajectory
    from .runtime import limit_cpu_cores as limit_cpu_cores
    from .simulation import MPCOptions as MPCOptions
    from .simulation import Scenario as Scenario
    from .simulation import SensorErrors as SensorErrors
    from .vehicles import Car as Car
    from .vehicles import CarWeights as CarWeights
    from .vehicles import HoverGoal as HoverGoal
    from .vehicles import Quadrotor as Quadrotor
    from .vehicles import State as State
    from .vehicles import Weights as Weights
    from .world import SceneError as SceneError
    from .world import load_scene as load_scene

_STAGES = frozenset(
    [
        "experiments",
        "geometry",
        "perception",
        "planning",
        "robot",
        "servoing",
        "simulation",
        "vehicles",
        "world",
    ]
)
_NAMES = {
    "SweepConfig": "experiments",
    "run_study": "experiments",
    "run_sweep": "experiments",
    "Camera": "geometry",
    "GoalPose": "perception",
    "estimate_goal_pose": "perception",
    "PlanningProblem": "planning",
    "SolverStatus": "planning",
    "Trajectory": "planning",
    "optimize_trajectory": "planning",
    "limit_cpu_cores": "runtime",
    "MPCOptions": "simulation",
    "Scenario": "simulation",
    "Servo": "robot",
    "SensorErrors": "simulation",
    "Car": "vehicles",
    "CarWeights": "vehicles",
    "HoverGoal": "vehicles",
    "Quadrotor": "vehicles",
    "State": "vehicles",
    "Weights": "vehicles",
    "SceneError": "world",
    "load_scene": "world",
}
"""Top-level name → the module it comes from (loaded on first use, PEP 562): a bare
``import ovs_jax`` (and the ``ovs`` command line) starts without importing JAX."""


def __getattr__(name: str):
    if name in _STAGES:
        module = importlib.import_module(f".{name}", __name__)
    elif name in _NAMES:
        module = getattr(importlib.import_module(f".{_NAMES[name]}", __name__), name)
    else:
        raise AttributeError(f"module 'ovs_jax' has no attribute {name!r}")
    globals()[name] = module
    return module


def __dir__():
    return sorted(set(globals()) | set(__all__))


try:
    __version__ = _version("ovs_jax")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0+unknown"

__all__ = [
    "Camera",
    "Car",
    "CarWeights",
    "GoalPose",
    "HoverGoal",
    "MPCOptions",
    "PlanningProblem",
    "Quadrotor",
    "Scenario",
    "SceneError",
    "Servo",
    "SensorErrors",
    "SolverStatus",
    "State",
    "SweepConfig",
    "Trajectory",
    "Weights",
    "__version__",
    "estimate_goal_pose",
    "experiments",
    "geometry",
    "limit_cpu_cores",
    "load_scene",
    "optimize_trajectory",
    "perception",
    "planning",
    "robot",
    "run_study",
    "run_sweep",
    "servoing",
    "simulation",
    "vehicles",
    "world",
]
