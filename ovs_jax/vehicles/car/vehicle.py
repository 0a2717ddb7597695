"""The kinematic car with a forward camera: the second
:class:`~ovs_jax.vehicles.FlatVehicle` (docs/design.md §10).

Flat outputs p = (x, y), the rear-axle position on the ground (m = 2); flat order
d = 3 (:mod:`.flatness`); boundary order b = 3 by default (p, ṗ, p̈, p⃛ fixed at both
ends, which the rest-to-rest boundary conditions need) or 2 for boundaries where the
car moves (python-control's ``flatsys`` fixes p, ṗ, p̈). Controls u = (v, φ): speed
[m/s] and steering angle [rad]. Forward driving only: a goal behind the car, or one
it would reach facing away, is refused (``check_problem``).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ...geometry.rotations import wrap_angle, yaw_rotation
from ...validation import (
    check_positive,
    is_concrete,
    is_host_value,
    read_only,
    register_checked_dataclass,
)
from ..base import sqrt_weight
from ..protocol import CostRowStructure, GoalBoundary, body_pose_jacobian
from ..state import State
from . import flatness as fl

__all__ = ["Car", "CarControls", "CarStart", "CarTrackingGains", "CarWeights"]


def _vec(default):
    return dataclasses.field(default_factory=lambda: np.asarray(default, dtype=float))


@register_checked_dataclass
@dataclasses.dataclass(frozen=True)
class CarWeights:
    """The car's cost weights (leaves: traced, batched, differentiated like the quadrotor's).

    Rows per sample (unscaled by h; :meth:`Car.cost_rows`):
    ``sqrt(R)(u - u_ref)`` on u = (v, φ), ``sqrt(w_φ) L max(|κ| - tan(φ_max)/L, 0)``
    (the steering limit, on the curvature κ = tan(φ)/L: unbounded, so that a cusp,
    where the speed passes through zero and κ → ∞, costs what it should; on φ itself
    the penalty would saturate at φ = ±π/2), ``sqrt(Q_p)(p - p_f)``, ``sqrt(Q_a) p̈``,
    ``sqrt(Q_v) ṗ`` and the image block with weight H.

    Attributes:
      control: ``(2,)`` R on (v, φ), > 0.
      control_reference: ``(2,)`` u_ref.
      position: ``(2,)`` Q_p; acceleration: ``(2,)`` Q_a; velocity: ``(2,)`` Q_v.
      image: H (0 gives PBVS).
      steering_bound_weight: w_φ.
    """

    control: jax.Array = _vec([1.0, 4.0])
    control_reference: jax.Array = _vec([0.0, 0.0])
    position: jax.Array = _vec([0.0, 0.0])
    acceleration: jax.Array = _vec([0.5, 0.5])
    velocity: jax.Array = _vec([0.0, 0.0])
    image: float | jax.Array = 1e-4
    steering_bound_weight: float | jax.Array = 1e4

    def __post_init__(self):
        for f in dataclasses.fields(self):
            val = getattr(self, f.name)
            if not is_host_value(val):
                continue
            shape = () if f.name in ("image", "steering_bound_weight") else (2,)
            arr = np.asarray(val, dtype=float)
            if arr.ndim == 0 and shape:
                arr = np.full(shape, float(arr))
            if arr.shape[arr.ndim - len(shape) :] != shape:
                raise ValueError(f"CarWeights.{f.name} must have shape {shape}, got {arr.shape}")
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"CarWeights.{f.name} must be finite, got {arr.tolist()}")
            if f.name != "control_reference" and np.any(arr < 0):
                raise ValueError(f"CarWeights.{f.name} must be >= 0, got {arr.tolist()}")
            if f.name == "control" and np.any(arr <= 0):
                raise ValueError(f"CarWeights.control must be > 0, got {arr.tolist()}")
            object.__setattr__(self, f.name, float(arr) if arr.ndim == 0 else arr)

    def replace(self, **changes) -> CarWeights:
        """Copy with some weights changed."""
        return dataclasses.replace(self, **changes)

    @classmethod
    def pbvs(cls, **changes) -> CarWeights:
        """The defaults with the image term off (H = 0)."""
        return cls(**{"image": 0.0, **changes})


class CarControls(NamedTuple):
    """The parts of u = (v, φ): ``speed (...)`` [m/s], ``steering (...)`` [rad]."""

    speed: jax.Array
    steering: jax.Array


@register_checked_dataclass
@dataclasses.dataclass(frozen=True)
class CarStart:
    """What the car's state does not fix but its start boundary needs: p̈ and p⃛ in the
    body frame (along the heading, to its left) from the plan being flown (MPC), so
    that consecutive plans join smoothly. Ignored when the car stands still (the rest
    boundary of :mod:`.flatness` is used). Every field a scalar (a leading batch dim
    batches the solve)."""

    acceleration_along: float | jax.Array = 0.0
    acceleration_left: float | jax.Array = 0.0
    jerk_along: float | jax.Array = 0.0
    jerk_left: float | jax.Array = 0.0


@dataclasses.dataclass(frozen=True)
class CarTrackingGains:
    """Gains of :meth:`Car.tracking_control`: speed ``v_r + k_s e_s`` and curvature
    ``κ_r + k_y e_y + k_θ e_θ`` (errors along, across the reference and in heading)."""

    along: float = 2.0
    lateral: float = 1.0
    heading: float = 2.0


_POSE_INDEX = np.array([0, 1, 2, 3, 6, 7])  # p, ṗ, p⃛ of a flattened (4, 2) sample
_STRUCTURE = CostRowStructure(
    dynamic_index=np.array([2, 3, 4, 5]),  # ṗ, p̈ enter the nonlinear rows
    diagonal_index=np.array([0, 1]),  # p enters the position rows only, linearly
    diagonal_rows=np.array([3, 4]),
)


@register_checked_dataclass
@dataclasses.dataclass(frozen=True)
class Car:
    """A kinematic car (rear-axle bicycle model) with a forward camera.

    Attributes:
      wheelbase: L [m] > 0.
      max_steering: φ_max [rad] in (0, π/2).
      camera_height: height of the body frame (the camera's origin) above the ground [m].
      launch_acceleration: a₀ [m/s²] > 0 and launch_jerk: j₀ [m/s³] > 0, the rest
        boundary conditions (:mod:`.flatness`).
      arrival_speed: speed at the goal [m/s] ≥ 0 (0: stop there).
      slip_damping: c [N·s/m] > 0: an external force F makes the car slip at F/c
        (the horizontal part; a kinematic car has no other response to a force).
      boundary_order: b ∈ {2, 3} (static); 2 only for boundaries where the car moves.
    """

    flat_dim: ClassVar[int] = 2
    flat_order: ClassVar[int] = 3
    num_controls: ClassVar[int] = 2
    pose_index: ClassVar[np.ndarray] = _POSE_INDEX
    flat_position_columns: ClassVar[tuple] = (0, 1)  # z: the constant camera height
    cost_structure: ClassVar[CostRowStructure] = _STRUCTURE

    wheelbase: float | jax.Array = 0.5
    max_steering: float | jax.Array = 0.5
    camera_height: float | jax.Array = 0.5
    launch_acceleration: float | jax.Array = 0.3
    launch_jerk: float | jax.Array = 0.3
    arrival_speed: float | jax.Array = 0.0
    slip_damping: float | jax.Array = 20.0
    boundary_order: int = dataclasses.field(default=3, metadata=dict(static=True))

    def __post_init__(self):
        if self.boundary_order not in (2, 3) or isinstance(self.boundary_order, bool):
            raise ValueError(f"Car.boundary_order must be 2 or 3, got {self.boundary_order!r}")
        leaves = [getattr(self, f.name) for f in dataclasses.fields(self)][:-1]
        if not all(is_host_value(v) for v in leaves) or any(np.ndim(v) > 0 for v in leaves):
            return
        for name in ("wheelbase", "camera_height", "launch_acceleration", "launch_jerk"):
            check_positive(getattr(self, name), f"Car.{name}")
        check_positive(self.slip_damping, "Car.slip_damping")
        check_positive(self.arrival_speed, "Car.arrival_speed", allow_zero=True)
        if not 0.0 < float(self.max_steering) < math.pi / 2:
            raise ValueError(f"Car.max_steering must be in (0, π/2) rad, got {self.max_steering}")
        if self.boundary_order == 2 and float(self.arrival_speed) <= 0:
            raise ValueError(
                "Car.boundary_order = 2 needs arrival_speed > 0: stopping at the goal needs "
                "b = 3 (p⃛ along the heading keeps the steering finite at rest)"
            )

    def replace(self, **changes) -> Car:
        """Copy with some fields changed."""
        return dataclasses.replace(self, **changes)

    @property
    def min_turning_radius(self):
        """``L / tan φ_max`` [m]."""
        return self.wheelbase / jnp.tan(self.max_steering)

    # ------------------------------------------------------------ flat-vehicle protocol

    def default_weights(self) -> CarWeights:
        """:class:`CarWeights` defaults (one shared, read-only instance)."""
        return _default_weights()

    def default_start(self) -> CarStart:
        """Zero body-frame acceleration and jerk (a car at rest launches anyway)."""
        return CarStart()

    def hover_start(self, state: State) -> CarStart:
        """A first plan: zero acceleration and jerk (from rest: the launch boundary)."""
        zero = jnp.zeros((), state.position.dtype)
        return CarStart(zero, zero, zero, zero)

    def flat_to_state_and_controls(self, flat):
        """Flat samples ``(..., 4, 2)`` → (State ``(...)`` at the camera height, u = (v, φ))."""
        speed, heading, _, steering, rate = fl.flat_components(flat, self.wheelbase)
        p = flat[..., 0, :]
        z = jnp.zeros_like(speed)
        state = State(
            jnp.stack([p[..., 0], p[..., 1], z + self.camera_height], -1),
            jnp.stack([flat[..., 1, 0], flat[..., 1, 1], z], -1),
            fl.rotation_from_heading(heading),
            jnp.stack([z, z, rate], -1),
        )
        return state, jnp.stack([speed, steering], -1)

    def named_controls(self, controls) -> CarControls:
        """u ``(..., 2)`` → :class:`CarControls`."""
        return CarControls(controls[..., 0], controls[..., 1])

    def body_pose(self, pose):
        """``pose = (p, ṗ, p⃛)`` ``(6,)`` → ((x, y, camera height), Rz(θ))."""
        flat = jnp.stack([pose[0:2], pose[2:4], jnp.zeros_like(pose[0:2]), pose[4:6]])
        heading = fl.flat_components(flat, self.wheelbase)[1]
        position = jnp.stack([pose[0], pose[1], jnp.zeros_like(pose[0]) + self.camera_height])
        return position, fl.rotation_from_heading(heading)

    def body_pose_jacobian(self, pose):
        """By forward-mode autodiff (:func:`~ovs_jax.vehicles.protocol.body_pose_jacobian`)."""
        return body_pose_jacobian(self, pose)

    def start_boundary(self, state: State, start: CarStart):
        """Flat derivatives 0..b at ``state``: moving (v = ṗ·h > 1 mm/s), ``(p, v h,
        R₂ a_B, R₂ j_B)`` with the body-frame parts of ``start`` turned to the measured
        heading; standing still, the launch ``(p, 0, a₀ h, j₀ h)``."""
        heading = fl.heading_from_rotation(state.rotation)
        h = jnp.stack([jnp.cos(heading), jnp.sin(heading)])
        n = jnp.stack([-h[1], h[0]])
        speed = jnp.maximum(jnp.dot(state.velocity[:2], h), 0.0)
        p = state.position[:2]
        acc = start.acceleration_along * h + start.acceleration_left * n
        jerk = start.jerk_along * h + start.jerk_left * n
        moving = jnp.stack([p, speed * h, acc, jerk])
        rest = fl.rest_boundary(
            p, heading, 1.0, self.launch_acceleration, self.launch_jerk, self.flat_order
        )
        rows = jnp.where(speed > 1e-3, moving, rest)
        return rows[: self.boundary_order + 1]

    def goal_boundary(self, goal_position, goal_yaw, start_flat, motion=None) -> GoalBoundary:
        """At the goal (x_f, y_f) with heading γ_f: stopped, the arrival rest boundary
        ``(p_f, 0, -a₀ h, j₀ h)``; with ``arrival_speed`` v_f > 0, ``(p_f, v_f h, 0, 0)``;
        a moving goal (``motion (b, 4)``: derivatives 1..b of (p, γ) at the goal) has
        their (x, y) columns as rows 1..b."""
        del start_flat
        if motion is not None:
            p = jnp.asarray(goal_position[:2])
            rows = jnp.concatenate([p[None], jnp.asarray(motion, p.dtype)[:, :2]])
            return GoalBoundary(rows[: self.boundary_order + 1], yaw_rotation(goal_yaw))
        p = goal_position[:2]
        h = jnp.stack([jnp.cos(goal_yaw), jnp.sin(goal_yaw)])
        zero = jnp.zeros_like(h)
        moving = jnp.stack([p, self.arrival_speed * h, zero, zero])
        rest = fl.rest_boundary(
            p, goal_yaw, -1.0, self.launch_acceleration, self.launch_jerk, self.flat_order
        )
        rows = jnp.where(self.arrival_speed > 0, moving, rest)
        return GoalBoundary(rows[: self.boundary_order + 1], yaw_rotation(goal_yaw))

    def align_flat(self, values, reference):
        """No angular flat outputs: ``values`` unchanged."""
        del reference
        return values

    def cost_rows(self, flat, weights: CarWeights, goal_position, goal_rotation):
        """The 9 rows of :class:`CarWeights` for flat samples ``(..., 4, 2)``."""
        del goal_rotation
        speed, _, curvature, steering, _ = fl.flat_components(flat, self.wheelbase)
        w = weights
        s_u, s_p = sqrt_weight(w.control), sqrt_weight(w.position)
        s_a, s_v = sqrt_weight(w.acceleration), sqrt_weight(w.velocity)
        return (
            s_u[0] * (speed - w.control_reference[0]),
            s_u[1] * (steering - w.control_reference[1]),
            sqrt_weight(w.steering_bound_weight)
            * self.wheelbase
            * jnp.maximum(jnp.abs(curvature) - jnp.tan(self.max_steering) / self.wheelbase, 0.0),
            *(s_p[i] * (flat[..., 0, i] - goal_position[i]) for i in range(2)),
            *(s_a[i] * flat[..., 2, i] for i in range(2)),
            *(s_v[i] * flat[..., 1, i] for i in range(2)),
        )

    def diagonal_scales(self, weights: CarWeights):
        """``sqrt(Q_p)`` ``(2,)``: the position rows' derivatives."""
        return sqrt_weight(weights.position)

    def start_from_plan(self, flat) -> CarStart:
        """Body-frame p̈ and p⃛ of a plan at a re-planning instant, ``flat (b+1, 2)``
        (p⃛ = 0 when b = 2)."""
        rows = jnp.concatenate([flat, jnp.zeros((4 - flat.shape[0], 2), flat.dtype)])
        heading = fl.flat_components(rows, self.wheelbase)[1]
        h = jnp.stack([jnp.cos(heading), jnp.sin(heading)])
        n = jnp.stack([-h[1], h[0]])
        return CarStart(
            jnp.dot(rows[2], h), jnp.dot(rows[2], n), jnp.dot(rows[3], h), jnp.dot(rows[3], n)
        )

    def check_problem(self, start: State, goal) -> None:
        """Refuse, before any solve, what a forward-driving car cannot do: a goal behind
        or beside the start heading, or one it would reach facing away from the start
        (both need reversing); a car at rest with ``boundary_order`` 2. Host values
        only (batched or traced problems are not checked)."""
        values = (start.position, start.rotation, start.velocity, goal.position, goal.yaw)
        if not all(is_concrete(v) for v in values):
            return
        pos, rot = np.asarray(start.position), np.asarray(start.rotation)
        gp, gy = np.asarray(goal.position), np.asarray(goal.yaw)
        if pos.ndim != 1 or gp.ndim != 1 or gy.ndim != 0:
            return
        heading = math.atan2(rot[1, 0], rot[0, 0])
        delta = gp[:2] - pos[:2]
        ahead = float(delta @ [math.cos(heading), math.sin(heading)])
        arrive = float(delta @ [math.cos(float(gy)), math.sin(float(gy))])
        if ahead <= 0.0 or arrive <= 0.0:
            raise ValueError(
                f"the goal {gp[:2].tolist()} (heading {float(gy):.3g} rad) is behind or beside "
                f"the car at {pos[:2].tolist()} (heading {heading:.3g} rad): reaching it needs "
                "reversing, which the car model does not do"
            )
        speed = float(np.asarray(start.velocity)[:2] @ [math.cos(heading), math.sin(heading)])
        if self.boundary_order == 2 and speed <= 1e-3:
            raise ValueError("Car.boundary_order = 2 cannot start at rest: use b = 3")

    def plan_feasible(self, flat):
        """Whether flat samples ``(K, 4, 2)`` respect the steering limit (0.01 rad slack:
        the limit is a soft penalty in the cost) wherever the car moves faster than
        0.1 m/s (at a standstill the path does not define the steering angle: the car
        sets it before it moves, as ``ControlBounds.steering_min_speed``): ``()``."""
        speed, _, _, steering, _ = fl.flat_components(flat, self.wheelbase)
        return jnp.all((jnp.abs(steering) <= self.max_steering + 1e-2) | (speed <= 0.1))

    def step(self, state: State, stage_controls, dt, force=None) -> State:
        """One RK4 step of the bicycle model with controls ``(3, 2)`` at t, t + dt/2,
        t + dt (φ clipped to ±φ_max, v ≥ 0) and slip ``F_xy / c`` from a force ``(3,)``."""
        u = jnp.stack(
            [
                jnp.maximum(stage_controls[:, 0], 0.0),
                jnp.clip(stage_controls[:, 1], -self.max_steering, self.max_steering),
            ],
            -1,
        )
        slip = jnp.zeros(2, u.dtype) if force is None else force[:2] / self.slip_damping
        x = jnp.concatenate([state.position[:2], fl.heading_from_rotation(state.rotation)[None]])

        def f(x, uk):
            v, phi = uk[0], uk[1]
            return jnp.stack(
                [
                    v * jnp.cos(x[2]) + slip[0],
                    v * jnp.sin(x[2]) + slip[1],
                    v * jnp.tan(phi) / self.wheelbase,
                ]
            )

        k1 = f(x, u[0])
        k2 = f(x + 0.5 * dt * k1, u[1])
        k3 = f(x + 0.5 * dt * k2, u[1])
        k4 = f(x + dt * k3, u[2])
        x1 = x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        v1, phi1 = u[2, 0], u[2, 1]
        h = jnp.stack([jnp.cos(x1[2]), jnp.sin(x1[2])])
        zero = jnp.zeros((), u.dtype)
        return State(
            jnp.stack([x1[0], x1[1], zero + self.camera_height]),
            jnp.stack([v1 * h[0], v1 * h[1], zero]),
            fl.rotation_from_heading(x1[2]),
            jnp.stack([zero, zero, v1 * jnp.tan(phi1) / self.wheelbase]),
        )

    def tracking_control(self, state: State, ref_flat, gains: CarTrackingGains | None = None):
        """Controls ``(2,)`` tracking the flat reference ``ref_flat (4, 2)``: speed
        ``v_r + k_s e_s``, steering ``atan(L(κ_r + k_y e_y + k_θ e_θ))`` with the errors
        along / across the reference heading and in heading."""
        gains = CarTrackingGains() if gains is None else gains
        v_r, th_r, k_r, _, _ = fl.flat_components(ref_flat, self.wheelbase)
        h = jnp.stack([jnp.cos(th_r), jnp.sin(th_r)])
        n = jnp.stack([-h[1], h[0]])
        e = ref_flat[0] - state.position[:2]
        e_th = wrap_angle(th_r - fl.heading_from_rotation(state.rotation))
        speed = jnp.maximum(v_r + gains.along * jnp.dot(e, h), 0.0)
        kappa = k_r + gains.lateral * jnp.dot(e, n) + gains.heading * e_th
        return jnp.stack([speed, jnp.arctan(self.wheelbase * kappa)])

    def effort_metrics(self, controls) -> dict:
        """``rms_speed`` [m/s] and ``rms_steering`` [rad] of applied controls ``(K, 2)``
        (None when K = 0)."""
        controls = np.asarray(controls)
        if controls.shape[0] == 0:
            return {"rms_speed": None, "rms_steering": None}
        return {
            "rms_speed": float(np.sqrt(np.mean(controls[:, 0] ** 2))),
            "rms_steering": float(np.sqrt(np.mean(controls[:, 1] ** 2))),
        }

    def control_series(self, controls) -> dict:
        """``speed`` and ``steering`` series of controls ``(K, 2)``."""
        controls = np.asarray(controls)
        return {"speed": controls[:, 0], "steering": controls[:, 1]}


@functools.lru_cache(maxsize=1)
def _default_weights() -> CarWeights:
    return read_only(CarWeights())
