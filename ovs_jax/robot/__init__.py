"""On a robot: the streaming servo (:class:`~ovs_jax.simulation.servo.Servo`, re-exported
here: camera frames and state estimates in, setpoints out, what the simulator's rendered
loop calls at every frame, with the vehicle in place of its flight;
:mod:`ovs_jax.planning.setpoints`: what to fly at a time, sampled from a plan),
a failsafe around it (:mod:`.failsafe`: hold, then land), recorded flights as ROS 2
bags (:mod:`.bags`; :mod:`.flights`: a rendered trial as a
flight, a replay's Rerun recording), camera sources for a flown servo (:mod:`.cameras`:
a bag or a frame folder played at its own rate) and
the conventions of autopilots and robot data next to this project's (:mod:`.frames`:
ENU↔NED world frames, FLU↔FRD body frames, in one place)."""

from ..planning.setpoints import Setpoint
from ..simulation.servo import Servo, ServoTick
from . import bags as bags
from . import cameras as cameras
from . import failsafe as failsafe
from . import flights as flights
from . import frames as frames
from .frames import (
    attitude_from_ned_frd,
    attitude_to_ned_frd,
    enu_to_ned,
    flu_to_frd,
    frd_to_flu,
    ned_to_enu,
    quaternion_from_rotation,
    rotation_from_quaternion,
    yaw_from_ned,
    yaw_to_ned,
)

__all__ = [
    "Servo",
    "ServoTick",
    "Setpoint",
    "attitude_from_ned_frd",
    "bags",
    "cameras",
    "failsafe",
    "flights",
    "attitude_to_ned_frd",
    "enu_to_ned",
    "flu_to_frd",
    "frames",
    "frd_to_flu",
    "ned_to_enu",
    "quaternion_from_rotation",
    "rotation_from_quaternion",
    "yaw_from_ned",
    "yaw_to_ned",
]
