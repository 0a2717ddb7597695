"""Tuned parameter sets as files (an edge module: file I/O).

A tuned-parameters file (``parameters.json``, written by ``ovs tune --closed-loop``,
:mod:`ovs_jax.experiments.closed_loop`) holds, per method, what that method flies:
the MPC's cost weights (OVS, PBVS) or the IBVS gains, next to how they were tuned. A
sweep or a study flies them with ``--tuned FILE`` (:class:`~ovs_jax.experiments.SweepConfig`
``tuned``); the defaults (``Weights()``, ``IBVSGains()``) are never changed by it.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from ..servoing.ibvs import IBVSGains
from ..vehicles.quadrotor.weights import Weights

__all__ = [
    "PARAMETERS_VERSION",
    "check_tuned_sweep",
    "load_parameters",
    "parameters_from_dict",
    "parameters_to_dict",
    "save_parameters",
    "tuned_settings",
]

PARAMETERS_VERSION = 1
"""The format of a tuned-parameters file."""


def _values(obj) -> dict:
    return {
        f.name: np.asarray(getattr(obj, f.name), float).tolist() for f in dataclasses.fields(obj)
    }


def parameters_to_dict(methods: dict) -> dict:
    """``{method: Weights or IBVSGains}`` as JSON-able ``{method: {"weights": {...}}}``
    or ``{method: {"gains": {...}}}`` (every field's values)."""
    out = {}
    for method, value in methods.items():
        if isinstance(value, IBVSGains):
            out[method] = {"gains": _values(value)}
        elif isinstance(value, Weights):
            out[method] = {"weights": _values(value)}
        else:
            raise TypeError(
                f"{method}: tuned parameters are Weights or IBVSGains, got {type(value).__name__}"
            )
    return out


def save_parameters(path, methods: dict, tuning: dict) -> Path:
    """Write ``methods`` (:func:`parameters_to_dict`) and ``tuning`` (how they were
    obtained: objective, budget, seeds, histories) to ``path`` as JSON."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = {
        "version": PARAMETERS_VERSION,
        "methods": parameters_to_dict(methods),
        "tuning": tuning,
    }
    path.write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n")
    return path


def load_parameters(path) -> dict:
    """``{method: Weights or IBVSGains}`` of a tuned-parameters file (checked: the
    constructors refuse negative or non-finite values).

    Raises:
      FileNotFoundError, ValueError: no such file, or one that is not a version-1
        tuned-parameters file.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no tuned-parameters file at {path}")
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not JSON: {e}") from None
    if not isinstance(doc, dict) or doc.get("version") != PARAMETERS_VERSION:
        raise ValueError(f"{path} is not a version-{PARAMETERS_VERSION} tuned-parameters file")
    return parameters_from_dict(doc.get("methods", {}), str(path))


def parameters_from_dict(methods: dict, where: str = "parameters") -> dict:
    """Inverse of :func:`parameters_to_dict` (checked by the constructors)."""
    out = {}
    for method, entry in methods.items():
        if "gains" in entry:
            out[method] = IBVSGains(**entry["gains"])
        elif "weights" in entry:
            out[method] = Weights(**{k: np.asarray(v) for k, v in entry["weights"].items()})
        else:
            raise ValueError(f"{where}: method {method!r} has neither weights nor gains")
    return out


def check_tuned_sweep(path, vehicle: str, fidelity: str, mode: str) -> None:
    """Raise unless a sweep of ``vehicle``, ``fidelity`` and ``mode`` can fly the tuned
    parameters of ``path`` (the quadrotor's ideal mpc sweep) and the file loads."""
    if (vehicle, fidelity, mode) != ("quadrotor", "ideal", "mpc"):
        raise ValueError(
            "tuned parameters fly the quadrotor's ideal mpc sweep, not "
            f"vehicle={vehicle!r}, fidelity={fidelity!r}, mode={mode!r}"
        )
    load_parameters(path)


def tuned_settings(path) -> dict:
    """What a sweep's settings record of the tuned parameters it flies: the file and
    its values (``results.json`` keeps them even if the file changes)."""
    return {"tuned": str(path), "tuned_parameters": parameters_to_dict(load_parameters(path))}
