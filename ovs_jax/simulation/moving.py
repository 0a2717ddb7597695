"""Servoing to a moving target in ideal fidelity: a quadrotor meets a textured
platform carried by a car and keeps the relative pose (docs/design.md §15).

The platform is a box on the car's roof; the camera (the default front camera) sees
its textured back face. The car drives a constant-turn path from the origin (a
straight road at yaw rate 0; its curvature checked against the car's steering
limit). The goal image is the back face seen from the desired relative pose
(:class:`MovingScenario.offset`: behind the face at its centre's height, heading
with the car).

At every frame the loop (:mod:`.loop`, :func:`.ideal_loop.closed_loop_trial`)
measures the platform's landmarks where the target is then (:func:`.ideal_loop.
scene_at`); the goal pose estimated from them is the desired pose relative to the
target *now*, so the target's world pose is that pose less the offset. The
controller — :class:`~.controllers.MPCController` itself, with :class:`MovingTarget`
as its goal source — filters those poses with the constant-turn EKF
(:class:`~ovs_jax.perception.target_filter.ConstantTurnFilter`), then re-plans to the
goal the prediction carries to the plan's end
(:class:`~ovs_jax.planning.moving_goal.TargetMotion`: the end moving with the
target, the image term's landmarks moved with it at every sample). No ground truth
reaches the controller. Past the meeting time it keeps re-planning over
``min_horizon`` to the receding prediction (it never stops at the goal). The IBVS
baseline (:class:`TargetIBVSController`) feeds the prediction's velocity forward.
The rendered fidelity (:mod:`.moving_rendered`) drives the same controllers from
rendered images.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry.camera import Camera, in_view, project_points
from ..geometry.rotations import yaw_rotation
from ..perception.target_filter import (
    ConstantTurnFilter,
    TargetEstimate,
    world_pose_of_target,
)
from ..planning import bezier as bz
from ..planning.moving_goal import TargetMotion, goal_pose_derivatives, rigid_motion
from ..servoing.ibvs import IBVSGains, ibvs_command, normalized_goal_features, virtual_features
from ..validation import check_int, check_positive
from ..vehicles.defaults import default_vehicle
from ..vehicles.state import HoverGoal, State
from .controllers import NO_SOLVE, MPCController
from .loop import TrialScene, TrialTrace
from .mpc import tree_where
from .types import MPCOptions, Scenario
from .velocity import fly_velocity

__all__ = [
    "MEETING_RULES",
    "MovingScenario",
    "TargetControllerSpec",
    "MovingTarget",
    "TargetIBVSController",
    "meeting_errors",
    "moving_scene",
    "platform_landmarks",
]


@dataclasses.dataclass(frozen=True)
class MovingScenario:
    """A moving-target trial (module docstring); lengths [m], angles [rad]. A
    :class:`~ovs_jax.simulation.types.TrialScenario` like :class:`~ovs_jax.Scenario`:
    ``start``, ``goal`` (the desired pose at t = 0), ``camera``, ``vehicle`` and the
    ``goal_motion`` the goal moves with.

    Attributes:
      speed: the car's speed v [m/s] (≥ 0).
      yaw_rate: its yaw rate ω [rad/s] (0: a straight road).
      meet_time: t_f, when the plan meets the target [s].
      follow_time: how long the vehicle keeps the relative pose after it [s].
      offset: ``(3,)`` the desired vehicle position in the target's frame (x forward,
        z up from the ground): 3 m behind the back face, at its centre's height.
      start_offset: ``(3,)`` where the vehicle starts (at rest, heading with the car)
        in the target's frame at t = 0.
      box: ``(length, width, height)`` of the platform box, its ``floor`` height (the
        car's roof) and ``num_landmarks`` points of its back face's texture.
      bounds: ``(x_min, x_max, y_min, y_max)``: the scene's ground; the target's path
        must stay on it.
      wheelbase, max_steering: the car's (its curvature |ω/v| must be at most
        tan(max_steering)/wheelbase).
    """

    speed: float = 2.0
    yaw_rate: float = 0.0
    meet_time: float = 4.0
    follow_time: float = 2.0
    offset: tuple = (-3.6, 0.0, 1.3)
    start_offset: tuple = (-7.6, 1.0, 2.0)
    box: tuple = (1.2, 1.2, 1.0)
    floor: float = 0.8
    num_landmarks: int = 60
    bounds: tuple = (-15.0, 45.0, -30.0, 30.0)
    wheelbase: float = 0.33
    max_steering: float = 0.5

    def __post_init__(self):
        check_positive(self.speed, "MovingScenario.speed", allow_zero=True)
        check_positive(self.meet_time, "MovingScenario.meet_time")
        check_positive(self.follow_time, "MovingScenario.follow_time", allow_zero=True)
        check_int(self.num_landmarks, "MovingScenario.num_landmarks", minimum=8)
        for name in ("box",):
            for v in getattr(self, name):
                check_positive(v, f"MovingScenario.{name}")
        if not math.isfinite(self.yaw_rate):
            raise ValueError(f"MovingScenario.yaw_rate must be finite, got {self.yaw_rate}")
        limit = math.tan(self.max_steering) / self.wheelbase
        if self.speed > 0 and abs(self.yaw_rate) / self.speed > limit + 1e-12:
            raise ValueError(
                f"the car cannot drive a curvature of {abs(self.yaw_rate) / self.speed:.3g} "
                f"1/m (yaw rate {self.yaw_rate} rad/s at {self.speed} m/s): its steering "
                f"limit allows {limit:.3g} 1/m"
            )
        length, width, height = self.box
        x, y, z = self.offset
        if abs(x) <= length / 2 and abs(y) <= width / 2 and self.floor <= z <= self.floor + height:
            raise ValueError(
                f"the desired relative position {self.offset} is inside the platform box"
            )
        if x >= -length / 2:
            raise ValueError(
                f"the desired relative position {self.offset} must be behind the platform's "
                f"back face (x < {-length / 2}): the camera sees that face"
            )
        path = self.target_path(np.linspace(0.0, self.duration, 64))
        x0, x1, y0, y1 = self.bounds
        out = (path[:, 0] < x0) | (path[:, 0] > x1) | (path[:, 1] < y0) | (path[:, 1] > y1)
        if out.any():
            t_out = float(np.linspace(0.0, self.duration, 64)[np.argmax(out)])
            raise ValueError(
                f"the target's path leaves the scene's ground {self.bounds} at t = "
                f"{t_out:.2f} s (at {path[np.argmax(out)].round(2).tolist()})"
            )

    @property
    def duration(self) -> float:
        """A trial's length: ``meet_time + follow_time`` [s]."""
        return float(self.meet_time + self.follow_time)

    @property
    def goal_motion(self) -> TargetMotion:
        """The target's true motion from t = 0 (origin, heading 0): the goal moves
        with it (the :class:`~ovs_jax.simulation.types.TrialScenario` protocol)."""
        z = np.zeros(())
        return TargetMotion(
            np.zeros(3), z, np.asarray(float(self.speed)), np.asarray(float(self.yaw_rate))
        )

    def target_path(self, times) -> np.ndarray:
        """The target's reference point at ``times (T,)``: ``(T, 3)`` (host)."""
        motion = self.goal_motion
        return np.stack([np.asarray(rigid_motion(motion, float(t))[1]) for t in times])

    @property
    def start(self) -> State:
        """The vehicle's start: at rest at :attr:`start_offset`, heading 0."""
        return State.at_rest(np.asarray(self.start_offset, float), 0.0)

    def meeting_scenario(self) -> Scenario:
        """The trial as a static :class:`~ovs_jax.Scenario` (what a
        :class:`~ovs_jax.simulation.TrialRecord` is built with): the start, the desired
        pose the true target carries to the meeting time ``meet_time`` (heading
        with it), the default camera and quadrotor."""
        goal = self.goal
        flat = goal_pose_derivatives(self.goal_motion, goal.position, goal.yaw, self.meet_time, 0)
        pose = np.asarray(flat)[0]
        meeting = HoverGoal(pose[:3], float(pose[3]))
        return Scenario(self.start, meeting, self.camera, self.vehicle)

    @property
    def goal(self) -> HoverGoal:
        """The desired pose at t = 0 (the target at the origin): :attr:`offset`, yaw 0."""
        return HoverGoal(np.asarray(self.offset, float), 0.0)

    @property
    def camera(self) -> Camera:
        """The camera on the vehicle: :meth:`~ovs_jax.Camera.default`."""
        return Camera.default()

    @property
    def vehicle(self):
        """The vehicle: the default quadrotor."""
        return default_vehicle()


