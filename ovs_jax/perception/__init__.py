"""Perception: OpenCV features and matching (:mod:`.features`), the 4-DoF upright PnP
with RANSAC (:mod:`.pnp`), the goal pose from images (:mod:`.goal_pose`) and the
goal-image landmarks (:mod:`.landmarks`) (paper §II-A), and a moving target's
constant-turn Kalman filter (:mod:`.target_filter`)."""

from . import features as features
from . import goal_pose as goal_pose
from . import landmarks as landmarks
from . import pnp as pnp
from . import target_filter as target_filter
from .features import FeatureMatches as FeatureMatches
from .features import ImageFeatures as ImageFeatures
from .features import describe_image as describe_image
from .features import match_features as match_features
from .goal_pose import GoalPose as GoalPose
from .goal_pose import GoalPoseStatus as GoalPoseStatus
from .goal_pose import estimate_goal_pose as estimate_goal_pose
from .landmarks import Landmarks as Landmarks
from .landmarks import goal_landmarks as goal_landmarks
from .pnp import PnPResult as PnPResult
from .pnp import PnPStatus as PnPStatus
from .pnp import solve_pnp_4dof as solve_pnp_4dof
from .target_filter import ConstantTurnFilter as ConstantTurnFilter
from .target_filter import TargetEstimate as TargetEstimate

__all__ = [
    "ConstantTurnFilter",
    "FeatureMatches",
    "GoalPose",
    "GoalPoseStatus",
    "ImageFeatures",
    "Landmarks",
    "PnPResult",
    "PnPStatus",
    "describe_image",
    "estimate_goal_pose",
    "features",
    "goal_landmarks",
    "goal_pose",
    "landmarks",
    "match_features",
    "pnp",
    "solve_pnp_4dof",
    "TargetEstimate",
    "target_filter",
]
