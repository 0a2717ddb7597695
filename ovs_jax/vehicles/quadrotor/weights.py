"""The quadrotor's cost weights (paper §II-B; docs/design.md §4).

The planner reads only :attr:`Weights.image` (the image-term weight H); every other
field weights a control or state row of :mod:`ovs_jax.vehicles.quadrotor.cost_rows`.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from ...validation import is_host_value, register_checked_dataclass

__all__ = ["Weights"]


def _vec(default):
    return dataclasses.field(default_factory=lambda: np.asarray(default, dtype=float))


@register_checked_dataclass
@dataclasses.dataclass(frozen=True)
class Weights:
    """Cost weights (all leaves, so they can be traced, vmapped and differentiated).

    Defaults are the authors' values (docs/design.md §4): R = diag(3e4, 3e4, 3e4, 0.8)
    on (τ_x, τ_y, τ_z, T) with u_ref = 0 (total thrust, not deviation from
    hover); Q on ω = (4, 4, 10) and on v = 0.1; zero on position and attitude
    (the boundary conditions pin the goal); image weight H = 0.01. Every leaf may
    carry the same leading batch dims (weights stacked for a ``vmap``, e.g. OVS and
    PBVS trials in one call).

    Attributes:
      control: ``(4,)`` diagonal R.
      control_reference: ``(4,)`` u_ref (any finite values; the others are >= 0).
      position: ``(3,)`` Q on p - p_f.
      attitude: ``(3,)`` Q on the attitude error.
      velocity: ``(3,)`` Q on v.
      angular_velocity: ``(3,)`` Q on ω.
      image: scalar H (0 gives PBVS).
      thrust_bounds: ``(2,)`` (T_min, T_max) in N (default (1.2, 15) ≈ (0.25, 3) m|g|).
      thrust_bound_weight: w_T of the one-sided penalty
        ``sqrt(w_T)·max(T_min - T, 0)`` and ``sqrt(w_T)·max(T - T_max, 0)``. Not in
        the paper: without it the authors' cost (R on *total* thrust) lets OVS plans
        dive through near-zero thrust, where the attitude is undefined and the
        torques spike.
    """

    control: jax.Array = _vec([3e4, 3e4, 3e4, 0.8])
    control_reference: jax.Array = _vec([0.0, 0.0, 0.0, 0.0])
    position: jax.Array = _vec([0.0, 0.0, 0.0])
    attitude: jax.Array = _vec([0.0, 0.0, 0.0])
    velocity: jax.Array = _vec([0.1, 0.1, 0.1])
    angular_velocity: jax.Array = _vec([4.0, 4.0, 10.0])
    image: float | jax.Array = 0.01
    thrust_bounds: jax.Array = _vec([1.2, 15.0])
    thrust_bound_weight: float | jax.Array = 1e3

    def __post_init__(self):
        shapes = dict(
            control=(4,),
            control_reference=(4,),
            position=(3,),
            attitude=(3,),
            velocity=(3,),
            angular_velocity=(3,),
            image=(),
            thrust_bounds=(2,),
            thrust_bound_weight=(),
        )
        for name, shape in shapes.items():
            val = getattr(self, name)
            if not is_host_value(val):
                continue  # tracer or a JAX placeholder
            arr = np.asarray(val, dtype=float)
            if arr.ndim == 0 and shape != ():
                arr = np.full(shape, float(arr))
            if arr.shape[arr.ndim - len(shape) :] != shape:
                raise ValueError(
                    f"Weights.{name} must have shape {shape} (optionally with leading "
                    f"batch dims), got {arr.shape}"
                )
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"Weights.{name} must be finite, got {arr.tolist()}")
            if name != "control_reference" and np.any(arr < 0):
                raise ValueError(f"Weights.{name} must be finite and >= 0, got {arr.tolist()}")
            if name == "control" and np.any(arr <= 0):
                raise ValueError(f"Weights.control must be > 0 (R > 0), got {arr.tolist()}")
            object.__setattr__(self, name, float(arr) if arr.ndim == 0 else arr)

    def replace(self, **changes) -> Weights:
        """Copy with some weights changed, e.g. ``weights.replace(image=0.05)``."""
        return dataclasses.replace(self, **changes)

    @classmethod
    def pbvs(cls, **changes) -> Weights:
        """The PBVS weights: the defaults with the image term off (H = 0)."""
        return cls(**{"image": 0.0, **changes})