def platform_landmarks(scenario: MovingScenario, seed: int = 0) -> np.ndarray:
    """``num_landmarks`` points of the texture of the platform's back face, in the
    target's frame at t = 0 (the face ``x = -length/2``, ``|y| ≤ width/2``,
    ``floor ≤ z ≤ floor + height``), drawn uniformly with ``seed`` (5 % margins):
    ``(M, 3)``."""
    length, width, height = scenario.box
    rng = np.random.default_rng(seed)
    u = rng.uniform(-0.45, 0.45, (scenario.num_landmarks, 2))
    x = np.full(scenario.num_landmarks, -length / 2)
    return np.stack([x, u[:, 0] * width, scenario.floor + (0.5 + u[:, 1]) * height], -1)


def moving_scene(scenario: MovingScenario, camera: Camera | None = None, vehicle=None):
    """The :class:`~ovs_jax.simulation.loop.TrialScene` of ``scenario``: the vehicle's
    start, the goal pose at t = 0, the platform's landmarks at t = 0 and their goal
    pixels (the goal image: the back face seen from the desired relative pose; every
    landmark must be in view there), the camera, the vehicle and the target's true
    motion (which only the measurement reads)."""
    camera = Camera.default() if camera is None else camera
    vehicle = default_vehicle() if vehicle is None else vehicle
    points = platform_landmarks(scenario)
    goal = scenario.goal
    proj = project_points(camera, points, goal.position, np.asarray(yaw_rotation(0.0)))
    seen = np.asarray(in_view(camera, proj.pixels, proj.depth))
    if not seen.all():
        raise ValueError(
            f"{int((~seen).sum())} of the platform's landmarks are outside the goal image "
            f"seen from the desired relative position {scenario.offset}"
        )
    dtype = jnp.result_type(float)
    return TrialScene(
        jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), scenario.start),
        HoverGoal(jnp.asarray(goal.position, dtype), jnp.asarray(0.0, dtype)),
        jnp.asarray(points, dtype),
        jnp.asarray(proj.pixels, dtype),
        camera,
        vehicle,
        jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), scenario.goal_motion),
    )


