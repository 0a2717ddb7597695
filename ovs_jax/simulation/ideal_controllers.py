"""The controllers of the ideal closed loop (:mod:`ovs_jax.simulation.ideal`): what acts
at every frame of a trial, given the frame's measurement.

* :class:`MPCController` — OVS or PBVS (by its weights): a warm re-plan
  (:func:`ovs_jax.simulation.mpc.replan`) at every frame, the plan flown for one
  re-plan period (:func:`ovs_jax.simulation.mpc.execute_plan`).
* :class:`IBVSController` — the IBVS baseline (:mod:`ovs_jax.servoing.ibvs`), flown
  by :func:`ovs_jax.simulation.velocity.ibvs_step`.

Both have ``start(t_f, measured, fixed, camera) -> carry`` and ``act(carry, state,
measured, t, t_f, key, fixed, camera) -> (carry, Flight, row, ok)``; they are pure
and jittable, and the loop ``vmap``s them over trials.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from ..servoing.ibvs import IBVSGains
from .mpc import ReplanInputs, execute_plan, plan_ok, replan, tree_where
from .types import MPCOptions
from .velocity import ibvs_step

__all__ = ["IBVSController", "MPCController"]


class MPCController(NamedTuple):
    """OVS/PBVS in the loop: re-plan (warm) at every frame, fly the plan. The plans
    are lean (:func:`ovs_jax.simulation.mpc.lean_plan`: the loop reads their curves,
    status and positions, so XLA drops the rest of their work)."""

    weights: object
    options: MPCOptions

    @property
    def row_shape(self):
        """The recorded plan of a frame: ``(N+1, 3)`` positions."""
        return (self.options.num_segments + 1, 3)

    def start(self, t_f, measured, fixed, camera):
        """The carry of the first frame: the cold plan over ``t_f`` from the start of
        ``fixed`` (an :class:`~ovs_jax.simulation.ideal.IdealScene`) and its age 0."""
        plan = self._replan(fixed, measured, camera, fixed.start, t_f, None, 0.0)
        return (plan, jnp.zeros((), fixed.points.dtype))

    def _replan(self, fixed, measured, camera, state, horizon, previous, age):
        inputs = ReplanInputs(
            state=state,
            goal=measured.goal,
            features=measured.features,
            camera=camera,
            horizon=horizon,
            weights=self.weights,
            vehicle=fixed.vehicle,
            previous=previous,
            age=age,
        )
        return replan(inputs, self.options, lean=True)

    def act(self, carry, state, measured, t, t_f, key, fixed, camera):
        """One frame at time ``t``: re-plan (warm, over ``max(t_f - t, min_horizon)``)
        from ``state`` with the ``measured`` goal and features and the planner's
        ``camera``; fly the new plan (the last one if the new one is not ok) for a
        re-plan period with the force noise of ``key``. Returns ``(carry, Flight,
        planned positions (N+1, 3), ok)``."""
        plan, age = carry
        horizon = jnp.maximum(t_f - t, self.options.min_horizon)
        new = self._replan(fixed, measured, camera, state, horizon, plan, age)
        ok = plan_ok(new)
        plan = tree_where(ok, new, plan)
        age = jnp.where(ok, 0.0, age)
        flight = execute_plan(state, plan, age, key, self.options)
        return (plan, age + self.options.replan_period), flight, plan.position, ok


class IBVSController(NamedTuple):
    """IBVS in the loop: a velocity command at every frame (:mod:`ovs_jax.servoing.ibvs`)."""

    gains: IBVSGains
    options: MPCOptions

    row_shape = (1, 3)  # no plan: one placeholder row per frame (not recorded)

    def start(self, t_f, measured, fixed, camera):
        """The carry of the first frame: a zero reference velocity."""
        return jnp.zeros(3, fixed.points.dtype)  # the reference velocity

    def act(self, carry, state, measured, t, t_f, key, fixed, camera):
        """One frame: the IBVS command from the measured pixels and depths under the
        limits of ``t_f`` (:meth:`~ovs_jax.servoing.ibvs.IBVSGains.limits`), flown for a
        re-plan period (:func:`~ovs_jax.simulation.velocity.ibvs_step`). Returns
        ``(reference velocity, Flight, a placeholder row (1, 3), True)``."""
        d = jnp.linalg.norm(fixed.goal.position - fixed.start.position)
        limits = self.gains.limits(t_f, d, self.options.goal_tolerance)
        flight, reference = ibvs_step(
            camera,
            measured.pixels,
            measured.depth,
            fixed.goal_pixels,
            measured.truth.visible,
            state,
            carry,
            limits,
            t,
            key,
            fixed.vehicle,
            self.options,
            self.gains,
        )
        row = jnp.zeros((1, 3), state.position.dtype)
        return reference, flight, row, jnp.asarray(True)
