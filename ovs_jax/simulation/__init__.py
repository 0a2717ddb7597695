"""The closed loop: MPC visual servoing in simulation (paper §III–IV).

:mod:`.loop` (the one closed-loop step every fidelity and controller runs, and the
trial record built from its rows), :mod:`.controllers` (MPC for OVS and PBVS, IBVS,
plan once and track), :mod:`.types` (options, scenario, records), :mod:`.mpc` (one
re-plan and one flown interval, pure and jittable), :mod:`.ideal` (ground-truth
features, whole batches jitted), :mod:`.rendered` (images, OpenCV, RANSAC;
:mod:`.measurement`: an image as the loop's measurement; :mod:`.servo`: the streaming
servo its OVS and PBVS frames are ticks of),
:mod:`.tracking` (plan once, then track), :mod:`.moving` and
:mod:`.moving_rendered` (the moving platform: a :class:`~.types.TrialScenario` whose
goal moves), :mod:`.replanner` (the prepared re-planner
for a caller's own loop), :mod:`.sensing` (the measurement errors of the ideal loop),
:mod:`.velocity` (flying the IBVS baseline's velocity commands), :mod:`.differentiable`
(a whole trial as a differentiable function of its parameters) and :mod:`.tuning`
(closed-loop tuning with a budget of trial evaluations).
"""

from . import controllers as controllers
from . import differentiable as differentiable
from . import ideal as ideal
from . import loop as loop
from . import measurement as measurement
from . import mpc as mpc
from . import rendered as rendered
from . import replanner as replanner
from . import sensing as sensing
from . import servo as servo
from . import tracking as tracking
from . import tuning as tuning
from . import types as types
from . import velocity as velocity
from .ideal import records_from_ideal as records_from_ideal
from .ideal import run_ideal_trials as run_ideal_trials
from .moving import MovingScenario as MovingScenario
from .mpc import ReplanInputs as ReplanInputs
from .rendered import run_rendered_trial as run_rendered_trial
from .replanner import Replanner as Replanner
from .sensing import SensorErrors as SensorErrors
from .tracking import run_tracking_trial as run_tracking_trial
from .types import MPCOptions as MPCOptions
from .types import ReplanEvent as ReplanEvent
from .types import Scenario as Scenario
from .types import TrialRecord as TrialRecord
from .types import TrialScenario as TrialScenario

__all__ = [
    "MPCOptions",
    "MovingScenario",
    "ReplanEvent",
    "ReplanInputs",
    "Replanner",
    "Scenario",
    "SensorErrors",
    "TrialRecord",
    "TrialScenario",
    "controllers",
    "differentiable",
    "ideal",
    "loop",
    "measurement",
    "mpc",
    "records_from_ideal",
    "rendered",
    "replanner",
    "run_ideal_trials",
    "run_rendered_trial",
    "run_tracking_trial",
    "sensing",
    "servo",
    "tracking",
    "tuning",
    "types",
    "velocity",
]