def _target_of_goal(goal: HoverGoal, offset):
    """The target's world pose ``(p_x, p_y, ψ)`` whose desired relative pose is ``goal``:
    the target seen from the goal at ``-offset``, heading with it
    (:func:`~ovs_jax.perception.target_filter.world_pose_of_target`)."""
    return world_pose_of_target(goal.position, goal.yaw, -offset, jnp.zeros_like(goal.yaw))


MEETING_RULES = ("hold", "recede", "shrink")
"""What the MPC does in the last ``min_horizon`` before t_f (:class:`MovingTarget`'s
``meeting``; :meth:`MovingTarget.horizon`, :meth:`MovingTarget.accept`)."""


class MovingTarget(NamedTuple):
    """The goal source of :class:`~.controllers.MPCController` for a moving target
    (module docstring): the constant-turn filter's belief about the target, updated
    with the target pose each frame's goal pose implies, gives the goal now and the
    target's motion for the plan; its rules say which re-plans fly. No ground truth
    reaches it.

    Attributes:
      offset: ``(3,)`` the desired relative position (the task, not the truth).
      target_filter: the :class:`~ovs_jax.perception.target_filter.ConstantTurnFilter`.
      max_tilt: a re-plan that tilts the body further than this at a sample is not
        flown [rad] (a short re-plan near the meeting can ask for a flip).
      meeting: the rule in the last ``min_horizon`` before t_f (:data:`MEETING_RULES`;
        :meth:`horizon`, :meth:`accept`).
      follow_horizon: the re-plan horizon after t_f [s] (None: the floor).
    """

    offset: jax.Array
    target_filter: ConstantTurnFilter = ConstantTurnFilter()
    max_tilt: float = math.pi / 3
    meeting: str = "hold"
    follow_horizon: float | None = None

    stops_at_goal = False

    def initial(self, frame, dtype):
        """The first belief: the frame-0 target pose, speed and yaw rate 0 (uncertain)."""
        return self.target_filter.initial(_target_of_goal(frame.goal, self.offset))

    def update(self, belief, frame, i, period):
        """The belief predicted one ``period`` (from frame 1 on), then updated with the
        frame's target pose where one was measured (only predicted otherwise)."""
        predicted = self.target_filter.predict(belief, period)
        belief = tree_where(i > 0, predicted, belief)
        z = _target_of_goal(frame.goal, self.offset)
        return self.target_filter.update(belief, z, frame.pose_ok)

    def goal(self, belief: TargetEstimate, frame):
        """``(frame, motion)``: the frame with the goal the belief's mean predicts now
        (the offset from the target, heading with it), and the target's motion from
        now (:class:`~ovs_jax.planning.moving_goal.TargetMotion`)."""
        x, y, psi, v, w = (belief.mean[i] for i in range(5))
        center = jnp.stack([x, y, jnp.zeros((), x.dtype)])
        goal = HoverGoal(center + yaw_rotation(psi) @ self.offset, psi)
        return frame._replace(goal=goal), TargetMotion(center, psi, v, w)

    def horizon(self, horizon, t, t_f, floor, period):
        """The re-plan horizon: ``max(t_f - t, floor)`` as given before t_f (``"shrink"``:
        ``t_f - t``), ``follow_horizon`` after it when set."""
        before = t < t_f - 1e-6 * period
        if self.follow_horizon is not None:
            horizon = jnp.where(before, horizon, self.follow_horizon)
        if self.meeting == "shrink":
            horizon = jnp.where(before, t_f - t, horizon)
        return horizon

    def accept(self, plan, ok, t, t_f, floor, period, vehicle):
        """``(fly, ok)``: a re-plan flies when it is ok, keeps the body within
        ``max_tilt`` of upright, and — with ``"hold"`` — is not one of the last
        ``floor`` before t_f, where the plan that ends at t_f flies on (those frames
        count as ok)."""
        eps = 1e-6 * period
        flat = bz.evaluate(plan.control_points, plan.times, plan.t_f, vehicle.flat_order)
        state, _ = vehicle.flat_to_state_and_controls(jnp.moveaxis(flat, 0, 1))
        ok = ok & jnp.all(state.rotation[:, 2, 2] >= jnp.cos(self.max_tilt))
        before = t < t_f - eps
        hold = (self.meeting == "hold") & before & (t_f - t < floor - eps)
        return ok & ~hold, ok | hold


