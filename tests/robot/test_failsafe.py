"""The failsafe around the servo (ovs_jax.robot.failsafe): hold after 0.5 s without a
state estimate, land after 2 s or after the goal has been lost, never without a
setpoint, every change of mode an event."""

import jax
import numpy as np
import pytest

import ovs_jax as ov
from ovs_jax.robot.failsafe import Failsafe

CAMERA = ov.Camera.default()
GOAL = np.random.default_rng(0).integers(0, 256, (CAMERA.height, CAMERA.width, 3), np.uint8)


@pytest.fixture
def guard():
    """A failsafe around a servo that has no plan (not compiled: none is needed)."""
    return Failsafe(ov.Servo(GOAL, CAMERA, t_f=4.0, warm_up=False))


def _at(x, y, z, yaw=0.3):
    return ov.State.at_rest([x, y, z], yaw)


def test_hold_then_land_without_state_estimates(guard):
    with pytest.raises(RuntimeError, match="no state estimate yet"):
        guard.setpoint(0.0)
    guard.state(_at(1.0, 2.0, 3.0), 0.0)
    mode, sp = guard.setpoint(0.4)
    assert mode == "servo" and guard.events == []  # no plan yet: it holds where it is
    np.testing.assert_allclose(sp.state.position, [1.0, 2.0, 3.0])
    assert sp.flat[0, 3] == pytest.approx(0.3)
    assert sp.controls[3] == pytest.approx(0.5 * 9.81)  # hover thrust
    mode, sp = guard.setpoint(0.6)
    assert mode == "hold" and guard.events[-1].reason == "no state estimate for 0.60 s"
    guard.state(_at(1.5, 2.0, 3.0), 0.7)  # the estimate is back
    assert guard.mode == "servo" and guard.events[-1].mode == "servo"
    mode, sp = guard.setpoint(2.8)
    assert mode == "land" and guard.events[-1].previous == "servo"
    np.testing.assert_allclose(sp.state.position, [1.5, 2.0, 3.0])
    mode, sp = guard.setpoint(3.8)
    np.testing.assert_allclose(sp.state.position, [1.5, 2.0, 2.5])
    np.testing.assert_allclose(sp.state.velocity, [0.0, 0.0, -0.5])
    mode, sp = guard.setpoint(20.0)
    assert mode == "land" and sp.state.position[2] == 0.0 and sp.state.velocity[2] == 0.0
    guard.state(_at(1.5, 2.0, 0.0), 20.1)  # a landed vehicle stays landed
    assert guard.setpoint(20.2)[0] == "land"
    assert [e.mode for e in guard.events] == ["hold", "servo", "land"]
    guard.reset()
    assert guard.mode == "servo" and guard.events == []


def test_the_streamed_target_is_the_setpoints_flat_outputs_without_jax(guard):
    """``target(t)`` (what the MAVLink thread streams) has the mode and flat outputs
    of ``setpoint(t)`` in hold and land, computed with no JAX call."""
    guard.state(_at(1.0, 2.0, 3.0), 0.0)
    for t in (0.4, 0.6, 2.5, 3.5):
        with jax.transfer_guard("disallow"):
            mode, flat = guard.target(t)
        assert isinstance(flat, np.ndarray)
        assert (mode, flat.tolist()) == (guard.mode, guard.setpoint(t)[1].flat.tolist())
    assert mode == "land" and flat[0, 2] == pytest.approx(3.0 - 0.5 * (3.5 - 0.6))  # from the hold


def test_a_lost_goal_lands(guard):
    for t in np.arange(0.0, 3.05, 0.1):  # fresh states, but no goal pose ever measured
        guard.state(_at(0.0, 0.0, 2.0), float(t))
        mode, _ = guard.setpoint(float(t))
    assert mode == "land" and guard.events[-1].reason.startswith("no goal pose for 3.0")


def test_the_last_stage_can_be_the_autopilots_own_failsafe(guard):
    handover = Failsafe(guard.servo, loss="autopilot")
    handover.state(_at(0.0, 0.0, 2.0), 0.0)
    assert handover.setpoint(0.6)[0] == "hold"
    assert handover.setpoint(2.1) == ("autopilot", None)  # no setpoint: the autopilot's turn
    assert handover.events[-1].mode == "autopilot"


def test_bad_failsafe_options_are_refused(guard):
    servo = guard.servo
    with pytest.raises(ValueError, match="hold_after"):
        Failsafe(servo, hold_after=-1.0)
    with pytest.raises(ValueError, match="must be after hold_after"):
        Failsafe(servo, hold_after=2.0, land_after=1.0)
    with pytest.raises(ValueError, match="'land' or 'autopilot'"):
        Failsafe(servo, loss="crash")
    with pytest.raises(TypeError, match="ovs_jax.Servo"):
        Failsafe("servo")
    car = ov.Servo(GOAL, CAMERA, t_f=4.0, vehicle=ov.Car(), warm_up=False)
    with pytest.raises(ValueError, match=r"\(x, y, z, yaw\) vehicle"):
        Failsafe(car)
