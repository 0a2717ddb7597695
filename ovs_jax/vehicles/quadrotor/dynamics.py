"""Quadrotor rigid-body dynamics and their RK4 integration (paper §III-A).

    ṗ = v,  v̇ = R e_3 T/m + g + w/m,  Ṙ = R ω̂,  ω̇ = J⁻¹(J ω × ω + τ),

with controls ``u = (τ_x, τ_y, τ_z, T)`` [N·m, N] and an external force w [N] in W
(the paper's force noise ``w ~ N(0, σ² I)``). ``params`` is a
:class:`~ovs_jax.vehicles.Quadrotor` (``mass``, ``inertia``, ``gravity``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ...geometry.rotations import hat, orthonormalize
from ...validation import as_float_array, check_positive
from ..state import State

__all__ = ["dynamics", "integrate", "rk4_step"]


def dynamics(state: State, control, params, force=None) -> State:
    """Continuous-time dynamics ``ẋ = f(x, u)`` (paper §III-A).

    Args:
      state: :class:`State` (single, no batch dims).
      control: ``(4,)`` ``u = (τ_x, τ_y, τ_z, T)`` [N·m, N].
      params: :class:`~ovs_jax.vehicles.Quadrotor`.
      force: optional ``(3,)`` external force w [N] in W.

    Returns:
      The time derivative as a :class:`State` (fields ṗ, v̇, Ṙ, ω̇).
    """
    j = jnp.asarray(params.inertia)
    r, w = state.rotation, state.angular_velocity
    tau, thrust = control[:3], control[3]
    acc = r[:, 2] * thrust / params.mass + params.gravity_vector
    if force is not None:
        acc = acc + force / params.mass
    w_dot = jnp.linalg.solve(j, jnp.cross(j @ w, w) + tau)
    return State(state.velocity, acc, r @ hat(w), w_dot)


def _axpy(a, x: State, y: State) -> State:
    return jax.tree_util.tree_map(lambda xi, yi: yi + a * xi, x, y)


def rk4_step(state: State, stage_controls, dt, params, force=None) -> State:
    """One RK4 step with R re-orthonormalized afterwards.

    ``stage_controls`` ``(3, 4)``: controls at t, t + dt/2, t + dt (for a
    zero-order hold pass the same row three times).
    """
    u0, um, u1 = stage_controls[0], stage_controls[1], stage_controls[2]
    k1 = dynamics(state, u0, params, force)
    k2 = dynamics(_axpy(0.5 * dt, k1, state), um, params, force)
    k3 = dynamics(_axpy(0.5 * dt, k2, state), um, params, force)
    k4 = dynamics(_axpy(dt, k3, state), u1, params, force)
    incr = jax.tree_util.tree_map(lambda a, b, c, d: (a + 2 * b + 2 * c + d) / 6.0, k1, k2, k3, k4)
    new = _axpy(dt, incr, state)
    return new.replace(rotation=orthonormalize(new.rotation))


def integrate(
    state0: State,
    controls,
    dt,
    params,
    *,
    key=None,
    force_noise_std=0.0,
) -> State:
    """Integrate the dynamics with RK4 over ``S`` steps of ``dt`` (a ``lax.scan``).

    Args:
      state0: initial :class:`State` (no batch dims; vmap for batches).
      controls: ``(S, 4)`` controls held over each step (zero-order hold, what a
        500 Hz controller does), or ``(S, 3, 4)`` controls at each step's RK4 stage
        times t, t + dt/2, t + dt (to reproduce a smooth control signal exactly).
      dt: step [s] (500 Hz: 0.002).
      params: :class:`~ovs_jax.vehicles.Quadrotor`.
      key: ``jax.random`` key for the force noise (required if ``force_noise_std > 0``).
      force_noise_std: σ [N]; a force ``w_k ~ N(0, σ² I)`` in W is drawn per step
        and held over it (paper §III: σ = 1 N).

    Returns:
      :class:`State` with fields of leading size ``S + 1`` (including state0).
    """
    state0.check("state0")
    controls = as_float_array(controls, "controls")
    if controls.ndim == 2 and controls.shape[-1] == 4:
        controls = jnp.repeat(controls[:, None, :], 3, axis=1)
    elif not (controls.ndim == 3 and controls.shape[1:] == (3, 4)):
        raise ValueError(f"controls must have shape (S, 4) or (S, 3, 4), got {controls.shape}")
    check_positive(dt, "dt")
    check_positive(force_noise_std, "force_noise_std", allow_zero=True)
    num_steps = controls.shape[0]
    if key is None:
        if isinstance(force_noise_std, int | float) and force_noise_std > 0:
            raise ValueError("key is required when force_noise_std > 0")
        forces = jnp.zeros((num_steps, 3), controls.dtype)
    else:
        forces = force_noise_std * jax.random.normal(key, (num_steps, 3), controls.dtype)

    def step(x, inputs):
        u, f = inputs
        x1 = rk4_step(x, u, dt, params, f)
        return x1, x1

    _, traj = jax.lax.scan(step, state0, (controls, forces))
    return jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a[None], b]), state0, traj)
