"""PX4-style offboard control over MAVLink (``pymavlink``; an edge module: sockets).

:class:`Offboard` is the companion computer's side: it sends its heartbeat, reads the
vehicle's ``LOCAL_POSITION_NED`` and ``ATTITUDE_QUATERNION`` (NED world, FRD body)
as an :class:`~ovs_jax.State` in the planning frames (ENU-like world, FLU body;
:mod:`.frames`), streams ``SET_POSITION_TARGET_LOCAL_NED`` setpoints (position,
velocity, acceleration and yaw), and arms and switches to offboard mode with
``COMMAND_LONG`` (``MAV_CMD_COMPONENT_ARM_DISARM``, ``MAV_CMD_DO_SET_MODE`` with PX4's
main mode 6, OFFBOARD), waiting for each ``COMMAND_ACK``. A peer that never answers
is a ``TimeoutError`` after ``timeout`` seconds, never a hang; a message that does
not decode is counted (:attr:`Offboard.bad_messages`) and logged, not flown.
:func:`fly_offboard` is the flight: the servo in its failsafe, setpoints streamed
from a thread at a fixed rate while the camera frames are processed.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import NamedTuple

import numpy as np
from pymavlink import mavutil

from ..planning.setpoints import Setpoint
from ..runtime import frozen_gc
from ..simulation.servo import Servo
from ..validation import check_positive
from ..vehicles.state import State
from .cameras import CameraEnded
from .failsafe import Failsafe
from .frames import (
    attitude_from_ned_frd,
    enu_to_ned,
    frd_to_flu,
    ned_to_enu,
    rotation_from_quaternion,
    yaw_to_ned,
)

__all__ = ["PX4_OFFBOARD", "SETPOINT_MASK", "FlightLog", "Offboard", "fly_offboard"]

LOG = logging.getLogger("ovs_jax.mavlink")
MAV = mavutil.mavlink
PX4_OFFBOARD = 6
"""PX4's main mode number of OFFBOARD (``MAV_CMD_DO_SET_MODE`` param 2)."""
SETPOINT_MASK = MAV.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
"""``SET_POSITION_TARGET_LOCAL_NED`` type mask: position, velocity, acceleration and
yaw used, yaw rate ignored."""


def state_from_ned(position, velocity, quaternion, rates) -> State:
    """The :class:`~ovs_jax.State` (ENU-like world, FLU body; NumPy arrays, no JAX
    call) of a vehicle's NED position and velocity, its NED/FRD attitude quaternion
    ``(w, x, y, z)`` and FRD body rates."""
    r_ned = np.asarray(rotation_from_quaternion(np.asarray(quaternion, float)))
    return State(
        np.asarray(ned_to_enu(np.asarray(position, float))),
        np.asarray(ned_to_enu(np.asarray(velocity, float))),
        np.asarray(attitude_from_ned_frd(r_ned)),
        np.asarray(frd_to_flu(np.asarray(rates, float))),
    )


def setpoint_to_ned(flat) -> tuple:
    """``(position, velocity, acceleration, yaw)`` in NED of a setpoint's flat outputs
    and derivatives ``flat (order + 1, m)`` (x, y, z, yaw; NumPy, no JAX call)."""
    flat = np.asarray(flat, float)
    to = lambda v: np.asarray(enu_to_ned(np.asarray(v, float)))  # noqa: E731
    return to(flat[0, :3]), to(flat[1, :3]), to(flat[2, :3]), float(yaw_to_ned(flat[0, 3]))


