"""On a robot: the streaming servo (:mod:`.servo`: camera frames and state estimates
in, setpoints out, the simulator's loop with the vehicle in place of its flight;
:mod:`.setpoints`: what to fly at a time, sampled from a plan),
a failsafe around it (:mod:`.failsafe`: hold, then land), recorded flights as ROS 2
bags (:mod:`.bags`; :mod:`.flights`: a rendered trial as a
flight, a replay's Rerun recording), camera sources for a flown servo (:mod:`.cameras`:
a bag or a frame folder played at its own rate) and
the conventions of autopilots and robot data next to this project's (:mod:`.frames`:
ENU↔NED world frames, FLU↔FRD body frames, in one place)."""

from . import bags as bags
from . import cameras as cameras
from . import failsafe as failsafe
from . import flights as flights
from . import frames as frames
from . import servo as servo
from . import setpoints as setpoints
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
from .servo import Servo, ServoTick
from .setpoints import Setpoint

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
    "servo",
    "setpoints",
    "yaw_from_ned",
    "yaw_to_ned",
]
