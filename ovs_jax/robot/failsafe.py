"""A failsafe a pilot would accept, around the streaming servo: what to fly when the
state estimate or the goal goes missing.

:class:`Failsafe` watches when the last state estimate and the last goal pose came in
and picks the mode at every setpoint request:

* ``"servo"`` — both are fresh: the servo's setpoint (:meth:`Servo.setpoint`);
* ``"hold"`` — no state for ``hold_after`` (0.5 s): hover where the vehicle was last
  seen, at its heading;
* ``"land"`` — no state for ``land_after`` (2 s), or no goal pose for
  ``goal_lost_after`` (default 3 s): descend from where it held at ``land_speed``
  to the ground, then stay there; with ``loss="autopilot"`` the mode is
  ``"autopilot"`` instead and there is no setpoint (None): the offboard side stops
  streaming and the autopilot's own offboard-loss failsafe takes over.

A mode that has escalated does not fall back on its own (a pilot re-arms: :meth:`reset`);
``"hold"`` returns to ``"servo"`` once a state arrives again. There is always a
setpoint (before the first plan: hold at the first state). Every change of mode is a
:class:`FailsafeEvent`, logged (``logging``, logger ``ovs_jax.failsafe``) and kept in
:attr:`Failsafe.events`.
"""

from __future__ import annotations

import logging
import math
from typing import NamedTuple

import numpy as np

from ..planning.setpoints import Setpoint, setpoint_from_flat
from ..simulation.servo import Servo, ServoTick
from ..validation import check_positive
from ..vehicles.state import State

__all__ = ["MODES", "Failsafe", "FailsafeEvent"]

MODES = ("servo", "hold", "land", "autopilot")
"""The failsafe's modes, in escalating order."""
LOG = logging.getLogger("ovs_jax.failsafe")


class FailsafeEvent(NamedTuple):
    """A change of mode at time ``t`` [s]: from ``previous`` to ``mode``, and why."""

    t: float
    previous: str
    mode: str
    reason: str


