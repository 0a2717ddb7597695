"""Where a vehicle is and where it should go: the rigid-body :class:`State` and the
equilibrium :class:`HoverGoal` (docs/design.md §1).

Every vehicle of :mod:`ovs_jax.vehicles` reports its state as the pose and rates of
its body frame B in the world frame W (z up), whatever its own internal state is:
the planner's image term, the closed loop and the figures only need the body pose.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry.rotations import yaw_rotation
from ..validation import (
    as_float_array,
    check_rotation,
    is_concrete,
    is_host_value,
    register_checked_dataclass,
)

__all__ = ["HoverGoal", "State"]


@register_checked_dataclass
@dataclasses.dataclass(frozen=True)
class State:
    """Vehicle state ``x = (p, v, R, ω)``; every field may carry leading batch dims.

    Attributes:
      position: p ``(..., 3)`` [m] in W.
      velocity: v ``(..., 3)`` [m/s] in W.
      rotation: R = R_WB ``(..., 3, 3)``.
      angular_velocity: ω ``(..., 3)`` [rad/s] in B.
    """

    position: jax.Array
    velocity: jax.Array
    rotation: jax.Array
    angular_velocity: jax.Array

    def __post_init__(self):
        leaves = (self.position, self.velocity, self.rotation, self.angular_velocity)
        if not all(is_host_value(v) for v in leaves) or all(np.ndim(v) == 0 for v in leaves):
            return  # tracers, or a pytree of in_axes / placeholders
        p = as_float_array(self.position, "State.position", (3,), batch=True, finite=False)
        v = as_float_array(self.velocity, "State.velocity", (3,), batch=True, finite=False)
        r = as_float_array(self.rotation, "State.rotation", (3, 3), batch=True, finite=False)
        w = as_float_array(
            self.angular_velocity, "State.angular_velocity", (3,), batch=True, finite=False
        )
        for name, val in (
            ("position", p),
            ("velocity", v),
            ("rotation", r),
            ("angular_velocity", w),
        ):
            object.__setattr__(self, name, val)

    def check(self, name: str = "state") -> State:
        """Raise ``ValueError`` naming ``name`` if a field is non-finite or R is not a
        rotation (|RᵀR - I| > 1e-6 or det R ≤ 0). Returns self. Concrete values only."""
        for field in ("position", "velocity", "rotation", "angular_velocity"):
            val = getattr(self, field)
            if is_concrete(val) and not np.all(np.isfinite(np.asarray(val))):
                raise ValueError(f"{name}.{field} contains non-finite values (NaN or inf)")
        check_rotation(self.rotation, f"{name}.rotation")
        return self

    @classmethod
    def at_rest(cls, position, yaw: float = 0.0) -> State:
        """Hovering at ``position`` with heading ``yaw``: v = 0, ω = 0, R = Rz(yaw)."""
        position = as_float_array(position, "position", (3,))
        return cls(position, jnp.zeros(3), yaw_rotation(jnp.asarray(yaw, float)), jnp.zeros(3))

    def replace(self, **changes) -> State:
        """Copy with some fields changed."""
        return dataclasses.replace(self, **changes)


@register_checked_dataclass
@dataclasses.dataclass(frozen=True)
class HoverGoal:
    """An equilibrium goal pose: at rest at ``position`` ``(..., 3)`` [m] with heading
    ``yaw`` ``(...)`` [rad], zero roll, pitch, velocity and rates."""

    position: jax.Array
    yaw: float | jax.Array = 0.0

    def __post_init__(self):
        if (
            isinstance(self.position, jax.core.Tracer)
            or self.position is None
            or np.ndim(self.position) == 0
        ):
            return
        object.__setattr__(
            self,
            "position",
            as_float_array(self.position, "goal.position", (3,), batch=True, finite=False),
        )
