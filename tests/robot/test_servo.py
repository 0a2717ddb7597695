"""The streaming servo (ovs_jax.robot.Servo): what the rendered loop decides at a frame
is what the servo decides at a tick of the same image, depth, state and time; it
compiles at construction, keeps its plan when a re-plan is late or has no goal
pose, gives setpoints at any time and refuses bad input in one line."""

import math

import jax
import numpy as np
import pytest

import ovs_jax as ov
from ovs_jax.geometry.rotations import yaw_rotation
from ovs_jax.simulation import servo as servo_module
from ovs_jax.world import Renderer, load_scene, packaged_scene_path
from ovs_jax.world.scene import DEFAULT_SCENE

FRAMES = 4  # rendered frames compared with the servo's ticks


class _Enough(Exception):
    """Stops the rendered trial after FRAMES frames."""


@pytest.fixture(scope="module")
def world():
    scenario = ov.Scenario.default()
    renderer = Renderer(load_scene(packaged_scene_path(DEFAULT_SCENE)), scenario.camera)
    goal = scenario.goal
    goal_view = renderer(np.asarray(goal.position), np.asarray(yaw_rotation(float(goal.yaw))))
    return scenario, renderer, goal_view


@pytest.fixture(scope="module")
def servo(world):
    scenario, _, goal_view = world
    return ov.Servo(goal_view.bgr, scenario.camera, t_f=4.0, deadline=math.inf, seed=0)


@pytest.fixture(scope="module")
def loop_ticks(world):
    """The first FRAMES frames of a rendered OVS trial (seed 0, t_f 4 s): each frame's
    event (state, view, the plan the loop flies from there) and the ticks of the
    servo the loop called (``Servo.tick`` wrapped)."""
    scenario, renderer, goal_view = world
    landmarks = ov.perception.goal_landmarks(
        goal_view.bgr, goal_view.depth, scenario.camera, scenario.goal, max_landmarks=100
    )
    events, ticks = [], []
    tick = servo_module.Servo.tick

    def observe(event):
        events.append(event)
        if len(events) == FRAMES:
            raise _Enough

    def spy(self, image, depth, state, t):
        ticks.append((t, tick(self, image, depth, state, t)))
        return ticks[-1][1]

    with pytest.MonkeyPatch.context() as patch, pytest.raises(_Enough):
        patch.setattr(servo_module.Servo, "tick", spy)
        ov.simulation.run_rendered_trial(
            scenario, renderer, goal_view.bgr, landmarks, 4.0, ov.Weights(), 0, observer=observe
        )
    return events, ticks


@pytest.fixture(scope="module")
def loop_frames(loop_ticks):
    """The events of :func:`loop_ticks`."""
    return loop_ticks[0]


def test_the_rendered_loop_flies_the_plans_of_its_servo(loop_ticks):
    """The rendered loop's OVS is a servo: one tick per frame at t = i Δt, and the plan
    each frame flies is the tick's, exactly; frame 0 plans cold, later ticks warm."""
    events, ticks = loop_ticks
    assert [t for t, _ in ticks] == [event.time for event in events]
    for event, (_, tick) in zip(events, ticks, strict=True):
        assert tick.replanned and tick.reason is None
        np.testing.assert_array_equal(
            np.asarray(event.plan.control_points), np.asarray(tick.plan.control_points)
        )
        assert tick.frame.count == event.pose.num_inliers and tick.pose is event.pose


def test_the_servo_decides_what_the_rendered_loop_decides(servo, world, loop_frames):
    """Fed the loop's images, depths, states and times, a servo of its own (compiled at
    construction) flies the plans the rendered loop flies (to 1e-8), with no compile
    at its first tick."""
    _, renderer, _ = world
    servo.reset()
    compiled = servo_module._decide._cache_size()
    for event in loop_frames:
        view = renderer(np.asarray(event.state.position), np.asarray(event.state.rotation))
        tick = servo.tick(view.bgr, view.depth, event.state, event.time)
        assert tick.replanned and tick.reason is None and tick.pose.ok
        np.testing.assert_allclose(
            np.asarray(tick.plan.control_points),
            np.asarray(event.plan.control_points),
            rtol=1e-8,
            atol=1e-8,
        )
        assert tick.plan_time == event.time
        assert set(tick.timing) == {"sense_s", "plan_s", "total_s"}
    assert servo_module._decide._cache_size() == compiled


