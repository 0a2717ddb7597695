"""A goal that moves: the target a plan meets carries the goal pose and the image
term's landmarks rigidly along a constant turn (docs/design.md §15).

A ground target (a platform on a car) at plan time 0 has its reference point
``c₀ (3,)`` and heading ``ψ₀`` and moves on at speed ``v`` with yaw rate ``ω``: after
``t`` seconds it has turned by ``a = ω t`` and its reference point is

    c(t) = c₀ + v t sinc(a/2) (cos(ψ₀ + a/2), sin(ψ₀ + a/2), 0)

(the exact constant turn; the straight line at ω = 0). Every point ``P`` attached to
it moves to ``R(t) (P - c₀) + c(t)`` with ``R(t) = R_z(a)``: the landmarks the image
term projects at the sample times, and the goal pose, whose position and yaw at the
plan's final time and their time derivatives 1..b (``jax.jacfwd`` of the motion in
t) are the non-rest end of the boundary conditions (the vehicle's ``goal_boundary``
with ``motion``). Pure and jittable; the gradient of a plan with respect to
``speed`` and ``yaw_rate`` is the research API's sensitivity to the prediction.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from ..geometry.rotations import yaw_rotation
from ..validation import as_float_array

__all__ = [
    "TargetMotion",
    "carried_goal",
    "check_target_motion",
    "goal_pose_derivatives",
    "rigid_motion",
]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class TargetMotion:
    """The predicted motion of the target a plan meets (module docstring).

    Attributes:
      center: ``(3,)`` the target's reference point c₀ at the plan's start [m, W].
      heading: ``()`` its heading ψ₀ [rad].
      speed: ``()`` its forward speed v [m/s].
      yaw_rate: ``()`` its yaw rate ω [rad/s].
    """

    center: jax.Array
    heading: jax.Array
    speed: jax.Array
    yaw_rate: jax.Array


def rigid_motion(motion: TargetMotion, t):
    """``(R (3, 3), o (3,))`` such that a point P attached to the target at the plan's
    start is at ``R P + o`` after ``t`` [s] (``()``): ``R = R_z(ω t)``,
    ``o = c(t) - R c₀`` (module docstring). Pure, jittable, differentiable in t and
    in every field of ``motion``."""
    a = motion.yaw_rate * t
    half = 0.5 * a
    step = motion.speed * t * jnp.sinc(half / jnp.pi)
    heading = motion.heading + half
    zero = jnp.zeros_like(step)
    center = motion.center + jnp.stack([step * jnp.cos(heading), step * jnp.sin(heading), zero])
    rotation = yaw_rotation(a)
    return rotation, center - rotation @ motion.center


def carried_goal(motion: TargetMotion, goal_position, goal_yaw, t):
    """The goal pose ``(position (3,), yaw ())`` the target carries to ``t`` [s] from
    ``goal_position (3,)``, ``goal_yaw ()`` at the plan's start:
    ``(R(t) g₀ + o(t), γ₀ + ω t)`` (:func:`rigid_motion`)."""
    rotation, offset = rigid_motion(motion, t)
    return rotation @ goal_position + offset, goal_yaw + motion.yaw_rate * t


def goal_pose_derivatives(motion: TargetMotion, goal_position, goal_yaw, t, order: int):
    """The goal pose carried by the target, ``g(t) = (R(t) g₀ + o(t), γ₀ + ω t)``
    (:func:`carried_goal`; ``goal_position (3,)``, ``goal_yaw ()`` at the plan's start),
    and its time derivatives at ``t``: ``(order + 1, 4)``, row j = dʲg/dtʲ (nested
    ``jax.jacfwd`` in t: exact)."""

    def pose(s):
        position, yaw = carried_goal(motion, goal_position, goal_yaw, s)
        return jnp.concatenate([position, yaw[None]])

    rows, fn = [], pose
    for _ in range(order + 1):
        rows.append(fn(t))
        fn = jax.jacfwd(fn)
    return jnp.stack(rows)


def check_target_motion(motion):
    """``motion`` (None, or a :class:`TargetMotion`) with its fields as float arrays of
    the shapes of the docstring (a leading batch dim allowed); ``TypeError`` or
    ``ValueError`` (NaN/inf, wrong shapes) naming the field."""
    if motion is None:
        return None
    if not isinstance(motion, TargetMotion):
        raise TypeError(f"target_motion must be a TargetMotion, got {type(motion).__name__}")
    return TargetMotion(
        as_float_array(motion.center, "target_motion.center", (3,), batch=True),
        as_float_array(motion.heading, "target_motion.heading", (), batch=True),
        as_float_array(motion.speed, "target_motion.speed", (), batch=True),
        as_float_array(motion.yaw_rate, "target_motion.yaw_rate", (), batch=True),
    )
