"""Experiments: the speed sweep of the paper's Tables I–III (:mod:`.sweep`), its
results on disk (:mod:`.results`), its tasks on workers or a cluster
(:mod:`.dispatch`), tables and figures (:mod:`.figures`), Rerun recordings
(:mod:`.recording`), the Monte Carlo studies of noise, calibration and the
effort–visibility trade-off (:mod:`.studies`), the committed result folders and the
command that regenerates them (:mod:`.committed`, :mod:`.provenance`), the canonical
image-free problems (:mod:`.problems`) and the lane change shared with python-control
(:mod:`.parity`).

The submodules load on first use (PEP 562), so that a sweep's worker process that
only needs :mod:`.dispatch` or :mod:`.results` starts without importing JAX.
"""

import importlib
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # for type checkers and IDEs
    from . import committed as committed
    from . import dispatch as dispatch
    from . import figures as figures
    from . import parity as parity
    from . import problems as problems
    from . import progress as progress
    from . import provenance as provenance
    from . import recording as recording
    from . import results as results
    from . import scenarios as scenarios
    from . import studies as studies
    from . import sweep as sweep
    from .recording import SweepRecorder as SweepRecorder
    from .studies import run_study as run_study
    from .sweep import SweepConfig as SweepConfig
    from .sweep import run_sweep as run_sweep

_MODULES = frozenset(
    [
        "committed",
        "dispatch",
        "figures",
        "parity",
        "problems",
        "progress",
        "provenance",
        "recording",
        "results",
        "scenarios",
        "studies",
        "sweep",
    ]
)
_NAMES = {
    "SweepConfig": "sweep",
    "SweepRecorder": "recording",
    "run_study": "studies",
    "run_sweep": "sweep",
}


def __getattr__(name: str):
    if name in _MODULES:
        value = importlib.import_module(f".{name}", __name__)
    elif name in _NAMES:
        value = getattr(importlib.import_module(f".{_NAMES[name]}", __name__), name)
    else:
        raise AttributeError(f"module 'ovs_jax.experiments' has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))


__all__ = [
    "SweepConfig",
    "SweepRecorder",
    "dispatch",
    "figures",
    "parity",
    "problems",
    "recording",
    "results",
    "run_study",
    "run_sweep",
    "studies",
    "sweep",
]