def test_setpoints_at_any_time_and_a_late_replan_keeps_the_plan(servo, world, loop_frames):
    """Setpoints come from the plan flown, at any time (hovering past its end); a
    re-plan past the deadline or without a goal pose is not flown, and says why."""
    _, renderer, _ = world
    servo.reset()
    first = loop_frames[0]
    view = renderer(np.asarray(first.state.position), np.asarray(first.state.rotation))
    tick = servo.tick(view.bgr, view.depth, first.state, 0.0)
    sp = servo.setpoint(0.0)
    np.testing.assert_allclose(sp.state.position, first.state.position, atol=1e-9)
    assert sp.flat.shape == (5, 4) and sp.controls.shape == (4,)
    assert sp.controls[3] > 0  # the thrust (after the three torques)
    end = servo.setpoint(100.0)
    np.testing.assert_allclose(end.state.velocity, 0.0, atol=1e-9)
    np.testing.assert_allclose(end.flat[0], servo.setpoint(50.0).flat[0])
    for t in (-1.0, 0.0, 1.3, 3.9, 100.0):  # the stream's NumPy twin of the setpoint
        with jax.transfer_guard("disallow"):
            flat = servo.flat_setpoint(t)
        np.testing.assert_allclose(flat, servo.setpoint(t).flat, rtol=1e-10, atol=1e-10)
    servo.deadline = 0.0  # every re-plan is late
    later = loop_frames[1]
    view = renderer(np.asarray(later.state.position), np.asarray(later.state.rotation))
    late = servo.tick(view.bgr, view.depth, later.state, later.time)
    assert not late.replanned and late.reason.startswith("late:")
    assert late.plan is tick.plan and late.plan_time == 0.0
    servo.deadline = math.inf
    blank = np.zeros_like(view.bgr)
    lost = servo.tick(blank, view.depth, later.state, later.time + 0.1)
    assert not lost.replanned and lost.reason.startswith("no goal pose")
    assert lost.plan is tick.plan


def test_bad_input_is_one_line(servo, world):
    scenario, renderer, goal_view = world
    servo.reset()
    state = ov.State.at_rest([0.0, 0.0, 2.0], 0.0)
    depth = goal_view.depth
    with pytest.raises(ValueError, match="uint8 image"):
        servo.tick(goal_view.bgr.astype(float), depth, state, 0.0)
    with pytest.raises(ValueError, match="the camera 640x480"):
        servo.tick(goal_view.bgr[:100], depth[:100], state, 0.0)
    with pytest.raises(ValueError, match="sizes differ"):
        servo.tick(goal_view.bgr, depth[:, :100], state, 0.0)
    with pytest.raises(ValueError, match="without NaN"):
        servo.tick(goal_view.bgr, np.full_like(depth, np.nan), state, 0.0)
    with pytest.raises(TypeError, match="ovs_jax.State"):
        servo.tick(goal_view.bgr, depth, "state", 0.0)
    with pytest.raises(RuntimeError, match="no plan yet"):
        servo.setpoint(0.0)
    servo.tick(goal_view.bgr, depth, state, 1.0)
    with pytest.raises(ValueError, match="not after the last tick"):
        servo.tick(goal_view.bgr, depth, state, 1.0)
    with pytest.raises(ValueError, match="fewer than the 8"):
        ov.Servo(np.zeros_like(goal_view.bgr), scenario.camera, t_f=4.0, warm_up=False)
    with pytest.raises(ValueError, match="t_f"):
        ov.Servo(goal_view.bgr, scenario.camera, t_f=-1.0, warm_up=False)
    with pytest.raises(ValueError, match="goal_image is 640x100, the camera 640x480"):
        ov.Servo(goal_view.bgr[:100], scenario.camera, t_f=4.0, warm_up=False)
    with pytest.raises(TypeError, match="errors must be an ovs_jax.SensorErrors"):
        ov.Servo(goal_view.bgr, scenario.camera, t_f=4.0, warm_up=False, errors=0.1)


def test_replans_from_the_reference_unless_the_estimate_is_far(servo, world, loop_frames):
    """``replan_from="reference"``: a re-plan starts at the flown plan's state at the
    tick, not at an estimate 0.3 m off it; an estimate beyond ``reset_distance`` (0.5
    m) is planned from."""
    _, renderer, _ = world
    first, later = loop_frames[0], loop_frames[1]
    views = [renderer(np.asarray(f.state.position), np.asarray(f.state.rotation))
             for f in (first, later)]  # fmt: skip
    servo.replan_from = "reference"
    try:
        for offset, expect_reference in ((0.3, True), (0.8, False)):
            servo.reset()
            tick = servo.tick(views[0].bgr, views[0].depth, first.state, 0.0)
            reference = servo_module.sample_plan(tick.plan, 0.0, later.time, servo.vehicle)
            s = later.state
            shifted = np.asarray(s.position) + np.array([0.0, offset, 0.0])
            moved = ov.State(shifted, s.velocity, s.rotation, s.angular_velocity)
            out = servo.tick(views[1].bgr, views[1].depth, moved, later.time)
            assert out.replanned, out.reason
            start = np.asarray(out.plan.position)[0]
            expect = reference.state.position if expect_reference else moved.position
            np.testing.assert_allclose(start, expect, atol=1e-6)
    finally:
        servo.replan_from = "state"
    with pytest.raises(ValueError, match="replan_from"):
        ov.Servo(views[0].bgr, servo.camera, t_f=4.0, warm_up=False, replan_from="plan")


