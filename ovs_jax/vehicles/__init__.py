"""Vehicles: the flat-vehicle protocol the planner and the closed loop use, a base
class with its defaults for a new vehicle, the rigid-body state and goal types, and
the two vehicles that implement the protocol: the quadrotor and the kinematic car."""

from . import base as base
from . import car as car
from . import quadrotor as quadrotor
from .base import FlatVehicleBase as FlatVehicleBase
from .base import SweepScenario as SweepScenario
from .car import Car as Car
from .car import CarWeights as CarWeights
from .defaults import default_vehicle as default_vehicle
from .protocol import CostRowStructure as CostRowStructure
from .protocol import FlatVehicle as FlatVehicle
from .protocol import GoalBoundary as GoalBoundary
from .quadrotor import Quadrotor as Quadrotor
from .quadrotor import StartDerivatives as StartDerivatives
from .quadrotor import Weights as Weights
from .state import HoverGoal as HoverGoal
from .state import State as State

__all__ = [
    "Car",
    "CarWeights",
    "CostRowStructure",
    "FlatVehicle",
    "FlatVehicleBase",
    "GoalBoundary",
    "HoverGoal",
    "Quadrotor",
    "State",
    "StartDerivatives",
    "SweepScenario",
    "Weights",
    "base",
    "car",
    "default_vehicle",
    "quadrotor",
]
