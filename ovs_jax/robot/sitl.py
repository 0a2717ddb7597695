"""The project's simulated quadrotor as a MAVLink vehicle on localhost (software in
the loop; an edge module: sockets, threads, the wall clock).

:class:`SitlQuadrotor` answers as PX4 does what :class:`~ovs_jax.robot.mavlink.Offboard`
asks: it sends its heartbeat (1 Hz; ``custom_mode`` says whether it is in offboard
mode), ``LOCAL_POSITION_NED`` and ``ATTITUDE_QUATERNION`` (NED world, FRD body) at
``telemetry_rate``, acknowledges ``MAV_CMD_COMPONENT_ARM_DISARM`` and, only while
setpoints are streaming, ``MAV_CMD_DO_SET_MODE`` to offboard (PX4 refuses the switch
without them), and leaves offboard mode for a hold when no setpoint came for
``offboard_timeout`` (0.5 s: PX4 leaves below 2 Hz). In offboard mode its position
controller tracks the latest ``SET_POSITION_TARGET_LOCAL_NED`` (position, velocity,
acceleration, yaw) with the quadrotor's tracking controller
(:meth:`~ovs_jax.Quadrotor.tracking_control`: the flat reference's position,
velocity and acceleration with zero jerk and snap, as PX4's position controller
takes position, velocity and acceleration targets, with PX4's default tilt limit of
45° and thrust floor, :data:`PX4_GAINS`), integrated with RK4 at ``rate`` in real
time (a pass of its loop that comes late, its thread starved of the CPU, simulates
every period the wall clock moved on: a vehicle's physics does not wait); otherwise
it holds where it was. Telemetry can be paused
(:meth:`SitlQuadrotor.pause_telemetry`) to exercise the failsafe.
"""

from __future__ import annotations

import functools
import math
import threading
import time

import jax
import jax.numpy as jnp
import numpy as np
from pymavlink import mavutil

from ..runtime import frozen_gc
from ..vehicles.defaults import default_vehicle
from ..vehicles.quadrotor import TrackingGains
from ..vehicles.state import State
from .frames import (
    attitude_to_ned_frd,
    enu_to_ned,
    flu_to_frd,
    quaternion_from_rotation,
    yaw_from_ned,
)
from .mavlink import PX4_OFFBOARD

__all__ = ["PX4_GAINS", "SitlQuadrotor"]

MAV = mavutil.mavlink
MAX_CATCH_UP_STEPS = 100
"""The most control periods one pass of the loop simulates to catch up with the wall
clock (1 s at 100 Hz); a longer stall is dropped (:attr:`SitlQuadrotor.dropped_time`)."""
PX4_GAINS = TrackingGains(max_tilt=math.radians(45.0), min_thrust=0.24)
"""The SITL's tracking controller: the default gains under PX4's default limits
(``MPC_TILTMAX_AIR`` 45°; ``MPC_THR_MIN`` 0.12 of full thrust at a hover thrust
``MPC_THR_HOVER`` of 0.5: 0.24 of the hover thrust)."""


@functools.partial(jax.jit, static_argnames=("gains",))
def _track_and_step(state, ref_flat, dt, vehicle, gains=PX4_GAINS):
    """One control period: the tracking controller's controls, held over an RK4 step."""
    u = vehicle.tracking_control(state, ref_flat, gains)
    return vehicle.step(state, jnp.stack([u, u, u]), dt)