def test_a_goal_that_jumps_is_not_flown_until_it_persists(servo, world, loop_frames):
    """``goal_jump``: a goal pose whose goal lies 2 m from the last one flown (the
    estimate 2 m off) keeps the plan, twice; the third in a row is taken."""
    _, renderer, _ = world
    first, later = loop_frames[0], loop_frames[1]
    views = [renderer(np.asarray(f.state.position), np.asarray(f.state.rotation))
             for f in (first, later)]  # fmt: skip
    s = later.state
    moved = ov.State(np.asarray(s.position) + np.array([2.0, 0.0, 0.0]), s.velocity,
                     s.rotation, s.angular_velocity)  # fmt: skip
    servo.goal_jump = 1.0
    try:
        servo.reset()
        assert servo.tick(views[0].bgr, views[0].depth, first.state, 0.0).replanned
        kept = servo.plan
        reasons = [servo.tick(views[1].bgr, views[1].depth, moved, later.time + 0.01 * k)
                   for k in range(servo_module.GOAL_JUMP_PATIENCE)]  # fmt: skip
        for tick in reasons[:-1]:
            assert not tick.replanned and "implausible goal pose" in tick.reason
            assert tick.plan is kept
        assert reasons[-1].replanned, reasons[-1].reason
    finally:
        servo.goal_jump = None
    with pytest.raises(ValueError, match="goal_jump"):
        ov.Servo(views[0].bgr, servo.camera, t_f=4.0, warm_up=False, goal_jump=-1.0)


def test_a_lead_starts_replans_later_from_the_predicted_state(servo, world, loop_frames):
    """``latency``: with a lead of 0.2 s a re-plan starts 0.2 s after its frame, from
    the flown plan's state then (``"reference"``) or the estimate moved on at its
    velocity (``"state"``), and the plan before it flies until it starts;
    ``"measured"`` starts the first plan when it is ready and leads by the ticks'
    median duration."""
    _, renderer, _ = world
    first, later = loop_frames[0], loop_frames[1]
    views = [renderer(np.asarray(f.state.position), np.asarray(f.state.rotation))
             for f in (first, later)]  # fmt: skip
    lead = 0.2
    try:
        servo.latency = lead
        for replan_from in ("reference", "state"):
            servo.replan_from = replan_from
            servo.reset()
            tick = servo.tick(views[0].bgr, views[0].depth, first.state, 0.0)
            assert tick.plan_time == lead
            out = servo.tick(views[1].bgr, views[1].depth, later.state, later.time)
            assert out.replanned and out.plan_time == later.time + lead, out.reason
            start = np.asarray(out.plan.position)[0]
            if replan_from == "reference":
                expect = servo_module.sample_plan(tick.plan, lead, later.time + lead,
                                                  servo.vehicle).state.position  # fmt: skip
            else:
                s = later.state
                expect = np.asarray(s.position) + lead * np.asarray(s.velocity)
            np.testing.assert_allclose(start, expect, atol=1e-6)
            before = later.time + lead - 0.01  # the first plan still flies
            np.testing.assert_allclose(
                servo.setpoint(before).flat,
                servo_module.sample_plan(tick.plan, lead, before, servo.vehicle).flat,
            )
            after = later.time + lead + 0.01
            np.testing.assert_allclose(
                servo.setpoint(after).flat,
                servo_module.sample_plan(out.plan, out.plan_time, after, servo.vehicle).flat,
            )
            if replan_from == "reference":  # a tick before that plan starts, whose own
                t = later.time + 0.05  # re-plan starts after it: from that plan then
                third = servo.tick(views[1].bgr, views[1].depth, later.state, t)
                assert third.replanned and t < out.plan_time < t + lead, third.reason
                expect = servo_module.sample_plan(out.plan, out.plan_time, t + lead,
                                                  servo.vehicle).state.position  # fmt: skip
                np.testing.assert_allclose(np.asarray(third.plan.position)[0], expect, atol=1e-6)
        servo.latency = "measured"
        servo.reset()
        tick = servo.tick(views[0].bgr, views[0].depth, first.state, 0.0)
        assert 0.0 < tick.plan_time <= tick.timing["total_s"] + 1e-9
        assert servo._lead() == float(np.median(servo._durations)) > 0.0
    finally:
        servo.latency, servo.replan_from = 0.0, "state"
    for bad in (-0.1, math.nan, "auto"):
        with pytest.raises(ValueError, match="latency"):
            ov.Servo(views[0].bgr, servo.camera, t_f=4.0, warm_up=False, latency=bad)


