"""The kinematic car with a forward camera (a second flat vehicle).

:class:`Car` implements :class:`~ovs_jax.vehicles.FlatVehicle`: flat outputs the
rear-axle position (x, y), controls (speed, steering angle); :mod:`.flatness` holds
the maps and the rest-to-rest boundary conditions (docs/design.md §10).
"""

from . import flatness as flatness
from .vehicle import Car as Car
from .vehicle import CarControls as CarControls
from .vehicle import CarStart as CarStart
from .vehicle import CarTrackingGains as CarTrackingGains
from .vehicle import CarWeights as CarWeights

__all__ = ["Car", "CarControls", "CarStart", "CarTrackingGains", "CarWeights", "flatness"]
