"""Offboard control over MAVLink (ovs_jax.robot.mavlink) against the project's own
SITL quadrotor on localhost (ovs_jax.robot.sitl): heartbeat, setpoints streamed before
the mode switch, arm and offboard acknowledged, the servo's setpoints flown; stale
telemetry is a failsafe hold; a peer that never answers is a timeout, not a hang."""

import contextlib
import gc
import math
import socket
import time
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ovs_jax as ov
from ovs_jax import runtime
from ovs_jax.geometry.rotations import yaw_rotation
from ovs_jax.robot import frames
from ovs_jax.robot.mavlink import Offboard, fly_offboard, setpoint_to_ned, state_from_ned
from ovs_jax.robot.sitl import SitlQuadrotor
from ovs_jax.world import Renderer, load_scene, packaged_scene_path
from ovs_jax.world.scene import DEFAULT_SCENE


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_states_and_setpoints_convert_between_enu_flu_and_ned_frd():
    r = np.asarray(yaw_rotation(0.4))
    state = ov.State(
        np.array([1.0, 2.0, 3.0]), np.array([0.5, -0.2, 0.1]), r, np.array([0.1, 0.2, 0.3])
    )
    q = np.asarray(frames.quaternion_from_rotation(frames.attitude_to_ned_frd(r)))
    back = state_from_ned(
        frames.enu_to_ned(state.position), frames.enu_to_ned(state.velocity), q,
        frames.flu_to_frd(state.angular_velocity),
    )  # fmt: skip
    for field in ("position", "velocity", "rotation", "angular_velocity"):
        np.testing.assert_allclose(getattr(back, field), getattr(state, field), atol=1e-12)
    flat = np.zeros((5, 4))
    flat[0] = [1.0, 2.0, 3.0, 0.4]
    p, v, a, yaw = setpoint_to_ned(flat)
    np.testing.assert_allclose(p, [2.0, 1.0, -3.0])
    assert yaw == pytest.approx(math.pi / 2 - 0.4)


def test_the_streaming_conversions_make_no_jax_call():
    """NumPy in, NumPy out: the conversions a streaming thread makes never dispatch to
    JAX (no transfer under ``jax.transfer_guard("disallow")``) and agree with the JAX
    path (JAX arrays in) to 1e-15."""
    rng = np.random.default_rng(3)
    q = rng.normal(size=4)
    v, flat = rng.normal(size=3), rng.normal(size=(5, 4))
    with jax.transfer_guard("disallow"):
        host = state_from_ned(v, 2 * v, q, 3 * v)
        ned = setpoint_to_ned(flat)
        r = frames.rotation_from_quaternion(q)
        back = frames.quaternion_from_rotation(r)
    fields = jax.tree_util.tree_leaves(host)
    assert all(isinstance(a, np.ndarray) for a in (*fields, *ned[:3], r, back))
    dev = [jnp.asarray(a) for a in (v, q, flat)]
    np.testing.assert_allclose(r, frames.rotation_from_quaternion(dev[1]), atol=1e-15)
    np.testing.assert_allclose(back, frames.quaternion_from_rotation(jnp.asarray(r)), atol=1e-15)
    np.testing.assert_allclose(host.rotation, frames.attitude_from_ned_frd(jnp.asarray(r)),
                               atol=1e-15)  # fmt: skip
    np.testing.assert_allclose(host.position, frames.ned_to_enu(dev[0]), atol=1e-15)
    np.testing.assert_allclose(host.angular_velocity, frames.frd_to_flu(3 * dev[0]), atol=1e-15)
    np.testing.assert_allclose(ned[3], frames.yaw_to_ned(dev[2][0, 3]), atol=1e-15)


def test_a_peer_that_never_answers_is_a_timeout():
    link = Offboard(f"udpout:127.0.0.1:{_free_port()}", timeout=1.0)
    start = time.monotonic()
    with pytest.raises(TimeoutError, match="no heartbeat from udpout"):
        link.connect()
    assert time.monotonic() - start < 3.0
    link.close()
    with pytest.raises(ValueError, match="timeout"):
        Offboard("udpout:127.0.0.1:1", timeout=0.0)


@pytest.fixture(scope="module")
def world():
    scenario = ov.Scenario.default()
    renderer = Renderer(load_scene(packaged_scene_path(DEFAULT_SCENE)), scenario.camera)
    goal = renderer(np.asarray(scenario.goal.position), np.asarray(yaw_rotation(0.0)))
    servo = ov.Servo(goal.bgr, scenario.camera, t_f=4.0, deadline=math.inf, replan_from="reference")
    return renderer, servo