class SitlQuadrotor:
    """The simulated quadrotor behind a MAVLink link (module docstring).

    Args:
      url: where it listens (``udpin:127.0.0.1:PORT``: the offboard side connects
        with ``udpout:127.0.0.1:PORT``).
      start: its first state (default: at rest at (0, 0, 2) m, heading 0).
      rate: simulation and control rate [Hz]; telemetry_rate: [Hz].
      offboard_timeout: no setpoint for this long leaves offboard mode [s].
    """

    def __init__(
        self,
        url: str,
        *,
        start: State | None = None,
        rate: float = 100.0,
        telemetry_rate: float = 50.0,
        offboard_timeout: float = 0.5,
        vehicle=None,
    ):
        self.url = url
        self.conn = mavutil.mavlink_connection(url, source_system=1, source_component=1)
        self.vehicle = default_vehicle() if vehicle is None else vehicle
        start = State.at_rest([0.0, 0.0, 2.0], 0.0) if start is None else start
        self.state = jax.tree_util.tree_map(lambda a: jnp.asarray(a, float), start)
        self.rate, self.telemetry_rate = float(rate), float(telemetry_rate)
        self.offboard_timeout = float(offboard_timeout)
        self.armed = self.offboard = False
        self.setpoints = 0
        self.max_setpoint_gap = 0.0  # the longest time between two setpoints received [s]
        self.dropped_time = 0.0  # wall time not simulated: stalls past MAX_CATCH_UP_STEPS [s]
        # the longest gap between two setpoints as sent (their time_boot_ms stamps) [s]:
        # against max_setpoint_gap, it tells a stream's gap from this loop's own stall
        self.max_sent_gap = 0.0
        self._sent_ms = None
        self.commands: list = []
        self._target = None  # (time, ref_flat (5, 4))
        self._hold = self._hold_reference()
        self._paused = threading.Event()
        self._stop = threading.Event()
        self._thread = None
        _track_and_step(self.state, self._hold, 1.0 / self.rate, self.vehicle)  # compile now

    # -- the vehicle ---------------------------------------------------------------------

    def _hold_reference(self):
        """Hover where the vehicle is, at its heading: a flat reference (5, 4)."""
        r = np.asarray(self.state.rotation)
        ref = np.zeros((5, 4))
        ref[0, :3] = np.asarray(self.state.position)
        ref[0, 3] = np.arctan2(r[1, 0], r[0, 0])
        return jnp.asarray(ref)

    def _reference(self, now: float):
        if self.offboard and self._target is not None:
            if now - self._target[0] > self.offboard_timeout:
                self.offboard = False  # PX4 leaves offboard mode without setpoints
                self._hold = self._hold_reference()
            else:
                return self._target[1]
        return self._hold

    # -- messages ------------------------------------------------------------------------

    def _handle(self, msg, now: float) -> None:
        kind = msg.get_type()
        if kind == "SET_POSITION_TARGET_LOCAL_NED":
            ref = np.zeros((5, 4))
            ref[0, :3] = np.asarray(enu_to_ned(np.array([msg.x, msg.y, msg.z])))
            ref[1, :3] = np.asarray(enu_to_ned(np.array([msg.vx, msg.vy, msg.vz])))
            ref[2, :3] = np.asarray(enu_to_ned(np.array([msg.afx, msg.afy, msg.afz])))
            ref[0, 3] = float(yaw_from_ned(msg.yaw))
            if self._target is not None:
                self.max_setpoint_gap = max(self.max_setpoint_gap, now - self._target[0])
            if self._sent_ms is not None:  # (the stamps wrap at 2³² ms)
                gap = ((msg.time_boot_ms - self._sent_ms) & 0xFFFFFFFF) * 1e-3
                self.max_sent_gap = max(self.max_sent_gap, gap)
            self._sent_ms = msg.time_boot_ms
            self._target = (now, jnp.asarray(ref))
            self.setpoints += 1
        elif kind == "COMMAND_LONG":
            self.commands.append(msg.command)
            result = MAV.MAV_RESULT_UNSUPPORTED
            if msg.command == MAV.MAV_CMD_COMPONENT_ARM_DISARM:
                self.armed, result = msg.param1 > 0.5, MAV.MAV_RESULT_ACCEPTED
            elif msg.command == MAV.MAV_CMD_DO_SET_MODE and int(msg.param2) == PX4_OFFBOARD:
                streaming = (
                    self._target is not None and now - self._target[0] < self.offboard_timeout
                )
                if self.armed and streaming:
                    self.offboard, result = True, MAV.MAV_RESULT_ACCEPTED
                else:
                    result = MAV.MAV_RESULT_DENIED
            self.conn.mav.command_ack_send(msg.command, result)

    def _telemetry(self, boot_ms: int) -> None:
        s = self.state
        p = np.asarray(enu_to_ned(np.asarray(s.position)))
        v = np.asarray(enu_to_ned(np.asarray(s.velocity)))
        q = np.asarray(quaternion_from_rotation(attitude_to_ned_frd(np.asarray(s.rotation))))
        w = np.asarray(flu_to_frd(np.asarray(s.angular_velocity)))
        self.conn.mav.local_position_ned_send(
            boot_ms, *(float(x) for x in p), *(float(x) for x in v)
        )
        self.conn.mav.attitude_quaternion_send(
            boot_ms, *(float(x) for x in q), *(float(x) for x in w)
        )

    # -- the loop ------------------------------------------------------------------------

    def run(self, duration: float | None = None) -> None:
        """Simulate in real time until :meth:`stop` (or for ``duration`` seconds),
        Python's garbage collections skipping the objects alive before it
        (:func:`~ovs_jax.runtime.frozen_gc`: no long pause walks them)."""
        with frozen_gc():
            self._run(duration)

    def _run(self, duration: float | None) -> None:
        dt = 1.0 / self.rate
        start = last_tel = time.monotonic()
        last_beat = start - 1.0  # the first heartbeat as soon as a peer is seen
        simulated = start  # the wall time simulated up to
        peer = False
        while not self._stop.is_set():
            now = time.monotonic()
            if duration is not None and now - start > duration:
                break
            while (msg := self.conn.recv_match(blocking=False)) is not None:
                peer = True
                self._handle(msg, now)
            # real time: as many steps as the wall clock moved on (a thread starved of the
            # CPU catches up; beyond MAX_CATCH_UP_STEPS the time is dropped and counted)
            reference, steps = self._reference(now), 0
            while simulated + dt <= now:
                if steps == MAX_CATCH_UP_STEPS:
                    self.dropped_time += now - simulated
                    simulated = now
                    break
                self.state = _track_and_step(self.state, reference, dt, self.vehicle)
                simulated, steps = simulated + dt, steps + 1
            boot_ms = int((now - start) * 1e3)
            if peer and now - last_beat >= 1.0:
                mode = PX4_OFFBOARD << 16 if self.offboard else 0
                base = MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
                    MAV.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0
                )
                self.conn.mav.heartbeat_send(
                    MAV.MAV_TYPE_QUADROTOR, MAV.MAV_AUTOPILOT_PX4, base, mode, MAV.MAV_STATE_ACTIVE
                )
                last_beat = now
            if peer and now - last_tel >= 1.0 / self.telemetry_rate and not self._paused.is_set():
                self._telemetry(boot_ms)
                last_tel = now
            time.sleep(max(simulated + dt - time.monotonic(), 0.0))  # till the next step

    def start(self) -> SitlQuadrotor:
        """Run in a background thread; returns itself."""
        self._stop.clear()
        self._thread = threading.Thread(target=self.run, daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the thread and close the link."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self.conn.close()

    def pause_telemetry(self, paused: bool = True) -> None:
        """Stop (or resume) sending position and attitude: the offboard side's state
        goes stale (its failsafe holds, then lands)."""
        if paused:
            self._paused.set()
        else:
            self._paused.clear()
