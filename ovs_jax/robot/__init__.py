"""On a robot: the conventions of autopilots and robot data next to this project's
(:mod:`.frames`: ENU↔NED world frames, FLU↔FRD body frames, in one place)."""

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
    "attitude_from_ned_frd",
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