def _fly(world, duration, pause_at=None):
    """A flight of the servo through a fresh SITL quadrotor; its telemetry pauses at
    camera frame ``pause_at``. Checks that the SITL's loop and the flight both held
    the garbage collector frozen at every frame (``runtime.frozen_gc``), and that it
    is unfrozen after."""
    renderer, servo = world
    servo.reset()
    port = _free_port()
    sitl = SitlQuadrotor(f"udpin:127.0.0.1:{port}").start()
    seen, frozen = [], []

    def camera(state):  # the rendered world at the reported pose
        seen.append(state)
        frozen.append(runtime._FROZEN[0])  # the frozen_gc blocks open: the SITL's, the flight's
        if len(seen) == pause_at:
            sitl.pause_telemetry()
        view = renderer(np.asarray(state.position), np.asarray(state.rotation))
        return view.bgr, view.depth

    link = Offboard(f"udpout:127.0.0.1:{port}", timeout=10.0)
    try:
        log = fly_offboard(link, servo, camera, duration=duration)
    finally:
        sitl.stop()
        link.close()
    assert set(frozen) == {2} and gc.get_freeze_count() == 0  # frozen in flight, not after
    return log, sitl


def test_the_servo_flies_the_sitl_quadrotor_offboard(world):
    log, sitl = _fly(world, 3.5)
    assert sitl.armed and ov.robot.mavlink.MAV.MAV_CMD_DO_SET_MODE in sitl.commands
    assert log.setpoints >= 100 and sitl.setpoints >= 100  # 50 Hz for 4 s
    assert 0.0 < sitl.max_sent_gap < 1.0  # the gaps between the setpoints' send stamps
    assert sum(t.replanned for t in log.ticks) >= 3 and log.events == []
    x = [float(np.asarray(s.position)[0]) for _, s in log.states]
    assert x[-1] - x[0] > 0.3  # toward the goal at (8, 2, 2)


def test_stale_telemetry_holds_and_setpoints_go_on(world):
    log, sitl = _fly(world, 1.5, pause_at=2)
    assert [(e.previous, e.mode) for e in log.events][:1] == [("servo", "hold")]
    assert log.setpoints >= 30 and sitl.setpoints >= 30  # streamed through the hold
    assert len(log.ticks) <= 4  # no tick on a stale state (10 Hz would be 15)


def test_a_starved_sitl_keeps_real_time(monkeypatch):
    """Each pass of the SITL's loop 30 ms late (three control periods; its thread
    starved beside the servo): it still simulates one step per period of wall time."""
    from ovs_jax.robot import sitl as module

    sitl = SitlQuadrotor(f"udpin:127.0.0.1:{_free_port()}")
    steps, step = [], module._track_and_step
    monkeypatch.setattr(module, "_track_and_step", lambda *a: steps.append(1) or step(*a))
    late = types.SimpleNamespace(monotonic=time.monotonic, sleep=lambda s: time.sleep(s + 0.03))
    monkeypatch.setattr(module, "time", late)
    monkeypatch.setattr(module, "frozen_gc", contextlib.nullcontext)  # time the loop alone
    start = time.monotonic()
    sitl.run(duration=0.6)
    elapsed = time.monotonic() - start
    sitl.conn.close()
    assert abs(len(steps) - elapsed * sitl.rate) <= 5 and sitl.dropped_time == 0.0


def test_the_sitl_limits_tilt_and_thrust_as_px4():
    """The SITL's tracking controller (PX4_GAINS): within PX4's limits the thrust is
    the unlimited controller's; a reference far to the side and below (a free fall
    and more) is chased tilted at most 45°, the thrust pointing up at no less than
    0.24 of the hover thrust, where the unlimited controller turns the vehicle over."""
    from ovs_jax.robot.sitl import PX4_GAINS
    from ovs_jax.vehicles.quadrotor import TrackingGains

    vehicle = ov.vehicles.default_vehicle()
    at_rest = ov.State.at_rest([0.0, 0.0, 2.0], 0.0)
    hover = vehicle.mass * float(np.linalg.norm(np.asarray(vehicle.gravity_vector)))
    near, far = np.zeros((5, 4)), np.zeros((5, 4))
    near[0, :3] = [0.3, 0.1, 2.2]
    far[0, :3], far[2, 2] = [20.0, 0.0, -20.0], -15.0
    free = TrackingGains()
    np.testing.assert_allclose(
        vehicle.tracking_control(at_rest, near, PX4_GAINS),
        vehicle.tracking_control(at_rest, near, free),
        atol=1e-12,
    )
    assert vehicle.tracking_control(at_rest, far, free)[3] == 0.0  # f points down: a flip
    assert vehicle.tracking_control(at_rest, far, PX4_GAINS)[3] > 0.0
    f = np.asarray(ov.vehicles.quadrotor.tracking._limited_thrust(
        np.array([40.0, 0.0, -30.0]), vehicle, PX4_GAINS))  # fmt: skip
    assert math.degrees(math.atan2(f[0], f[2])) == pytest.approx(45.0)
    assert np.linalg.norm(f) == pytest.approx(0.24 * hover)
