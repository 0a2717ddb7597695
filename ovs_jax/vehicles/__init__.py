"""Vehicles: the flat-vehicle protocol the planner and the closed loop use, the
rigid-body state and goal types, and the two vehicles that implement the protocol:
the quadrotor and the kinematic car."""

from . import car as car
from . import quadrotor as quadrotor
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
    "GoalBoundary",
    "HoverGoal",
    "Quadrotor",
    "State",
    "StartDerivatives",
    "Weights",
    "car",
    "default_vehicle",
    "quadrotor",
]