def test_converged_only_and_an_attitude_far_from_the_reference(servo, world, loop_frames,
                                                               monkeypatch):  # fmt: skip
    """``converged_only``: a re-plan stopped at the iteration cap is not flown (the
    plan goes on); ``reset_angle``: a reference whose attitude is further than it from
    the estimate's is not planned from (the estimate is)."""
    _, renderer, _ = world
    first, later = loop_frames[0], loop_frames[1]
    views = [renderer(np.asarray(f.state.position), np.asarray(f.state.rotation))
             for f in (first, later)]  # fmt: skip
    decide = servo_module._decide

    def capped(*args):
        out, ok, _ = decide(*args)
        return out, ok, np.int32(ov.planning.SolverStatus.MAX_ITERATIONS)

    try:
        servo.reset()
        servo.tick(views[0].bgr, views[0].depth, first.state, 0.0)
        kept = servo.plan
        monkeypatch.setattr(servo_module, "_decide", capped)
        servo.converged_only = True
        out = servo.tick(views[1].bgr, views[1].depth, later.state, later.time)
        assert not out.replanned and out.reason == "re-plan not ok (MAX_ITERATIONS)"
        assert out.plan is kept
        servo.converged_only = False
        assert servo.tick(views[1].bgr, views[1].depth, later.state, later.time + 0.01).replanned
        monkeypatch.setattr(servo_module, "_decide", decide)
        servo.replan_from = "reference"
        s = later.state
        turned = ov.State(s.position, s.velocity, np.asarray(yaw_rotation(1.0)) @ s.rotation,
                          s.angular_velocity)  # fmt: skip
        for reset_angle, from_estimate in ((math.pi / 4, True), (1.5, False)):
            servo.reset_angle = reset_angle  # the estimate is turned 1 rad off
            servo.reset()
            tick = servo.tick(views[0].bgr, views[0].depth, first.state, 0.0)
            out = servo.tick(views[1].bgr, views[1].depth, turned, later.time)
            reference = servo_module.sample_plan(tick.plan, 0.0, later.time, servo.vehicle)
            expect = s.position if from_estimate else reference.state.position
            np.testing.assert_allclose(np.asarray(out.plan.position)[0], expect, atol=1e-6)
    finally:
        servo.converged_only, servo.replan_from, servo.reset_angle = False, "state", math.pi / 4


FLOOR = 1.0  # [m]: the plans from the default start (z = 2 m) dip below it unconstrained


@pytest.fixture(scope="module")
def floored(world):
    """A servo whose every plan keeps z(t) >= FLOOR (a hard MinAltitude)."""
    scenario, _, goal_view = world
    options = ov.MPCOptions.for_fidelity("rendered", constraints=(ov.planning.MinAltitude(FLOOR),))
    return ov.Servo(goal_view.bgr, scenario.camera, t_f=4.0, deadline=math.inf, options=options)


def _lowest(plan) -> float:
    """The lowest z of ``plan`` over 4,001 times of [0, t_f]."""
    tau = np.linspace(0.0, float(plan.t_f), 4001)
    flat = ov.planning.bezier.evaluate_held(plan.control_points, tau, plan.t_f, 0)
    return float(np.min(np.asarray(flat)[0, :, 2]))


def test_a_clearance_keeps_every_plan_and_setpoint_above_the_floor(servo, floored, world,
                                                                   loop_frames):  # fmt: skip
    """With ``options.constraints = (MinAltitude(h),)`` every plan the servo flies is
    CONVERGED with z(t) >= h at every sampled t (where the unconstrained servo's plans
    of the same frames dip below h), and so are its setpoints; a re-plan from a state
    below the floor is not flown and says by how much the start violates it."""
    _, renderer, _ = world
    servo.reset()
    floored.reset()
    for event in loop_frames[:2]:
        view = renderer(np.asarray(event.state.position), np.asarray(event.state.rotation))
        free = servo.tick(view.bgr, view.depth, event.state, event.time)
        tick = floored.tick(view.bgr, view.depth, event.state, event.time)
        assert free.replanned and _lowest(free.plan) < FLOOR - 0.3
        assert tick.replanned and tick.status == ov.planning.SolverStatus.CONVERGED
        assert _lowest(tick.plan) >= FLOOR - 1e-9
        for t in np.linspace(event.time, event.time + 4.0, 9):
            assert floored.setpoint(float(t)).state.position[2] >= FLOOR - 1e-9
    low = ov.State.at_rest([0.0, 0.0, FLOOR - 0.5], 0.0)
    view = renderer(np.asarray(low.position), np.asarray(low.rotation))
    out = floored.tick(view.bgr, view.depth, low, 1.0)
    assert not out.replanned
    assert out.reason.endswith(": the start violates MinAltitude by 0.5)"), out.reason