class Offboard:
    """The offboard side of a MAVLink link (module docstring).

    Args:
      url: a pymavlink connection string (``udpout:HOST:PORT``, ``udpin:HOST:PORT``,
        ``tcp:HOST:PORT``, a serial device).
      timeout: how long to wait for the vehicle's heartbeat and each command's
        acknowledgement [s].
      system, component: this side's MAVLink ids (a companion computer's).
    """

    def __init__(self, url: str, *, timeout: float = 5.0, system: int = 1, component: int = 191):
        check_positive(timeout, "timeout")
        self.url, self.timeout = url, float(timeout)
        try:
            self.conn = mavutil.mavlink_connection(
                url, source_system=system, source_component=component
            )
        except Exception as exc:  # pymavlink's own errors: a bad address, a busy port
            raise ValueError(f"cannot open the MAVLink link {url!r}: {exc}") from None
        self.target = (1, 1)
        self.bad_messages = 0
        self._lock = threading.Lock()
        self._position = self._attitude = None
        self.state_time: float | None = None
        self._acks: dict = {}
        self.streaming = False  # a thread polls the link (fly_offboard)

    def heartbeat(self) -> None:
        """Send this side's heartbeat (an onboard controller)."""
        self.conn.mav.heartbeat_send(
            MAV.MAV_TYPE_ONBOARD_CONTROLLER, MAV.MAV_AUTOPILOT_INVALID, 0, 0, 0
        )

    def connect(self) -> None:
        """Send heartbeats until the vehicle's arrives (its ids become the target).

        Raises:
          TimeoutError: no heartbeat within ``timeout``.
        """
        end = time.monotonic() + self.timeout
        while time.monotonic() < end:
            self.heartbeat()
            msg = self.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
            if msg is not None and msg.type != MAV.MAV_TYPE_ONBOARD_CONTROLLER:
                self.target = (msg.get_srcSystem(), msg.get_srcComponent())
                return
        raise TimeoutError(f"no heartbeat from {self.url} within {self.timeout:g} s")

    def poll(self) -> State | None:
        """Read every pending message; the latest :class:`~ovs_jax.State` (None until
        both a position and an attitude arrived); :attr:`state_time` is when the
        newer of the two arrived (this process's monotonic clock)."""
        while True:
            try:
                msg = self.conn.recv_match(blocking=False)
            except Exception as exc:  # a malformed or undecodable message
                self.bad_messages += 1
                LOG.warning("dropped a malformed MAVLink message: %s", exc)
                continue
            if msg is None:
                break
            kind = msg.get_type()
            if kind == "BAD_DATA":
                self.bad_messages += 1
            elif kind == "LOCAL_POSITION_NED":
                self._position = ((msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz))
                self.state_time = time.monotonic()
            elif kind == "ATTITUDE_QUATERNION":
                q = (msg.q1, msg.q2, msg.q3, msg.q4)
                self._attitude = (q, (msg.rollspeed, msg.pitchspeed, msg.yawspeed))
                self.state_time = time.monotonic()
            elif kind == "COMMAND_ACK":
                self._acks[msg.command] = msg.result
        if self._position is None or self._attitude is None:
            return None
        return state_from_ned(self._position[0], self._position[1], *self._attitude)

    def send_setpoint(self, setpoint: Setpoint | np.ndarray) -> None:
        """Stream one ``SET_POSITION_TARGET_LOCAL_NED`` of ``setpoint`` (a
        :class:`~ovs_jax.robot.Setpoint` or its flat outputs ``(order + 1, m)``;
        thread-safe, no JAX call)."""
        flat = setpoint.flat if isinstance(setpoint, Setpoint) else setpoint
        p, v, a, yaw = setpoint_to_ned(flat)
        with self._lock:
            self.conn.mav.set_position_target_local_ned_send(
                int(time.monotonic() * 1e3) & 0xFFFFFFFF, *self.target,
                MAV.MAV_FRAME_LOCAL_NED, SETPOINT_MASK, *p, *v, *a, yaw, 0.0,
            )  # fmt: skip

    def _command(self, command: int, *params) -> None:
        self._acks.pop(command, None)
        with self._lock:
            self.conn.mav.command_long_send(
                *self.target, command, 0, *params, *[0.0] * (7 - len(params))
            )
        end = time.monotonic() + self.timeout
        while time.monotonic() < end:
            if not self.streaming:  # else the streaming thread reads the link
                self.poll()
            if command in self._acks:
                result = self._acks.pop(command)
                if result != MAV.MAV_RESULT_ACCEPTED:
                    raise RuntimeError(
                        f"the vehicle refused command {command} (MAV_RESULT {result})"
                    )
                return
            time.sleep(0.01)
        raise TimeoutError(
            f"no acknowledgement of command {command} from {self.url} within {self.timeout:g} s"
        )

    def arm(self) -> None:
        """Arm (``MAV_CMD_COMPONENT_ARM_DISARM``), waiting for the acknowledgement."""
        self._command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)

    def start_offboard(self) -> None:
        """Switch to PX4's offboard mode (stream setpoints first: PX4 refuses the
        switch without them)."""
        self._command(
            MAV.MAV_CMD_DO_SET_MODE,
            float(MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED),
            float(PX4_OFFBOARD),
        )

    def close(self) -> None:
        """Close the link."""
        self.conn.close()


