"""The optimized plan: :class:`Trajectory`, sampled along time and queryable anywhere."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp

from ..vehicles.state import HoverGoal, State
from . import bezier as bz
from .solver import SolverInfo

__all__ = ["Trajectory", "final_time_for_speed", "straight_line_distance"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Trajectory:
    """An optimized plan, sampled at ``t_k = k t_f / N`` (leading batch dims for sweeps).

    Attributes:
      times: ``(N+1,)`` [s].
      position, velocity: ``(N+1, 3)`` of the body in W.
      rotation: ``(N+1, 3, 3)`` R_WB.
      angular_velocity: ``(N+1, 3)`` ω in B.
      controls: ``(N+1, n_u)`` the vehicle's controls (quadrotor: u = (τ_x, τ_y, τ_z, T)).
      image_error: ``(N+1,)`` mean pixel distance of the M features along the plan.
      control_points: ``(n_k, m)`` Bézier control points K of the flat outputs.
      t_f: ``()`` final time [s].
      info: :class:`~ovs_jax.planning.SolverInfo`.
      vehicle: the :class:`~ovs_jax.vehicles.FlatVehicle` it was planned for.
      multipliers: a constrained plan's augmented-Lagrangian
        :class:`~ovs_jax.planning.augmented.Multipliers` (warm-start the next
        re-plan with them); None without constraints.
    """

    times: jax.Array
    position: jax.Array
    velocity: jax.Array
    rotation: jax.Array
    angular_velocity: jax.Array
    controls: jax.Array
    image_error: jax.Array
    control_points: jax.Array
    t_f: jax.Array
    info: SolverInfo
    vehicle: Any
    multipliers: Any = None

    @property
    def named_controls(self):
        """The controls split into their physical parts (``vehicle.named_controls``)."""
        return self.vehicle.named_controls(self.controls)

    @property
    def thrust(self):
        """``(..., N+1)`` thrust T [N] (vehicles whose controls have a thrust)."""
        return self.named_controls.thrust

    @property
    def torque(self):
        """``(..., N+1, 3)`` torque τ [N·m] (vehicles whose controls have a torque)."""
        return self.named_controls.torque

    @property
    def states(self) -> State:
        """The sampled states as a :class:`~ovs_jax.State` with leading dim N+1."""
        return State(self.position, self.velocity, self.rotation, self.angular_velocity)

    def flat_outputs(self, t, order: int | None = None):
        """Flat derivatives 0..order (default: the vehicle's flat order d) at times
        ``t`` ``(T,)`` (clipped to [0, t_f]): ``(T, order+1, m)``."""
        order = self.vehicle.flat_order if order is None else order
        t = jnp.atleast_1d(jnp.asarray(t, jnp.result_type(float)))
        return jnp.moveaxis(bz.evaluate(self.control_points, t, self.t_f, order), 0, 1)

    def at(self, t):
        """State and controls at arbitrary times in [0, t_f] (from the curves).

        Args:
          t: scalar or ``(T,)`` times [s]; clipped to [0, t_f] (after t_f the plan hovers).

        Returns:
          ``(State, controls (T, n_u))`` with leading dim T (a scalar t gives T = 1).
        """
        if self.control_points.ndim != 2:
            raise ValueError(
                "Trajectory.at works on one trajectory; index a batch first, e.g. traj[i]"
            )
        return self.vehicle.flat_to_state_and_controls(self.flat_outputs(t))

    def __getitem__(self, i) -> Trajectory:
        """Index a batched trajectory (from a sweep) along its leading dim."""
        return jax.tree_util.tree_map(lambda a: a[i], self)


def straight_line_distance(start: State, goal: HoverGoal):
    """``|Δp|`` between start and goal positions [m] (for ``t_f = |Δp| / s_nom``)."""
    return jnp.linalg.norm(jnp.asarray(goal.position) - jnp.asarray(start.position), axis=-1)


def final_time_for_speed(distance: float, nominal_speed: float) -> float:
    """``t_f = Δp / s_nom`` (paper §II-B)."""
    if not (nominal_speed > 0 and math.isfinite(nominal_speed)):
        raise ValueError(f"nominal_speed must be finite and > 0, got {nominal_speed}")
    return float(distance) / float(nominal_speed)
