"""Setpoints: what a vehicle flies at a time, sampled from a plan (its flat outputs
and derivatives at the plan's time, held at its ends) or from flat outputs given (a
hold, a landing), with the state and controls the vehicle's flatness map gives them.
:class:`~ovs_jax.simulation.servo.Servo`, the failsafe, the bags and the MAVLink link share them.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..compilation import jit
from ..planning import bezier as bz
from ..planning.trajectory import Trajectory
from ..validation import default_float
from ..vehicles.state import State

__all__ = ["Setpoint", "sample_plan", "setpoint_from_flat"]


class Setpoint(NamedTuple):
    """What to fly at time ``t`` [s] (host arrays): ``flat`` ``(d + 1, m)`` the flat
    outputs and their first d time derivatives (the quadrotor: x, y, z, yaw and their
    rates up to snap), the ``state`` they imply (:class:`~ovs_jax.State`: position,
    velocity, attitude, body rates) and the vehicle's ``controls`` (the quadrotor:
    torques [N·m] and thrust [N]), from the plan that started at ``plan_time``."""

    t: float
    flat: np.ndarray
    state: State
    controls: np.ndarray
    plan_time: float


@functools.partial(jit, static_argnames=("order",))
def _sample(control_points, tau, t_f, vehicle, *, order):
    """The flat outputs ``(order + 1, m)`` of a plan at ``tau`` (held past its end) and
    the state and controls they imply."""
    flat = bz.evaluate_held(control_points, jnp.reshape(tau, (1,)), t_f, order)[:, 0]
    state, controls = vehicle.flat_to_state_and_controls(flat)
    return flat, state, controls


@jit
def _flat_state(flat, vehicle):
    """The state and controls of flat outputs ``flat (order + 1, m)``."""
    return vehicle.flat_to_state_and_controls(flat)


def setpoint_from_flat(t: float, flat, vehicle) -> Setpoint:
    """The :class:`Setpoint` at time ``t`` [s] of flat outputs and derivatives ``flat``
    ``(order + 1, m)`` (a hold or a landing: no plan, ``plan_time = t``), its state and
    controls from ``vehicle``'s flatness map (one compiled call)."""
    flat = np.asarray(flat, default_float())
    state, controls = jax.tree_util.tree_map(np.asarray, _flat_state(flat, vehicle))
    return Setpoint(float(t), flat, state, controls, float(t))


def sample_plan(plan: Trajectory, plan_time: float, t: float, vehicle) -> Setpoint:
    """The :class:`Setpoint` of ``plan`` (started at ``plan_time`` [s]) at time ``t``
    [s]: its flat outputs and derivatives (held at its ends), the state and controls
    ``vehicle`` flies them with (one compiled program per plan size)."""
    dtype = np.asarray(plan.control_points).dtype
    tau = np.asarray(max(float(t) - float(plan_time), 0.0), dtype)
    out = _sample(plan.control_points, tau, plan.t_f, vehicle, order=vehicle.flat_order)
    flat, state, controls = jax.tree_util.tree_map(np.asarray, out)
    return Setpoint(float(t), flat, state, controls, float(plan_time))