class FlightLog(NamedTuple):
    """What :func:`fly_offboard` did: the servo's ticks, the failsafe's events, how
    many setpoints it streamed and the states it read."""

    ticks: list
    events: list
    setpoints: int
    states: list


def fly_offboard(
    link: Offboard,
    servo: Servo,
    camera,
    *,
    duration: float,
    frame_rate: float = 10.0,
    setpoint_rate: float = 50.0,
    failsafe: dict | None = None,
) -> FlightLog:
    """Fly ``servo`` through ``link`` for ``duration`` seconds: connect, stream hold
    setpoints for half a second, arm and switch to offboard, then every
    ``1 / frame_rate`` s read the state, take ``camera(state) -> (image, depth)`` and
    tick the servo inside a :class:`~ovs_jax.robot.failsafe.Failsafe` with options
    ``failsafe`` (a camera that raises :class:`~ovs_jax.robot.cameras.CameraEnded`,
    a recording run out, ends the flight early); a thread streams the failsafe's
    setpoint every ``1 / setpoint_rate`` s throughout, whatever the ticks take
    (setpoints never stop while connected), in NumPy alone (:meth:`Failsafe.target`).
    Python's garbage collections skip the objects alive before the flight
    (:func:`~ovs_jax.runtime.frozen_gc`: a full one walked them for 208 ms while no
    setpoint went out). Times are seconds since the first state.

    Raises:
      TimeoutError: no heartbeat, no state or no acknowledgement within the link's
        timeout (nothing is armed then).
    """
    link.connect()
    guard = Failsafe(servo, **(failsafe or {}))
    end = time.monotonic() + link.timeout
    while (state := link.poll()) is None:
        if time.monotonic() > end:
            raise TimeoutError(
                f"no state (LOCAL_POSITION_NED, ATTITUDE_QUATERNION) from {link.url}"
            )
        time.sleep(0.02)
    t0 = link.state_time
    guard.state(state, 0.0)
    stop, sent, lock = threading.Event(), [0], threading.Lock()
    latest = [(state, 0.0)]  # the newest state and its time: the streamer reads the link

    def stream():
        next_t = time.monotonic()
        while not stop.is_set():
            new = link.poll()
            with lock:
                if new is not None:
                    latest[0] = (new, link.state_time - t0)
                    guard.state(*latest[0])
                _, sp = guard.target(time.monotonic() - t0)  # NumPy: never waits on JAX
            if sp is None:  # handed over to the autopilot's own failsafe: stop streaming
                link.heartbeat()
                stop.wait(1.0 / setpoint_rate)
                continue
            link.send_setpoint(sp)
            sent[0] += 1
            if sent[0] % max(int(setpoint_rate), 1) == 0:
                link.heartbeat()
            next_t += 1.0 / setpoint_rate
            stop.wait(max(next_t - time.monotonic(), 0.0))

    ticks, states = [], []
    streamer = threading.Thread(target=stream, daemon=True)
    with frozen_gc():  # no full collection walks the compiled programs' objects
        try:
            link.streaming = True
            streamer.start()
            time.sleep(0.5)  # setpoints before the mode switch
            link.arm()
            link.start_offboard()
            start = time.monotonic()
            while time.monotonic() - start < duration:
                frame_start = time.monotonic()
                with lock:
                    state, ts = latest[0]
                if states and ts <= states[-1][0]:  # no new state: the failsafe decides
                    time.sleep(max(1.0 / frame_rate - (time.monotonic() - frame_start), 0.0))
                    continue
                states.append((ts, state))
                try:
                    image, depth = camera(state)
                except CameraEnded:  # a recording ran out: the flight ends
                    break
                t = time.monotonic() - t0
                tick = servo.tick(image, depth, state, t)  # outside the lock: setpoints go on
                with lock:
                    guard.goal_seen(tick, t)
                ticks.append(tick)
                time.sleep(max(1.0 / frame_rate - (time.monotonic() - frame_start), 0.0))
        finally:
            stop.set()
            if streamer.is_alive():
                streamer.join(timeout=2.0)
            link.streaming = False
    return FlightLog(ticks, list(guard.events), sent[0], states)
