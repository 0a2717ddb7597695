"""The quadrotor with a body-fixed camera: the :class:`~ovs_jax.vehicles.FlatVehicle`
of the paper (docs/design.md §3).

Flat outputs ``(x, y, z, γ)`` (m = 4), boundary order b = 3 (p, v, R, ω fixed at
both ends), flat order d = 4 (the torques need the snap). Controls
``u = (τ_x, τ_y, τ_z, T)``. The maps live in :mod:`.flatness`, the dynamics in
:mod:`.dynamics`, the cost rows in :mod:`.cost_rows`; this class ties them to the
protocol and holds the physical parameters (its pytree leaves).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ...geometry.rotations import vee, wrap_angle, yaw_rotation
from ...validation import check_positive, is_host_value, read_only, register_checked_dataclass
from ..protocol import CostRowStructure, GoalBoundary
from ..state import State
from . import cost_rows, dynamics, flatness, tracking
from .weights import Weights

__all__ = ["Quadrotor", "QuadrotorControls", "StartDerivatives"]


@functools.lru_cache(maxsize=1)
def _default_weights() -> Weights:
    """The default :class:`Weights`, built (and validated) once; read-only."""
    return read_only(Weights())


class QuadrotorControls(NamedTuple):
    """The parts of ``u = (τ_x, τ_y, τ_z, T)``: ``torque (..., 3)`` [N·m], ``thrust (...)`` [N]."""

    torque: jax.Array
    thrust: jax.Array


@register_checked_dataclass
@dataclasses.dataclass(frozen=True)
class StartDerivatives:
    """What a quadrotor's state does not fix but its start boundary needs.

    The thrust T and its rate Ṫ depend on the control being applied, the yaw
    acceleration and jerk γ̈, γ⃛ on τ_z and its rate (docs/design.md §3). MPC passes
    the values of the plan being flown, so that consecutive plans join smoothly.

    Attributes:
      thrust: T [N] ``(...)``, or None for the altitude-hold thrust ``m|g|/max(R_33, 0.5)``.
      thrust_rate: Ṫ [N/s]; yaw_acceleration: γ̈ [rad/s²]; yaw_jerk: γ⃛ [rad/s³].
    """

    thrust: jax.Array | None = None
    thrust_rate: float | jax.Array = 0.0
    yaw_acceleration: float | jax.Array = 0.0
    yaw_jerk: float | jax.Array = 0.0

    def __post_init__(self):
        if self.thrust is not None and is_host_value(self.thrust):
            check_positive(self.thrust, "start_derivatives.thrust")


@register_checked_dataclass
@dataclasses.dataclass(frozen=True)
class Quadrotor:
    """Rigid-body quadrotor parameters and its flat-vehicle maps (defaults: the
    default scenario of docs/design.md §6).

    Attributes:
      mass: m [kg], > 0.
      inertia: J [kg·m²], ``(3, 3)`` symmetric positive definite (a ``(3,)``
        diagonal is accepted).
      gravity: |g| [m/s²] > 0; gravity acts along ``-z_W``.
    """

    flat_dim: ClassVar[int] = 4
    boundary_order: ClassVar[int] = 3
    flat_order: ClassVar[int] = 4
    num_controls: ClassVar[int] = 4
    pose_index: ClassVar[np.ndarray] = cost_rows.POSE_INDEX
    flat_position_columns: ClassVar[tuple] = (0, 1, 2)
    cost_structure: ClassVar[CostRowStructure] = CostRowStructure(
        cost_rows.DYNAMIC_INDEX, cost_rows.DIAGONAL_INDEX, cost_rows.DIAGONAL_ROWS
    )

    mass: float | jax.Array = 0.5
    inertia: jax.Array = dataclasses.field(
        default_factory=lambda: np.diag([2.32e-3, 2.32e-3, 4.41e-3])
    )
    gravity: float | jax.Array = 9.81

    def __post_init__(self):
        if not all(is_host_value(v) for v in (self.mass, self.inertia, self.gravity)):
            return
        if np.ndim(self.mass) > 0:
            return  # a batch of parameters (e.g. a vmapped output): checked when created
        check_positive(self.mass, "mass")
        check_positive(self.gravity, "gravity")
        j = np.asarray(self.inertia, dtype=float)
        if j.shape == (3,):
            check_positive(j, "inertia")
            j = np.diag(j)
        if j.shape != (3, 3):
            raise ValueError(f"inertia must have shape (3,) or (3, 3), got {j.shape}")
        if not np.all(np.isfinite(j)):
            raise ValueError("inertia contains non-finite values")
        if not np.allclose(j, j.T) or np.any(np.linalg.eigvalsh(0.5 * (j + j.T)) <= 0):
            raise ValueError(f"inertia must be symmetric positive definite, got {j.tolist()}")
        object.__setattr__(self, "inertia", j)

    @property
    def gravity_vector(self) -> jax.Array:
        """``g = (0, 0, -|g|)``."""
        z = jnp.zeros_like(jnp.asarray(self.gravity))
        return jnp.stack([z, z, -jnp.asarray(self.gravity)])

    @property
    def hover_thrust(self):
        """``m |g|`` [N]."""
        return self.mass * self.gravity

    def replace(self, **changes) -> Quadrotor:
        """Copy with some fields changed."""
        return dataclasses.replace(self, **changes)

    # ------------------------------------------------------------ flat-vehicle protocol

    def thrust_model(self):
        """``(m, |g|)`` of the thrust ``T = m ‖p̈ + |g| e_z‖`` a plan asks for (it lets
        :class:`~ovs_jax.planning.ControlBounds` bound its thrust and tilt rows
        between the dense grid's samples)."""
        return self.mass, self.gravity

    def default_weights(self) -> Weights:
        """The authors' OVS :class:`Weights` (one shared, read-only instance)."""
        return _default_weights()

    def default_start(self) -> StartDerivatives:
        """The altitude-hold thrust ``m|g|/max(R_33, 0.5)`` and zero rates."""
        return StartDerivatives()

    def flat_to_state_and_controls(self, flat):
        """ψ, α: flat samples ``(..., 5, 4)`` → (State ``(...)``, u ``(..., 4)`` = (τ, T))."""
        st, thrust, torque = flatness.flat_to_state_and_controls(flat, self)
        return st, jnp.concatenate([torque, thrust[..., None]], axis=-1)

    def named_controls(self, controls) -> QuadrotorControls:
        """``u (..., 4)`` → :class:`QuadrotorControls` (torque ``(..., 3)``, thrust ``(...)``)."""
        return QuadrotorControls(controls[..., :3], controls[..., 3])

    def body_pose(self, pose):
        """``pose = (p (3), ÿ_t (3), γ)`` → (p, R_WB = R(ÿ_t - g, γ))."""
        return pose[:3], flatness.rotation_from_flat(pose[3:6] - self.gravity_vector, pose[6])

    def body_pose_jacobian(self, pose):
        """``∂p/∂pose = [I 0]`` and ``∂θ_B/∂pose = [0, vee(R_WBᵀ ∂R/∂(ÿ_t, γ))]`` ``(3, 7)``
        each: one ``jax.jacfwd`` of the attitude map over its 4 inputs."""
        acc, yaw = pose[3:6] - self.gravity_vector, pose[6]
        r_wb = flatness.rotation_from_flat(acc, yaw)
        dr = jax.jacfwd(flatness.rotation_from_flat, argnums=(0, 1))(acc, yaw)
        dr = jnp.concatenate([dr[0], dr[1][..., None]], axis=-1)  # (3, 3, 4)
        dtheta = vee(jnp.einsum("ji,jkc->cik", r_wb, dr)).T  # (3, 4)
        zeros = jnp.zeros((3, 3), pose.dtype)
        return jnp.eye(3, 7, dtype=pose.dtype), jnp.concatenate([zeros, dtheta], axis=1)

    def start_boundary(self, state: State, start: StartDerivatives):
        """Flat derivatives 0..3 ``(4, 4)`` at ``state`` (:func:`.flatness.state_to_flat`)."""
        return flatness.state_to_flat(
            state,
            self,
            thrust=start.thrust,
            thrust_rate=start.thrust_rate,
            yaw_acceleration=start.yaw_acceleration,
            yaw_jerk=start.yaw_jerk,
        )

    def goal_boundary(self, goal_position, goal_yaw, start_flat, motion=None) -> GoalBoundary:
        """Hover at the goal: row 0 = (p_f, γ_f) with ``γ_f`` unwrapped to within π of
        the start heading ``start_flat[3]``, higher rows zero; R_f = Rz(γ_f). A moving
        goal (``motion (b, 4)``: derivatives 1..b of (p, γ) at the goal, a target the
        vehicle meets) has those as rows 1..b and ``R_f = R(ÿ_f - g, γ_f)``, the
        attitude its acceleration needs."""
        yaw = start_flat[3] + wrap_angle(goal_yaw - start_flat[3])
        rest = flatness.hover_flat_boundary(goal_position, yaw, self.boundary_order)
        if motion is None:
            return GoalBoundary(rest, yaw_rotation(yaw))
        rows = jnp.concatenate([rest[:1], jnp.asarray(motion, rest.dtype)])
        return GoalBoundary(
            rows, flatness.rotation_from_flat(rows[2, :3] - self.gravity_vector, yaw)
        )

    def align_flat(self, values, reference):
        """Headings ``values[..., 3]`` unwrapped to within π of ``reference[3]``."""
        yaw = reference[3] + wrap_angle(values[..., 3] - reference[3])
        return values.at[..., 3].set(yaw)

    def cost_rows(self, flat, weights, goal_position, goal_rotation):
        """The 18 rows of :func:`.cost_rows.control_state_rows`."""
        return cost_rows.control_state_rows(flat, weights, self, goal_position, goal_rotation)

    def diagonal_scales(self, weights):
        """``(sqrt(Q_p), sqrt(Q_v))`` (:func:`.cost_rows.diagonal_scales`)."""
        return cost_rows.diagonal_scales(weights)

    def start_from_plan(self, flat) -> StartDerivatives:
        """T, Ṫ, γ̈, γ⃛ of a plan at a re-planning instant, from its flat derivatives
        ``flat (≥4, 4)``: ``f = m(ÿ_t - g)``, ``T = ‖f‖``, ``Ṫ = m f·y⃛_t / T``."""
        f = self.mass * (flat[2, :3] - self.gravity_vector)
        thrust = jnp.linalg.norm(f)
        return StartDerivatives(
            thrust, self.mass * jnp.dot(f, flat[3, :3]) / thrust, flat[2, 3], flat[3, 3]
        )

    def hover_start(self, state: State) -> StartDerivatives:
        """A first plan: the altitude-hold thrust ``m|g| / R_33``, zero rates."""
        zero = jnp.zeros((), state.position.dtype)
        return StartDerivatives(self.hover_thrust / state.rotation[2, 2], zero, zero, zero)

    max_thrust_to_weight: ClassVar[float] = 20.0
    """:meth:`plan_feasible`'s thrust ceiling over ``m|g|``: far above what the paper's
    plans ask for (their largest thrust is below 3 m|g|), so that only plans no
    quadrotor of this mass can fly (e.g. t_f = 1e-6 s: 3.1e13 N) are refused. Hard
    limits of your own go in :class:`~ovs_jax.planning.ControlBounds`."""

    def plan_feasible(self, flat):
        """Whether flat samples ``(K, 5, 4)`` give a finite plan whose thrust stays
        below ``max_thrust_to_weight · m|g|``: ``()`` (False: CONTROL_LIMITS)."""
        _, controls = self.flat_to_state_and_controls(flat)
        thrust = controls[..., 3]
        return jnp.all(jnp.isfinite(controls)) & jnp.all(
            thrust <= self.max_thrust_to_weight * self.hover_thrust
        )

    def step(self, state: State, stage_controls, dt, force=None) -> State:
        """One RK4 step (:func:`.dynamics.rk4_step`)."""
        return dynamics.rk4_step(state, stage_controls, dt, self, force)

    def effort_metrics(self, controls) -> dict:
        """``rms_thrust = sqrt(mean T²)`` [N] and ``rms_torque = sqrt(mean ‖τ‖²)`` [N·m] of
        applied controls ``(K, 4)`` (host arrays; None when K = 0)."""
        controls = np.asarray(controls)
        if controls.shape[0] == 0:
            return {"rms_thrust": None, "rms_torque": None}
        thrust, torque = controls[:, 3], controls[:, :3]
        return {
            "rms_thrust": float(np.sqrt(np.mean(thrust**2))),
            "rms_torque": float(np.sqrt(np.mean(np.sum(torque**2, -1)))),
        }

    def control_series(self, controls) -> dict:
        """Scalar series to plot from controls ``(K, 4)``: ``thrust`` and ``torque_norm``."""
        controls = np.asarray(controls)
        return {"thrust": controls[:, 3], "torque_norm": np.linalg.norm(controls[:, :3], axis=-1)}

    def tracking_control(self, state: State, ref_flat, gains=None):
        """Controls ``(4,)`` tracking the flat reference ``ref_flat (5, 4)``
        (:func:`.tracking.tracking_control`)."""
        gains = tracking.TrackingGains() if gains is None else gains
        return tracking.tracking_control(state, ref_flat, self, gains)
