"""Servoing laws that are not planners: the image-based (IBVS) baseline, :mod:`.ibvs`."""

from . import ibvs as ibvs
from .ibvs import IBVSGains as IBVSGains
from .ibvs import IBVSLimits as IBVSLimits
from .ibvs import ibvs_command as ibvs_command
from .ibvs import interaction_matrix as interaction_matrix
from .ibvs import normalized_goal_features as normalized_goal_features
from .ibvs import virtual_features as virtual_features

__all__ = [
    "IBVSGains",
    "IBVSLimits",
    "ibvs",
    "ibvs_command",
    "interaction_matrix",
    "normalized_goal_features",
    "virtual_features",
]
