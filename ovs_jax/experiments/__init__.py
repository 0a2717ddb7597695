"""Experiments: the speed sweep of the paper's Tables I–III (:mod:`.sweep`), its
results on disk (:mod:`.results`), tables and figures (:mod:`.figures`), Rerun
recordings (:mod:`.recording`) and the canonical image-free problems
(:mod:`.problems`)."""

from . import figures as figures
from . import problems as problems
from . import recording as recording
from . import results as results
from . import sweep as sweep
from .recording import SweepRecorder as SweepRecorder
from .sweep import SweepConfig as SweepConfig
from .sweep import run_sweep as run_sweep

__all__ = [
    "SweepConfig",
    "SweepRecorder",
    "figures",
    "problems",
    "recording",
    "results",
    "run_sweep",
    "sweep",
]