class Failsafe:
    """The failsafe around ``servo`` (module docstring).

    Args:
      servo: the :class:`~ovs_jax.robot.Servo`.
      hold_after, land_after: seconds without a state estimate before holding and
        before landing (0.5 and 2; ``land_after > hold_after``).
      goal_lost_after: seconds without a goal pose before landing (3).
      land_speed: descent rate [m/s] (0.5); ``ground``: the altitude it lands at [m].
      loss: what the last stage is: ``"land"`` (this failsafe lands) or
        ``"autopilot"`` (hand over to the autopilot's own failsafe).

    Raises:
      ValueError: a time or speed that is not finite and > 0, or ``land_after <=
        hold_after``.
    """

    def __init__(
        self,
        servo: Servo,
        *,
        hold_after: float = 0.5,
        land_after: float = 2.0,
        goal_lost_after: float = 3.0,
        land_speed: float = 0.5,
        ground: float = 0.0,
        loss: str = "land",
    ):
        if not isinstance(servo, Servo):
            raise TypeError(f"servo must be an ovs_jax.Servo, got {type(servo).__name__}")
        if servo.vehicle.flat_dim != 4:
            raise ValueError(
                "the failsafe holds and lands an (x, y, z, yaw) vehicle, not a "
                f"{type(servo.vehicle).__name__}"
            )
        self.servo = servo
        check_positive(hold_after, "hold_after")
        self.hold_after = float(hold_after)
        check_positive(land_after, "land_after")
        self.land_after = float(land_after)
        check_positive(goal_lost_after, "goal_lost_after")
        self.goal_lost_after = float(goal_lost_after)
        check_positive(land_speed, "land_speed")
        self.land_speed = float(land_speed)
        if self.land_after <= self.hold_after:
            raise ValueError(f"land_after ({land_after}) must be after hold_after ({hold_after})")
        if not math.isfinite(ground):
            raise ValueError(f"ground must be a finite altitude [m], got {ground!r}")
        self.ground = float(ground)
        if loss not in ("land", "autopilot"):
            raise ValueError(f"loss must be 'land' or 'autopilot', got {loss!r}")
        self.last_stage = loss
        self.reset()

    def reset(self) -> None:
        """Back to ``"servo"``, forgetting the state and goal times and the events."""
        self.mode, self.events = "servo", []
        self._state, self._state_t, self._goal_t = None, None, None
        self._anchor, self._anchor_t = None, None  # where and when the hold began

    def state(self, state: State, t: float) -> None:
        """A state estimate at time ``t`` [s] (from the autopilot or the bag)."""
        if not isinstance(state, State):
            raise TypeError(f"state must be an ovs_jax.State, got {type(state).__name__}")
        if self._state_t is not None and float(t) <= self._state_t:
            return  # the same estimate again (or an older one): nothing new
        self._state, self._state_t = state, float(t)
        if self._goal_t is None:
            self._goal_t = float(t)  # the goal clock starts with the flight
        if self.mode == "hold":
            self._change(t, "servo", "a state estimate arrived again")

    def tick(self, image, depth, state: State, t: float) -> ServoTick:
        """The servo's tick (:meth:`Servo.tick`), with ``state`` as this time's estimate
        and its goal pose, when measured, resetting the goal clock."""
        self.state(state, t)
        out = self.servo.tick(image, depth, state, t)
        self.goal_seen(out, t)
        return out

    def goal_seen(self, tick: ServoTick, t: float) -> None:
        """A servo tick at time ``t`` [s] that ran apart (another thread): a measured
        goal pose resets the goal clock."""
        if tick.pose.ok:
            self._goal_t = float(t)

    def setpoint(self, t: float) -> tuple[str, Setpoint | None]:
        """``(mode, setpoint)`` at time ``t`` [s], the mode updated first (module
        docstring; the setpoint is None only in ``"autopilot"``). Before any state:
        ``RuntimeError``."""
        mode = self._update(t)
        if mode == "servo" and self.servo.plan is not None:
            return "servo", self.servo.setpoint(t)
        if mode == "autopilot":
            return "autopilot", None
        return mode, setpoint_from_flat(t, self._still(t), self.servo.vehicle)

    def target(self, t: float) -> tuple[str, np.ndarray | None]:
        """``(mode, flat)``: :meth:`setpoint`'s mode and its flat outputs and their
        derivatives ``(order + 1, m)`` alone, in NumPy (no JAX call: what a thread
        streaming setpoints sends, never waiting on the device's work); None only in
        ``"autopilot"``."""
        mode = self._update(t)
        if mode == "servo" and (flat := self.servo.flat_setpoint(t)) is not None:
            return "servo", flat
        if mode == "autopilot":
            return "autopilot", None
        return mode, self._still(t)

    def _update(self, t: float) -> str:
        """The mode at time ``t`` [s], escalated as the state and goal clocks say."""
        if self._state is None:
            raise RuntimeError("no state estimate yet: nothing to hold or servo from")
        t = float(t)
        stale = t - self._state_t
        last = self.last_stage
        if self.mode != last:
            if stale >= self.land_after:
                self._change(t, last, f"no state estimate for {stale:.2f} s")
            elif t - self._goal_t >= self.goal_lost_after:
                self._change(t, last, f"no goal pose for {t - self._goal_t:.2f} s")
            elif stale >= self.hold_after and self.mode == "servo":
                self._change(t, "hold", f"no state estimate for {stale:.2f} s")
        return self.mode

    def _change(self, t: float, mode: str, reason: str) -> None:
        event = FailsafeEvent(float(t), self.mode, mode, reason)
        if mode != "servo" and self.mode == "servo":
            self._anchor, self._anchor_t = self._state, float(t)
        self.mode = mode
        self.events.append(event)
        LOG.warning("failsafe at %.3f s: %s -> %s (%s)", t, event.previous, mode, reason)

    def _still(self, t: float) -> np.ndarray:
        """The flat outputs ``(order + 1, m)`` (NumPy) of a hover at the anchor (the
        last state seen when the hold began; before the first plan, the latest state),
        at its heading; landing, descending from it."""
        anchor = self._anchor if self.mode != "servo" and self._anchor is not None else self._state
        r = np.asarray(anchor.rotation)
        yaw = math.atan2(r[1, 0], r[0, 0])
        p = np.asarray(anchor.position, float).copy()
        v = np.zeros(3)
        if self.mode == "land":
            since = t - (self._anchor_t if self._anchor_t is not None else t)
            z = max(p[2] - self.land_speed * max(since, 0.0), self.ground)
            v[2] = -self.land_speed if z > self.ground else 0.0
            p[2] = z
        flat = np.zeros((self.servo.vehicle.flat_order + 1, 4))
        flat[0, :3], flat[0, 3], flat[1, :3] = p, yaw, v
        return flat
