"""A user's vehicle by name: ``package.module:ClassName`` (an edge module: it imports
the user's code), for ``ovs sweep --vehicle`` and ``ovs study --vehicle``."""

from __future__ import annotations

import importlib
import os
import sys

from .protocol import is_flat_vehicle, missing_members

__all__ = ["load_vehicle", "vehicle_spec_error"]


def vehicle_spec_error(spec: str) -> str | None:
    """Why ``spec`` is not of the form ``package.module:ClassName`` (None if it is)."""
    module, sep, name = str(spec).partition(":")
    if not sep or not module or not name or not name.isidentifier():
        return (
            f"a vehicle is 'quadrotor', 'car' or 'package.module:ClassName' (a flat vehicle "
            f"class built without arguments), got {spec!r}"
        )
    return None


def load_vehicle(spec: str):
    """The vehicle ``ClassName()`` of ``spec = "package.module:ClassName"``, imported
    from the installed packages or the current folder.

    Raises:
      ValueError: a malformed spec, a module that does not import (a syntax error, a
        failing import: one line naming the file and line), no such name, a name that
        is not a class, a class that cannot be built without arguments, or not a flat
        vehicle (the members it lacks named).
    """
    problem = vehicle_spec_error(spec)
    if problem:
        raise ValueError(problem)
    module_name, _, name = spec.partition(":")
    if os.getcwd() not in sys.path:
        sys.path.append(os.getcwd())  # a module beside the user, as `python -m` finds it
    try:
        module = importlib.import_module(module_name)
    except SyntaxError as exc:
        where = f"{exc.filename}, line {exc.lineno}" if exc.filename else module_name
        raise ValueError(
            f"vehicle {spec!r}: {module_name!r} does not import: syntax error at {where} "
            f"({exc.msg})"
        ) from None
    except Exception as exc:  # noqa: BLE001 - the user's module, named in one line
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        raise ValueError(
            f"vehicle {spec!r}: cannot import {module_name!r} ({type(exc).__name__}: {first})"
        ) from None
    if not hasattr(module, name):
        raise ValueError(f"vehicle {spec!r}: {module_name!r} has no class {name!r}")
    cls = getattr(module, name)
    if not isinstance(cls, type):
        raise ValueError(
            f"vehicle {spec!r}: {module_name}.{name} is a {type(cls).__name__}, not a class"
        )
    try:
        vehicle = cls()
    except Exception as exc:  # noqa: BLE001 - the user's constructor, named
        raise ValueError(
            f"vehicle {spec!r}: {name}() failed ({type(exc).__name__}: {exc}); the class "
            "must build with its defaults"
        ) from exc
    if not is_flat_vehicle(vehicle):
        raise ValueError(
            f"vehicle {spec!r} is not a flat vehicle (ovs_jax.vehicles.FlatVehicle): it "
            f"lacks {', '.join(missing_members(vehicle))}; subclass "
            "ovs_jax.vehicles.FlatVehicleBase for the defaults"
        )
    return vehicle
