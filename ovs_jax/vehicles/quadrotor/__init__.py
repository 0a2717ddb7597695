"""The quadrotor with a body-fixed camera (the paper's vehicle).

:class:`Quadrotor` implements :class:`~ovs_jax.vehicles.FlatVehicle`; the modules
hold its pieces: :mod:`.flatness` (flat outputs ↔ state and controls),
:mod:`.dynamics` (rigid-body dynamics, RK4), :mod:`.cost_rows` and :mod:`.weights`
(its rows of the OVS cost), :mod:`.tracking` (a geometric tracking controller).
"""

from . import cost_rows as cost_rows
from . import dynamics as dynamics
from . import flatness as flatness
from . import tracking as tracking
from .dynamics import integrate as integrate
from .dynamics import rk4_step as rk4_step
from .flatness import flat_to_controls as flat_to_controls
from .flatness import flat_to_state as flat_to_state
from .flatness import flat_to_state_and_controls as flat_to_state_and_controls
from .flatness import rotation_from_flat as rotation_from_flat
from .flatness import state_to_flat as state_to_flat
from .tracking import TrackingGains as TrackingGains
from .vehicle import Quadrotor as Quadrotor
from .vehicle import QuadrotorControls as QuadrotorControls
from .vehicle import StartDerivatives as StartDerivatives
from .weights import Weights as Weights

__all__ = [
    "Quadrotor",
    "QuadrotorControls",
    "StartDerivatives",
    "TrackingGains",
    "Weights",
    "cost_rows",
    "dynamics",
    "flat_to_controls",
    "flat_to_state",
    "flat_to_state_and_controls",
    "flatness",
    "integrate",
    "rk4_step",
    "rotation_from_flat",
    "state_to_flat",
    "tracking",
]
