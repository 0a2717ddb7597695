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
from .results import write_json_atomic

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


def save_parameters(path, methods: dict, tuning: dict, settings: dict | None = None) -> Path:
    """Write ``methods`` (:func:`parameters_to_dict`), ``tuning`` (how they were
    obtained: objective, budget, seeds, histories) and the run's ``settings`` (what a
    resumed run must share; :mod:`.folders`) to ``path`` as JSON, atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = {
        "version": PARAMETERS_VERSION,
        "kind": "tuning",
        "methods": parameters_to_dict(methods),
        "tuning": tuning,
        **({} if settings is None else {"settings": settings}),
    }
    write_json_atomic(path, doc)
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
    if "methods" not in doc:
        raise ValueError(f'{path}: a tuned-parameters file without "methods"')
    return parameters_from_dict(doc["methods"], str(path))


def parameters_from_dict(methods: dict, where: str = "parameters") -> dict:
    """Inverse of :func:`parameters_to_dict` (checked by the constructors).

    Raises:
      ValueError: ``methods`` is not ``{method: {"weights": {...}}}`` or
        ``{method: {"gains": {...}}}``, names an unknown field, or holds a value the
        constructors refuse (one line naming the method)."""
    if not isinstance(methods, dict):
        raise ValueError(
            f'{where}: "methods" must be an object {{method: {{"weights"|"gains": {{...}}}}}}, '
            f"got a JSON {type(methods).__name__}"
        )
    out = {}
    for method, entry in methods.items():
        kind = next(
            (k for k in ("gains", "weights") if isinstance(entry, dict) and k in entry), None
        )
        if kind is None or not isinstance(entry[kind], dict):
            raise ValueError(f"{where}: method {method!r} has neither weights nor gains")
        try:
            if kind == "gains":
                out[method] = IBVSGains(**entry["gains"])
            else:
                out[method] = Weights(**{k: np.asarray(v) for k, v in entry["weights"].items()})
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{where}: method {method!r}: bad {kind} ({exc})") from None
        if method != "ibvs" and kind != "weights" or method == "ibvs" and kind != "gains":
            want = "gains" if method == "ibvs" else "weights"
            raise ValueError(f"{where}: method {method!r} needs {want}, the file holds {kind}")
    return out


def check_tuned_sweep(path, vehicle: str, fidelity: str, mode: str, methods=()) -> None:
    """Raise unless a sweep of ``vehicle``, ``fidelity`` and ``mode`` can fly the tuned
    parameters of ``path`` (the quadrotor's ideal mpc sweep), the file loads, was
    tuned for that vehicle, and holds an entry for every method in ``methods`` (a
    method without one would fly its defaults unannounced)."""
    if (vehicle, fidelity, mode) != ("quadrotor", "ideal", "mpc"):
        raise ValueError(
            "--tuned parameters fly the quadrotor's ideal mpc sweep, not "
            f"vehicle={vehicle!r}, fidelity={fidelity!r}, mode={mode!r}"
        )
    tuned = load_parameters(path)
    doc = json.loads(Path(path).read_text())
    tuned_vehicle = (doc.get("tuning") or {}).get("vehicle", "quadrotor")
    if tuned_vehicle != vehicle:
        raise ValueError(f"--tuned {path}: tuned for vehicle {tuned_vehicle!r}, not {vehicle!r}")
    missing = [m for m in methods if m not in tuned]
    if missing:
        raise ValueError(
            f"--tuned {path}: no tuned parameters for {', '.join(missing)} (it holds "
            f"{', '.join(tuned) or 'none'}); fly those methods without --tuned or tune them"
        )


def tuned_settings(path) -> dict:
    """What a sweep's settings record of the tuned parameters it flies: the file and
    its values (``results.json`` keeps them even if the file changes)."""
    return {"tuned": str(path), "tuned_parameters": parameters_to_dict(load_parameters(path))}