class TargetIBVSController(NamedTuple):
    """IBVS to a moving target: the command of
    :func:`~ovs_jax.servoing.ibvs.ibvs_command` (the limits of ``t_f`` over the
    measured start distance) plus, fed forward from the filter's belief, the desired
    pose's velocity ``v (cos ψ, sin ψ, 0) + ω ẑ × R_z(ψ) offset`` and the target's
    yaw rate ω, flown by :func:`~ovs_jax.simulation.velocity.fly_velocity`. Its
    carry is ``(reference velocity (3,), TargetEstimate, start distance ())``."""

    options: MPCOptions
    target: MovingTarget
    gains: IBVSGains = IBVSGains()

    stops_at_goal = False
    fails_without_features = True
    records_plans = "none"
    row_shape = (1, 3)

    def start(self, t_f, frame, fixed, camera, key):
        """A zero reference velocity, the first belief, the measured start distance."""
        dtype = fixed.points.dtype
        distance = jnp.linalg.norm(frame.goal.position - fixed.start.position)
        return jnp.zeros(3, dtype), self.target.initial(frame, dtype), distance

    def can_fly(self, carry):
        """IBVS always has a command."""
        return jnp.asarray(True)

    def act(self, carry, state, frame, i, t, t_f, key, fixed, camera):
        """One frame: the belief predicted and updated as the MPC's is, the IBVS command
        of the frame's pixels, depths and goal pixels (rotated into W by the heading)
        plus the desired pose's velocity and the target's yaw rate from the belief,
        flown for a period."""
        v_ref, estimate, distance = carry
        estimate = self.target.update(estimate, frame, i, self.options.replan_period)
        limits = self.gains.limits(t_f, distance, self.options.goal_tolerance)
        s, depth = virtual_features(camera, frame.pixels, frame.depth, state.rotation)
        s_goal = normalized_goal_features(camera, frame.goal_pixels)
        v_g, rate = ibvs_command(
            s,
            depth,
            s_goal,
            frame.mask,
            camera.body_to_camera,
            limits,
            self.gains,
            t + self.options.replan_period,
        )
        psi, v, w = estimate.mean[2], estimate.mean[3], estimate.mean[4]
        zero = jnp.zeros((), psi.dtype)
        # the desired point's velocity: the target's, plus ω ẑ × its lever arm R_z(ψ) offset
        arm = yaw_rotation(psi) @ self.target.offset
        target_velocity = jnp.stack(
            [v * jnp.cos(psi) - w * arm[1], v * jnp.sin(psi) + w * arm[0], zero]
        )
        yaw = jnp.arctan2(state.rotation[1, 0], state.rotation[0, 0])
        v_cmd = yaw_rotation(yaw) @ v_g + target_velocity
        flight, v_ref = fly_velocity(
            state,
            v_ref,
            v_cmd,
            rate + w,
            limits.max_acceleration,
            jax.random.fold_in(key, i),
            fixed.vehicle,
            self.options,
        )
        row = jnp.zeros((1, 3), state.position.dtype)
        return (v_ref, estimate, distance), flight, row, jnp.asarray(frame.pose_ok), NO_SOLVE


