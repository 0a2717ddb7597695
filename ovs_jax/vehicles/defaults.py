"""The default vehicle: the paper's quadrotor with the default scenario's parameters."""

from __future__ import annotations

import functools

from ..validation import read_only
from .quadrotor.vehicle import Quadrotor

__all__ = ["default_vehicle"]


@functools.lru_cache(maxsize=1)
def default_vehicle() -> Quadrotor:
    """The default :class:`~ovs_jax.Quadrotor` (m = 0.5 kg, J = diag(2.32e-3, 2.32e-3,
    4.41e-3) kg·m²), built once; its arrays are read-only."""
    return read_only(Quadrotor())
