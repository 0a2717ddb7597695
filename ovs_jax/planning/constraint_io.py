"""Constraints as JSON (``results.json``'s settings): :func:`constraint_to_dict` and
:func:`constraint_from_dict`."""

from __future__ import annotations

import dataclasses
import importlib

import numpy as np

from .constraints import Box, ControlBounds, Cylinder, MinAltitude
from .field_of_view import FieldOfView

__all__ = ["BUILT_IN", "constraint_from_dict", "constraint_to_dict"]

BUILT_IN = (MinAltitude, Cylinder, Box, FieldOfView, ControlBounds)


def constraint_to_dict(constraint) -> dict:
    """A JSON-able description of a constraint: ``{"type": "MinAltitude", "height":
    0.5, ...}`` (built-in types by name, others as ``"package.module:ClassName"``)."""
    cls = type(constraint)
    name = cls.__name__ if cls in BUILT_IN else f"{cls.__module__}:{cls.__qualname__}"
    out = {"type": name}
    for f in dataclasses.fields(constraint):
        value = getattr(constraint, f.name)
        out[f.name] = None if value is None else np.asarray(value).tolist()
    return out


def constraint_from_dict(spec: dict):
    """Inverse of :func:`constraint_to_dict`."""
    spec = dict(spec)
    name = spec.pop("type")
    by_name = {c.__name__: c for c in BUILT_IN}
    if name in by_name:
        cls = by_name[name]
    else:
        module, _, qualname = name.partition(":")
        cls = getattr(importlib.import_module(module), qualname, None)
        if not isinstance(cls, type):
            raise ValueError(f"constraint type {name!r} not found")
    return cls(**spec)
