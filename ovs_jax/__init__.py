"""ovs_jax: optimal visual servoing for differentially flat vehicles, in JAX.

After Sheckells, Garimella & Kobilarov, "Optimal Visual Servoing for
Differentially Flat Underactuated Systems", IROS 2016. See README.md for the API.
"""

from ._bezier import BezierSpec as BezierSpec
from ._bezier import basis_matrix as basis_matrix
from ._bezier import bernstein as bernstein
from ._bezier import boundary_values as boundary_values
from ._bezier import control_points as control_points
from ._bezier import evaluate as evaluate_bezier
from ._bezier import fit_weights as fit_weights
from ._bezier import particular_solution as particular_solution
from ._camera import Camera as Camera
from ._camera import Projection as Projection
from ._camera import back_project as back_project
from ._camera import body_to_camera_rotation as body_to_camera_rotation
from ._camera import in_view as in_view
from ._camera import project_points as project_points
from ._camera import world_to_camera as world_to_camera
from ._quadrotor import QuadrotorParams as QuadrotorParams
from ._quadrotor import State as State
from ._quadrotor import dynamics as dynamics
from ._quadrotor import flat_to_controls as flat_to_controls
from ._quadrotor import flat_to_state as flat_to_state
from ._quadrotor import flat_to_state_and_controls as flat_to_state_and_controls
from ._quadrotor import integrate as integrate
from ._quadrotor import rk4_step as rk4_step
from ._quadrotor import rotation_from_flat as rotation_from_flat
from ._quadrotor import state_to_flat as state_to_flat
from ._rotations import rotation_from_rpy as rotation_from_rpy
from ._rotations import yaw_rotation as yaw_rotation

__version__ = "0.1.0"
from ._closed_loop import Landmarks as Landmarks
from ._closed_loop import MPCOptions as MPCOptions
from ._closed_loop import Renderer as Renderer
from ._closed_loop import ReplanEvent as ReplanEvent
from ._closed_loop import Scenario as Scenario
from ._closed_loop import TrialRecord as TrialRecord
from ._closed_loop import goal_landmarks as goal_landmarks
from ._closed_loop import records_from_ideal as records_from_ideal
from ._closed_loop import run_ideal_trials as run_ideal_trials
from ._closed_loop import run_rendered_trial as run_rendered_trial
from ._cost import Weights as Weights
from ._goal_pose import GoalPose as GoalPose
from ._goal_pose import GoalPoseStatus as GoalPoseStatus
from ._goal_pose import estimate_goal_pose as estimate_goal_pose
from ._pnp import PnPResult as PnPResult
from ._pnp import PnPStatus as PnPStatus
from ._pnp import solve_pnp_4dof as solve_pnp_4dof
from ._recording import SweepRecorder as SweepRecorder
from ._recording import recorded_entities as recorded_entities
from ._render import Render as Render
from ._render import SceneArrays as SceneArrays
from ._render import render as render
from ._render import scene_arrays as scene_arrays
from ._research import FreeTimeResult as FreeTimeResult
from ._research import TuneResult as TuneResult
from ._research import optimize_final_time as optimize_final_time
from ._research import tune_weights as tune_weights
from ._research import tuning_objective as tuning_objective
from ._runtime import limit_cpu_cores as limit_cpu_cores
from ._scene import Scene as Scene
from ._scene import SceneError as SceneError
from ._scene import load_scene as load_scene
from ._solver import SolverInfo as SolverInfo
from ._solver import SolverStatus as SolverStatus
from ._sweep import SweepConfig as SweepConfig
from ._sweep import run_sweep as run_sweep
from ._tracking import TrackingGains as TrackingGains
from ._tracking import run_tracking_trial as run_tracking_trial
from ._trajectory import HoverGoal as HoverGoal
from ._trajectory import Trajectory as Trajectory
from ._trajectory import optimize_trajectory as optimize_trajectory
from ._vision import FeatureMatches as FeatureMatches
from ._vision import ImageFeatures as ImageFeatures
from ._vision import backproject_depth as backproject_depth
from ._vision import describe_image as describe_image
from ._vision import match_features as match_features
from ._vision import to_gray_uint8 as to_gray_uint8
