"""Planning: Bézier flat outputs, the planning problem, the OVS cost, the structured
Gauss–Newton solver, implicit differentiation and the :func:`optimize_trajectory`
entry point (paper §II-B–D)."""

from . import augmented as augmented
from . import bezier as bezier
from . import constraints as constraints
from . import cost as cost
from . import dense_check as dense_check
from . import discretization as discretization
from . import field_of_view as field_of_view
from . import implicit as implicit
from . import least_squares as least_squares
from . import optimize as optimize
from . import research as research
from . import solver as solver
from .augmented import Multipliers as Multipliers
from .constraints import Box as Box
from .constraints import ConstraintOptions as ConstraintOptions
from .constraints import ConstraintSample as ConstraintSample
from .constraints import ControlBounds as ControlBounds
from .constraints import Cylinder as Cylinder
from .constraints import HashableConstraint as HashableConstraint
from .constraints import MinAltitude as MinAltitude
from .field_of_view import FieldOfView as FieldOfView
from .least_squares import LeastSquaresProblem as LeastSquaresProblem
from .least_squares import least_squares_problem as least_squares_problem
from .optimize import optimize_trajectory as optimize_trajectory
from .problem import Features as Features
from .problem import PlannerConfig as PlannerConfig
from .problem import PlanningProblem as PlanningProblem
from .problem import WarmStart as WarmStart
from .research import optimize_final_time as optimize_final_time
from .research import tune_weights as tune_weights
from .solver import SolverInfo as SolverInfo
from .solver import SolverOptions as SolverOptions
from .solver import SolverStatus as SolverStatus
from .trajectory import Trajectory as Trajectory

__all__ = [
    "Box",
    "ConstraintOptions",
    "ConstraintSample",
    "ControlBounds",
    "Cylinder",
    "Features",
    "FieldOfView",
    "HashableConstraint",
    "MinAltitude",
    "Multipliers",
    "LeastSquaresProblem",
    "PlannerConfig",
    "PlanningProblem",
    "SolverInfo",
    "SolverOptions",
    "SolverStatus",
    "Trajectory",
    "WarmStart",
    "augmented",
    "bezier",
    "constraints",
    "cost",
    "dense_check",
    "discretization",
    "field_of_view",
    "implicit",
    "least_squares",
    "least_squares_problem",
    "optimize",
    "optimize_final_time",
    "optimize_trajectory",
    "research",
    "solver",
    "tune_weights",
]
