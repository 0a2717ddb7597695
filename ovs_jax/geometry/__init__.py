"""Geometry: rotations (:mod:`.rotations`) and the pinhole camera (:mod:`.camera`)."""

from . import camera as camera
from . import rotations as rotations
from .camera import Camera as Camera
from .camera import Projection as Projection
from .camera import back_project as back_project
from .camera import project_points as project_points
from .rotations import rotation_from_rpy as rotation_from_rpy
from .rotations import yaw_rotation as yaw_rotation

__all__ = [
    "Camera",
    "Projection",
    "back_project",
    "camera",
    "project_points",
    "rotation_from_rpy",
    "rotations",
    "yaw_rotation",
]