@dataclasses.dataclass(frozen=True)
class TargetControllerSpec:
    """The moving target's controller as the loops build it (hashable, static in the
    compiled loops; :func:`~ovs_jax.simulation.controllers.controller_for`):
    ``spec(weights, options, num_replans)`` is the
    :class:`~.controllers.MPCController` (OVS or PBVS by the weights) with a
    :class:`MovingTarget` goal source for ``method="mpc"``, a :class:`TargetIBVSController`
    (weights unused) for ``"ibvs"``; ``offset``: the desired relative position (3,);
    ``meeting``: the MPC's rule before t_f (:data:`MEETING_RULES`); ``follow_horizon``:
    its re-plan horizon after t_f [s] (None: ``options.min_horizon``)."""

    method: str
    offset: tuple
    meeting: str = "hold"  # MovingTarget's rules
    follow_horizon: float | None = None

    def __post_init__(self):
        if self.method not in ("mpc", "ibvs"):
            raise ValueError(f"method must be 'mpc' or 'ibvs', got {self.method!r}")
        if self.meeting not in MEETING_RULES:
            raise ValueError(f"meeting must be one of {MEETING_RULES}, got {self.meeting!r}")
        if len(self.offset) != 3 or not all(math.isfinite(x) for x in self.offset):
            raise ValueError(f"offset must be 3 finite numbers, got {self.offset!r}")
        if self.follow_horizon is not None:
            check_positive(self.follow_horizon, "follow_horizon")

    def __call__(self, weights, options: MPCOptions, num_replans: int = 0):
        """The controller of these weights and options: the MPC with the moving target
        as its goal source, or the moving target's IBVS."""
        target = MovingTarget(
            jnp.asarray(self.offset), meeting=self.meeting, follow_horizon=self.follow_horizon
        )
        if self.method == "ibvs":
            return TargetIBVSController(options, target)
        return MPCController(weights, options, goal_source=target)


def meeting_errors(
    trace: TrialTrace, scenario: MovingScenario, options: MPCOptions, tolerance: float = 0.1
) -> dict:
    """The relative errors of a batch of moving-target trials (host arrays, leading dim
    B), against the desired pose ``g(t)`` the true target carries
    (:func:`~ovs_jax.planning.moving_goal.goal_pose_derivatives`):

    * ``position``, ``velocity``: ``|p - g|`` [m] and ``|ṗ - ġ|`` [m/s] at the meeting
      time t_f (the vehicle's velocity from central differences of its positions at
      the control rate);
    * ``follow_position``: the rms of ``|p - g|`` over the frames of the follow window
      after t_f [m];
    * ``time_to_meet``: the first time ``|p - g| <= tolerance`` [s] (None-like NaN if
      never).

    NaN where a trial failed before the time a figure needs."""
    rows = trace.rows
    b, r, s = np.shape(rows.positions)[:3]
    dt = options.control_period
    start = np.asarray(trace.start_position)[:, None]
    flown = np.concatenate([start, np.asarray(rows.positions).reshape(b, r * s, 3)], axis=1)
    motion, goal = scenario.goal_motion, scenario.goal
    times = dt * np.arange(flown.shape[1])
    desired = jax.jit(
        jax.vmap(lambda t: goal_pose_derivatives(motion, goal.position, goal.yaw, t, 1))
    )
    d = np.asarray(desired(jnp.asarray(times)))  # (T, 2, 4)
    gap = np.linalg.norm(flown - d[None, :, 0, :3], axis=-1)  # (B, T)
    k_meet = int(round(scenario.meet_time / dt))
    vel = (flown[:, k_meet + 1] - flown[:, k_meet - 1]) / (2 * dt)
    follow = np.arange(k_meet, flown.shape[1], s)
    failed = np.asarray(trace.failed)
    fail_t = np.where(failed, np.asarray(trace.failure_time), np.inf)
    early = fail_t < scenario.meet_time
    late = fail_t < scenario.duration
    flew = times[None, :] <= np.minimum(fail_t, scenario.duration)[:, None]
    within = (gap <= tolerance) & flew
    met = within.any(axis=1)
    return {
        "position": np.where(early, np.nan, gap[:, k_meet]),
        "velocity": np.where(early, np.nan, np.linalg.norm(vel - d[k_meet, 1, :3], axis=-1)),
        "follow_position": np.where(late, np.nan, np.sqrt(np.mean(gap[:, follow] ** 2, axis=-1))),
        "time_to_meet": np.where(met, times[np.argmax(within, axis=1)], np.nan),
    }
