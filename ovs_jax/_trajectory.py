"""OVS / PBVS trajectory optimization: the public entry point (paper §II-B–D).

``optimize_trajectory`` builds the flat-output boundary conditions from the
current :class:`State` and the :class:`HoverGoal`, initializes the nullspace
weights by the weighted least-squares fit of paper eq. 2 (to a straight line,
or to a previous plan for MPC warm starts), and runs the structured
Gauss–Newton solver of :mod:`ovs_jax._solver` on the residual of
:mod:`ovs_jax._cost`. Everything after input validation is one jitted function;
batches (speed sweeps) are a ``vmap`` of it.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _bezier as bz
from ._camera import Camera
from ._cost import SampleProblem, Weights, mean_pixel_error, sample_normal, sample_residual
from ._quadrotor import (
    QuadrotorParams,
    State,
    flat_to_state_and_controls,
    hover_flat_boundary,
    state_to_flat,
)
from ._rotations import yaw_rotation
from ._solver import SolverInfo, SolverOptions, solve_structured
from ._validation import as_float_array, check_int, check_positive, default_float, is_concrete

FLAT_ORDER = 4
"""Highest flat derivative the quadrotor maps need (snap, for the torques)."""


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class HoverGoal:
    """An equilibrium goal pose: hover at ``position`` ``(..., 3)`` [m] with heading
    ``yaw`` ``(...)`` [rad], zero roll, pitch, velocity and rates."""

    position: jax.Array
    yaw: float | jax.Array = 0.0

    def __post_init__(self):
        if (
            isinstance(self.position, jax.core.Tracer)
            or self.position is None
            or np.ndim(self.position) == 0
        ):
            return
        object.__setattr__(
            self,
            "position",
            as_float_array(self.position, "goal.position", (3,), batch=True, finite=False),
        )


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Trajectory:
    """An optimized plan, sampled at ``t_k = k t_f / N`` (leading batch dims for sweeps).

    Attributes:
      times: ``(N+1,)`` [s].
      position, velocity: ``(N+1, 3)``.
      rotation: ``(N+1, 3, 3)`` R_WB.
      angular_velocity: ``(N+1, 3)`` ω in B.
      thrust: ``(N+1,)`` T [N]; torque: ``(N+1, 3)`` τ [N·m].
      image_error: ``(N+1,)`` mean pixel distance of the M features along the plan.
      control_points: ``(n_k, 4)`` Bézier control points K of (x, y, z, γ).
      t_f: ``()`` final time [s].
      info: :class:`SolverInfo`.
      params: the :class:`QuadrotorParams` used.
    """

    times: jax.Array
    position: jax.Array
    velocity: jax.Array
    rotation: jax.Array
    angular_velocity: jax.Array
    thrust: jax.Array
    torque: jax.Array
    image_error: jax.Array
    control_points: jax.Array
    t_f: jax.Array
    info: SolverInfo
    params: QuadrotorParams

    @property
    def controls(self):
        """``(..., N+1, 4)`` u = (τ_x, τ_y, τ_z, T)."""
        return jnp.concatenate([self.torque, self.thrust[..., None]], axis=-1)

    @property
    def states(self) -> State:
        """The sampled states as a :class:`State` with leading dim N+1."""
        return State(self.position, self.velocity, self.rotation, self.angular_velocity)

    def flat_outputs(self, t, order: int = FLAT_ORDER):
        """Flat derivatives at times ``t`` ``(T,)`` (clipped to [0, t_f]): ``(T, order+1, 4)``."""
        t = jnp.atleast_1d(jnp.asarray(t, jnp.result_type(float)))
        return jnp.moveaxis(bz.evaluate(self.control_points, t, self.t_f, order), 0, 1)

    def at(self, t):
        """State and controls at arbitrary times in [0, t_f] (from the curves).

        Args:
          t: scalar or ``(T,)`` times [s]; clipped to [0, t_f] (after t_f the plan hovers).

        Returns:
          ``(State, thrust, torque)`` with leading dim T (a scalar t gives T = 1).
        """
        if self.control_points.ndim != 2:
            raise ValueError(
                "Trajectory.at works on one trajectory; index a batch first, "
                "e.g. jax.tree_util.tree_map(lambda a: a[i], traj)"
            )
        return flat_to_state_and_controls(self.flat_outputs(t), self.params)

    def __getitem__(self, i) -> Trajectory:
        """Index a batched trajectory (from a sweep) along its leading dim."""
        return jax.tree_util.tree_map(lambda a: a[i], self)


def _smooth_ramp(s):
    """Septic timing law 35s⁴ - 84s⁵ + 70s⁶ - 20s⁷: 0→1 with zero 1st–3rd derivatives."""
    return s**4 * (35.0 - 84.0 * s + 70.0 * s**2 - 20.0 * s**3)


def _wrap_angle(a):
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


class _Static(NamedTuple):
    """Static (trace-time) configuration of one solve; hashable, a jit cache key."""

    spec: bz.BezierSpec
    num_segments: int
    options: SolverOptions
    has_init: bool
    has_thrust: bool
    smooth_weight: float
    polish_iterations: int = 0


class _Problem(NamedTuple):
    """Everything a solve needs, built by :func:`_setup` (exposed for tests)."""

    s_init: jax.Array  # (n_free, 4)
    basis: jax.Array  # (5, N+1, n_free)
    offset: jax.Array  # (N+1, 5, 4)
    k_r: jax.Array  # (n_k, 4)
    times: jax.Array  # (N+1,)
    residual: Callable  # (flat (5, 4), k) -> (r,)
    normal: Callable  # (flat, k) -> (cost, grad (20,), gram (20, 20))

    def flats(self, s):
        """Flat derivatives at the samples ``(N+1, 5, 4)`` for weights S."""
        return self.offset + jnp.einsum("dkl,lj->kdj", self.basis, s)

    def residual_vector(self, s):
        """The stacked residual h(ξ), ξ = S.ravel(): ``(Σ_k r,)``."""
        ks = jnp.arange(self.offset.shape[0])
        return jax.vmap(self.residual)(self.flats(s), ks).reshape(-1)

    def cost(self, s):
        """``J = ½ h(ξ)ᵀ h(ξ)`` for weights S: ``()``."""
        return 0.5 * jnp.sum(self.residual_vector(s) ** 2)


def _setup(
    start_pos,
    start_vel,
    start_rot,
    start_omega,
    start_thrust,
    start_thrust_rate,
    goal_pos,
    goal_yaw,
    points,
    pixels,
    feature_mask,
    camera,
    t_f,
    weights,
    params,
    init_points,
    init_t_f,
    init_offset,
    *,
    config: _Static,
):
    """Boundary conditions, initial guess and residual of one solve (no batch dims)."""
    spec, num_segments = config.spec, config.num_segments
    has_init, has_thrust, smooth_weight = config.has_init, config.has_thrust, config.smooth_weight
    dtype = start_pos.dtype
    b = spec.boundary_order
    start = State(start_pos, start_vel, start_rot, start_omega)
    # start_thrust_rate holds (Ṫ, γ̈, γ⃛): the control-dependent start derivatives.
    y0 = state_to_flat(
        start,
        params,
        thrust=start_thrust if has_thrust else None,
        thrust_rate=start_thrust_rate[0],
        yaw_acceleration=start_thrust_rate[1],
        yaw_jerk=start_thrust_rate[2],
    )
    yaw_goal = y0[0, 3] + _wrap_angle(goal_yaw - y0[0, 3])
    y1 = hover_flat_boundary(goal_pos, yaw_goal, b)
    k_r = bz.particular_solution(spec, bz.boundary_values(y0[: b + 1], y1, t_f))

    s_samples = jnp.linspace(0.0, 1.0, num_segments + 1, dtype=dtype)
    times = s_samples * t_f
    if has_init:
        # Warm start: fit all derivatives 0..4 of the previous plan, shifted by init_offset.
        # Past the previous plan's end it hovers (zero derivatives).
        d_init = bz.evaluate_held(init_points, init_offset + times, init_t_f, FLAT_ORDER)
        d_init = d_init.at[0, :, 3].set(y0[0, 3] + _wrap_angle(d_init[0, :, 3] - y0[0, 3]))
        scale = t_f ** jnp.arange(FLAT_ORDER + 1)
        targets = d_init * scale[:, None, None]  # normalized-time derivatives
        s_init = bz.fit_derivatives(spec, k_r, targets)
    else:
        ramp = _smooth_ramp(s_samples)[:, None]
        y_init = y0[0][None] + ramp * (y1[0] - y0[0])[None]
        s_init = bz.fit_weights(spec, k_r, s_samples, y_init, t_f, smooth_weight=smooth_weight)

    nk = spec.num_control_points
    b_null = jnp.asarray(spec.nullspace, dtype)
    inv_tf = 1.0 / t_f
    phis = (
        jnp.asarray(bz.sample_bases(nk, num_segments + 1, FLAT_ORDER), dtype)
        * (inv_tf ** jnp.arange(FLAT_ORDER + 1))[:, None, None]
    )  # (d+1, K, n_k)
    basis = phis @ b_null  # (d+1, K, n_free)
    offset = jnp.einsum("dkn,nj->kdj", phis, k_r)

    count = jnp.sum(feature_mask)
    fw = feature_mask / jnp.where(count > 0, count, 1.0)
    goal_rot = yaw_rotation(yaw_goal)
    h = t_f / num_segments

    problem = SampleProblem(weights, params, camera, goal_pos, goal_rot, points, pixels, fw, h)

    def residual(flat, k):
        del k
        return sample_residual(flat, problem)

    def normal(flat, k):
        del k
        return sample_normal(flat, problem)

    return _Problem(s_init, basis, offset, k_r, times, residual, normal)


def _cost_gradient(s, args, config: _Static):
    """``∂J/∂S`` at S for the problem defined by ``args``: ``(n_free, 4)``."""
    prob = _setup(*args, config=config)
    return jax.grad(prob.cost)(s)


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def _optimal_weights(config: _Static, args):
    """``S*(θ) = argmin_S J(S; θ)`` by the structured Gauss–Newton solver, with a
    reverse-mode rule from the implicit function theorem (see :func:`_optimal_weights_bwd`).

    θ = ``args``: every input of the solve (start, goal, features, camera, t_f,
    weights, parameters). Returns ``(S*, SolverInfo)``.
    """
    prob = _setup(*args, config=config)
    s, info = solve_structured(
        prob.residual, prob.basis, prob.offset, prob.s_init, config.options, prob.normal
    )
    if config.polish_iterations > 0:
        s, info = _newton_polish(s, info, prob, args, config)
    return s, info


def _newton_polish(s, info, prob, args, config: _Static):
    """Exact Newton steps ``S ← S - H⁻¹ ∂J/∂S`` (exact Hessian) after Gauss–Newton, each
    kept only if it does not raise the cost: quadratic convergence to the stationary
    point that implicit differentiation assumes."""
    n = s.size

    def step(_, carry):
        w, c = carry
        g = _cost_gradient(w, args, config)
        h = jax.jacfwd(_cost_gradient, argnums=0)(w, args, config).reshape(n, n)
        new = w - jnp.linalg.solve(0.5 * (h + h.T), g.reshape(n)).reshape(w.shape)
        c_new = prob.cost(new)
        ok = jnp.isfinite(c_new) & (c_new <= c)
        return jnp.where(ok, new, w), jnp.where(ok, c_new, c)

    s, c = jax.lax.fori_loop(0, config.polish_iterations, step, (s, info.cost))
    g = _cost_gradient(s, args, config)
    return s, dataclasses.replace(info, cost=c, gradient_norm=jnp.linalg.norm(g))


def _optimal_weights_fwd(config, args):
    s, info = _optimal_weights(config, args)
    return (s, info), (s, args)


def _optimal_weights_bwd(config, residuals, cotangents):
    """Implicit differentiation at the optimum.

    Stationarity ``g(S*, θ) = ∂J/∂S (S*, θ) = 0`` gives ``dS*/dθ = -H⁻¹ ∂g/∂θ`` with
    the exact Hessian ``H = ∂g/∂S`` (not the Gauss–Newton one). For a cotangent S̄:
    solve ``H λ = S̄`` and return ``θ̄ = -(∂g/∂θ)ᵀ λ`` (one VJP). No iteration is
    differentiated; the cost is one 4(n_k - 8)-square Hessian and one solve.
    """
    s, args = residuals
    s_bar = cotangents[0]
    n = s.size
    hess = jax.jacfwd(_cost_gradient, argnums=0)(s, args, config).reshape(n, n)
    hess = 0.5 * (hess + hess.T)
    lam = jnp.linalg.solve(hess, s_bar.reshape(n)).reshape(s.shape)
    _, vjp = jax.vjp(lambda a: _cost_gradient(s, a, config), args)
    (args_bar,) = vjp(-lam)
    return (args_bar,)


_optimal_weights.defvjp(_optimal_weights_fwd, _optimal_weights_bwd)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _optimal_cost(config: _Static, value, s, args):
    """``J(S, θ)`` whose value the solver already computed (``value``): returns it, and
    differentiates as ``dJ = ∂J/∂S dS + ∂J/∂θ dθ`` (the tangent of ``value`` is ignored)."""
    del s, args
    return value


@_optimal_cost.defjvp
def _optimal_cost_jvp(config, primals, tangents):
    value, s, args = primals
    _, ds, dargs = tangents

    def cost(w, a):
        return _setup(*a, config=config).cost(w)

    return value, jax.jvp(cost, (s, args), (ds, dargs))[1]


def _core(*args, config: _Static):
    """One solve (no batch dims). See :func:`optimize_trajectory`."""
    prob = _setup(*args, config=config)
    spec, options = config.spec, config.options
    points, pixels, feature_mask, camera, params = args[8], args[9], args[10], args[11], args[14]
    t_f = args[12]
    basis, offset, times = prob.basis, prob.offset, prob.times
    del options
    s_opt, info = _optimal_weights(config, args)
    # The optimal cost, differentiable in θ (∂J/∂S = 0 at S*, so dJ*/dθ = ∂J/∂θ: the
    # envelope theorem) without a second evaluation when nothing is differentiated.
    info = dataclasses.replace(info, cost=_optimal_cost(config, info.cost, s_opt, args))
    k_r = prob.k_r
    m = points.shape[0]
    k_opt = bz.control_points(spec, s_opt, k_r)
    flats = offset + jnp.einsum("dkl,lj->kdj", basis, s_opt)
    st, thrust, torque = flat_to_state_and_controls(flats, params)
    if m > 0:
        img = jax.vmap(lambda p, r: mean_pixel_error(camera, points, pixels, feature_mask, p, r))(
            st.position, st.rotation
        )
    else:
        img = jnp.zeros_like(times)
    return Trajectory(
        times,
        st.position,
        st.velocity,
        st.rotation,
        st.angular_velocity,
        thrust,
        torque,
        img,
        k_opt,
        t_f,
        info,
        params,
    )


@functools.lru_cache(maxsize=128)
def _compiled(in_axes: tuple, static: _Static, layout: _PackedLayout | None = None):
    """The jitted solve for this batch layout and configuration. With a ``layout``
    (see :func:`_pack`) it takes the packed arrays ``(unbatched (n,), batched (B, m))``
    instead of the argument tuple."""
    fn = functools.partial(_core, config=static)
    batched = any(a is not None for a in in_axes)
    if layout is None:
        return jax.jit(jax.vmap(fn, in_axes=in_axes) if batched else fn)

    def packed_fn(flat, flat_batched):
        if batched:
            return jax.vmap(lambda b: fn(*_unpack(layout, flat, b)))(flat_batched)
        return fn(*_unpack(layout, flat, flat_batched))

    return jax.jit(packed_fn)


class _PackedLayout(NamedTuple):
    """Where each leaf of the argument tuple sits in the packed arrays (a cache key)."""

    treedef: Any
    shapes: tuple  # per leaf: its shape without the batch dim
    batched: tuple  # per leaf: bool


def _pack(args, in_axes):
    """The argument tuple as two host arrays, so that a call makes two host-to-device
    copies instead of one per leaf (~30 leaves, ~20 µs each): the unbatched leaves
    raveled into ``(n,)``, the batched ones into ``(B, m)``. Returns
    ``(layout, flat, flat_batched)``, or None when a leaf is a tracer or not of the
    default float dtype (then the arguments are passed as they are)."""
    dtype = default_float()
    leaves, shapes, batched = [], [], []
    for arg, axis in zip(args, in_axes, strict=True):
        for leaf in jax.tree_util.tree_leaves(arg):
            if not is_concrete(leaf):
                return None
            a = np.asarray(leaf)
            if a.dtype != dtype and not isinstance(leaf, float | int):
                return None
            leaves.append(a)
            batched.append(axis is not None)
            shapes.append(a.shape[1:] if axis is not None else a.shape)
    treedef = jax.tree_util.tree_structure(args)
    flat = [a.ravel() for a, b in zip(leaves, batched, strict=True) if not b]
    flat = np.concatenate(flat).astype(dtype, copy=False) if flat else np.zeros(0, dtype)
    rows = [a.reshape(a.shape[0], -1) for a, b in zip(leaves, batched, strict=True) if b]
    flat_batched = (
        np.concatenate(rows, 1).astype(dtype, copy=False) if rows else np.zeros((0,), dtype)
    )
    return _PackedLayout(treedef, tuple(shapes), tuple(batched)), flat, flat_batched


def _unpack(layout: _PackedLayout, flat, flat_batched):
    """Inverse of :func:`_pack` for one batch element (``flat_batched (m,)``)."""
    leaves, i, j = [], 0, 0
    for shape, batched in zip(layout.shapes, layout.batched, strict=True):
        size = math.prod(shape)
        if batched:
            leaves.append(flat_batched[j : j + size].reshape(shape))
            j += size
        else:
            leaves.append(flat[i : i + size].reshape(shape))
            i += size
    return jax.tree_util.tree_unflatten(layout.treedef, leaves)


def optimize_trajectory(
    start: State,
    goal: HoverGoal,
    points_world,
    goal_pixels,
    camera: Camera,
    t_f,
    *,
    weights: Weights | None = None,
    params: QuadrotorParams | None = None,
    num_control_points: int = 20,
    num_segments: int = 64,
    init: Trajectory | None = None,
    init_offset=0.0,
    max_iterations: int = 50,
    feature_mask=None,
    start_thrust=None,
    start_thrust_rate=0.0,
    start_yaw_acceleration=0.0,
    start_yaw_jerk=0.0,
    rtol: float = 1e-7,
    jacobian: str = "exact",
    smooth_weight: float = 1e-3,
    polish_iterations: int = 0,
) -> Trajectory:
    """Optimize a dynamically feasible trajectory from ``start`` to the hover ``goal``.

    Minimizes ``J(ξ) = ½ h(ξ)ᵀ h(ξ)`` (:mod:`ovs_jax._cost`) over the Bézier
    nullspace weights ξ = vec(S) with ``K = B_N S + K_R`` (paper eq. 1), so the
    boundary conditions (p, v, R, ω, T, Ṫ at the start; hover at the goal) hold
    exactly. OVS: ``weights.image > 0``; PBVS: ``Weights.pbvs()`` (H = 0).

    Args:
      start: current :class:`State` (any state, e.g. mid-flight for MPC).
      goal: :class:`HoverGoal`; its yaw is unwrapped to within π of the start heading.
      points_world: ``(M, 3)`` feature points P_i in the planning frame.
      goal_pixels: ``(M, 2)`` their pixels p_i in the goal image.
      camera: :class:`Camera`.
      t_f: final time [s] > 0. ``(B,)`` solves a speed sweep in one call.
      weights: :class:`Weights` (default: the authors' OVS weights).
      params: :class:`QuadrotorParams` (default parameters).
      num_control_points: n_k (> 8 for b = 3); num_segments: N.
      init: a previous :class:`Trajectory` to warm-start from (MPC); the new
        initial guess fits its flat outputs at ``init_offset + t`` (clipped to its t_f).
      init_offset: [s], time elapsed on ``init`` since it was planned.
      max_iterations: Gauss–Newton iteration cap.
      feature_mask: optional ``(M,)`` weights in [0, 1]; 0 masks a padded slot.
        Feature weights are ``mask_i / Σ mask``.
      start_thrust, start_thrust_rate: T and Ṫ at the start [N, N/s] (the state
        does not contain them; MPC passes the control being applied). Default:
        altitude-hold thrust ``m|g|/R_33`` and Ṫ = 0.
      start_yaw_acceleration, start_yaw_jerk: γ̈ and γ⃛ at the start [rad/s², rad/s³]
        (they depend on τ_z and its rate, not on the state; MPC passes the values
        of the plan being flown, so that consecutive plans join smoothly). Default 0.
      rtol: relative cost-decrease tolerance.
      jacobian: ``"exact"`` (default) or ``"forward_difference"`` (the paper's method).
      polish_iterations: exact-Newton steps after Gauss–Newton (0: none). Use a
        few (e.g. 3) when differentiating the solution or comparing it with finite
        differences: they converge S* to machine precision.
      smooth_weight: weight w of the snap rows in the eq. 2 (cold-start)
        initialization. A warm start instead fits derivatives 0..4 of ``init``.

    Batching: a leading batch dim on ``t_f``, on the start state fields, on the
    goal fields, or on ``points_world`` / ``goal_pixels`` / ``feature_mask`` (all
    batched ones the same size B) vmaps the solve; the result has leading dim B.

    Returns:
      :class:`Trajectory` (check ``traj.info.status``; never raises inside jit).

    Raises:
      ValueError / TypeError: malformed input (shapes, NaN/inf, t_f ≤ 0, H > 0
      with no features, goal equal to start).
    """
    args, in_axes, static = _prepare(
        start,
        goal,
        points_world,
        goal_pixels,
        camera,
        t_f,
        weights=weights,
        params=params,
        num_control_points=num_control_points,
        num_segments=num_segments,
        init=init,
        init_offset=init_offset,
        max_iterations=max_iterations,
        feature_mask=feature_mask,
        start_thrust=start_thrust,
        start_thrust_rate=start_thrust_rate,
        start_yaw_acceleration=start_yaw_acceleration,
        start_yaw_jerk=start_yaw_jerk,
        rtol=rtol,
        jacobian=jacobian,
        smooth_weight=smooth_weight,
        polish_iterations=polish_iterations,
    )
    packed = _pack(args, in_axes)
    if packed is None:
        return _compiled(in_axes, static)(*args)
    layout, flat, flat_batched = packed
    return _compiled(in_axes, static, layout)(flat, flat_batched)


def _read_only(tree):
    for leaf in jax.tree_util.tree_leaves(tree):
        if isinstance(leaf, np.ndarray):
            leaf.setflags(write=False)
    return tree


@functools.lru_cache(maxsize=1)
def _default_weights() -> Weights:
    """The default :class:`Weights`, built (and validated) once; its arrays are read-only."""
    return _read_only(Weights())


@functools.lru_cache(maxsize=1)
def _default_params() -> QuadrotorParams:
    """The default :class:`QuadrotorParams`, built once; its arrays are read-only."""
    return _read_only(QuadrotorParams())


def _prepare(
    start,
    goal,
    points_world,
    goal_pixels,
    camera,
    t_f,
    *,
    weights,
    params,
    num_control_points,
    num_segments,
    init,
    init_offset,
    max_iterations,
    feature_mask,
    start_thrust,
    start_thrust_rate,
    rtol,
    jacobian,
    start_yaw_acceleration=0.0,
    start_yaw_jerk=0.0,
    smooth_weight,
    polish_iterations=0,
):
    """Validate the inputs of :func:`optimize_trajectory` and lay out the jitted call:
    returns ``(args, in_axes, static)``."""
    weights = _default_weights() if weights is None else weights
    params = _default_params() if params is None else params
    if not isinstance(start, State):
        raise TypeError(f"start must be an ovs_jax.State, got {type(start).__name__}")
    if not isinstance(goal, HoverGoal):
        raise TypeError(f"goal must be an ovs_jax.HoverGoal, got {type(goal).__name__}")
    if not isinstance(camera, Camera):
        raise TypeError(f"camera must be an ovs_jax.Camera, got {type(camera).__name__}")
    if not isinstance(weights, Weights):
        raise TypeError(f"weights must be an ovs_jax.Weights, got {type(weights).__name__}")
    start.check("start")
    spec = bz.BezierSpec(check_int(num_control_points, "num_control_points"), 3, 4)
    num_segments = check_int(num_segments, "num_segments", minimum=2)
    max_iterations = check_int(max_iterations, "max_iterations", minimum=0)
    options = SolverOptions(max_iterations=max_iterations, rtol=float(rtol), jacobian=jacobian)

    sp = as_float_array(start.position, "start.position", (3,), batch=True)
    sv = as_float_array(start.velocity, "start.velocity", (3,), batch=True)
    sr = as_float_array(start.rotation, "start.rotation", (3, 3), batch=True)
    sw = as_float_array(start.angular_velocity, "start.angular_velocity", (3,), batch=True)
    gp = as_float_array(goal.position, "goal.position", (3,), batch=True)
    gy = as_float_array(goal.yaw, "goal.yaw")
    pts = as_float_array(points_world, "points_world", (None, 3), batch=True)
    pix = as_float_array(goal_pixels, "goal_pixels", (None, 2), batch=True)
    if pts.shape[:-1] != pix.shape[:-1]:
        raise ValueError(
            f"points_world {pts.shape} and goal_pixels {pix.shape} must hold the "
            "same number of features"
        )
    num_features = pts.shape[-2]
    mask = (
        np.ones(pts.shape[:-1], sp.dtype)
        if feature_mask is None
        else as_float_array(feature_mask, "feature_mask", (num_features,), batch=True)
    )
    check_positive(mask, "feature_mask", allow_zero=True)
    tf = bz.checked_final_time(t_f)
    if is_concrete(weights.image) and np.any(np.asarray(weights.image) > 0):
        if num_features == 0:
            raise ValueError(
                "weights.image > 0 (OVS) needs at least one feature, got M = 0; "
                "use Weights.pbvs() for a plan without features"
            )
        if is_concrete(mask) and np.any(np.asarray(mask).sum(-1) <= 0):
            raise ValueError("feature_mask masks every feature but weights.image > 0")
    if is_concrete(sp) and is_concrete(gp) and sp.ndim == 1 and gp.ndim == 1:
        dist = float(np.linalg.norm(np.asarray(gp) - np.asarray(sp)))
        if dist < 1e-9:
            raise ValueError("goal.position equals start.position: nothing to plan")
    has_thrust = start_thrust is not None
    st = (
        as_float_array(start_thrust, "start_thrust", batch=True)
        if has_thrust
        else np.zeros((), sp.dtype)
    )
    if has_thrust:
        check_positive(st, "start_thrust")
    rates = [
        as_float_array(v, name, batch=True)
        for v, name in (
            (start_thrust_rate, "start_thrust_rate"),
            (start_yaw_acceleration, "start_yaw_acceleration"),
            (start_yaw_jerk, "start_yaw_jerk"),
        )
    ]
    # Host arrays stay in NumPy (an eager jnp op costs tens of µs); tracers need jnp.
    xp = np if all(is_concrete(r) for r in rates) else jnp
    str_ = xp.stack(xp.broadcast_arrays(*rates), -1)  # (..., 3): Ṫ, γ̈, γ⃛
    has_init = init is not None
    if has_init:
        if not isinstance(init, Trajectory):
            raise TypeError(f"init must be a Trajectory, got {type(init).__name__}")
        ipts, itf = init.control_points, init.t_f
        ioff = as_float_array(init_offset, "init_offset")
    else:
        ipts = np.zeros((spec.num_control_points, 4), sp.dtype)
        itf, ioff = np.ones((), sp.dtype), np.zeros((), sp.dtype)

    args = (
        sp,
        sv,
        sr,
        sw,
        st,
        str_,
        gp,
        gy,
        pts,
        pix,
        mask,
        camera,
        tf,
        weights,
        params,
        ipts,
        itf,
        ioff,
    )
    core_ndim = (1, 1, 2, 1, 0, 1, 1, 0, 2, 2, 1, None, 0, None, None, 2, 0, 0)
    in_axes, sizes = [], set()
    for a, nd in zip(args, core_ndim, strict=True):
        if nd is None:
            in_axes.append(None)
            continue
        extra = a.ndim - nd
        if extra > 1:
            raise ValueError(f"at most one batch dimension is supported, got shape {a.shape}")
        in_axes.append(0 if extra == 1 else None)
        if extra == 1:
            sizes.add(a.shape[0])
    if len(sizes) > 1:
        raise ValueError(f"batched inputs disagree on the batch size: {sorted(sizes)}")
    polish_iterations = check_int(polish_iterations, "polish_iterations", minimum=0)
    static = _Static(
        spec, num_segments, options, has_init, has_thrust, float(smooth_weight), polish_iterations
    )
    return args, tuple(in_axes), static


def straight_line_distance(start: State, goal: HoverGoal):
    """``|Δp|`` between start and goal positions [m] (for ``t_f = |Δp| / s_nom``)."""
    return jnp.linalg.norm(jnp.asarray(goal.position) - jnp.asarray(start.position), axis=-1)


def final_time_for_speed(distance: float, nominal_speed: float) -> float:
    """``t_f = Δp / s_nom`` (paper §II-B)."""
    if not (nominal_speed > 0 and math.isfinite(nominal_speed)):
        raise ValueError(f"nominal_speed must be finite and > 0, got {nominal_speed}")
    return float(distance) / float(nominal_speed)
