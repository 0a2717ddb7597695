"""Research API on top of the differentiable solver: free final time, weight tuning.

Gradients of anything computed from :func:`ovs_jax.optimize_trajectory` with respect
to its inputs (weights, t_f, goal, feature points, camera intrinsics, ...) come from
the implicit function theorem at the optimum
(:func:`ovs_jax.planning.implicit.optimal_weights`), so ``jax.grad`` works through the
solve without
differentiating its iterations; a differentiated solve is polished by exact Newton
steps (:data:`ovs_jax.planning.implicit.DIFFERENTIATION_POLISH`), so the gradients
match finite differences of a tightly converged solve.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ..vehicles.defaults import default_vehicle
from .optimize import optimize_trajectory

__all__ = [
    "FreeTimeResult",
    "TuneResult",
    "optimize_final_time",
    "tune_weights",
    "tuning_objective",
]


@dataclasses.dataclass(frozen=True)
class FreeTimeResult:
    """Result of :func:`optimize_final_time`.

    Attributes:
      trajectory: the plan at the chosen t_f.
      t_f: chosen final time [s].
      objective: ``J*(t_f) + w_T t_f`` at the chosen t_f.
      history: list of ``(t_f, objective)`` per accepted step, starting at the initial t_f.
    """

    trajectory: object
    t_f: float
    objective: float
    history: list


def optimize_final_time(
    start,
    goal,
    points_world,
    goal_pixels,
    camera,
    t_f,
    *,
    time_weight: float = 1.0,
    steps: int = 10,
    bounds: tuple[float, float] = (0.5, 30.0),
    **solve_kwargs,
) -> FreeTimeResult:
    """Optimize the final time together with the trajectory.

    Minimizes ``F(t_f) = J*(t_f) + w_T t_f`` over t_f, where ``J*(t_f)`` is the optimal
    trajectory cost at fixed t_f (:func:`ovs_jax.optimize_trajectory`) and the time
    term ``w_T t_f`` (``time_weight`` w_T [cost/s]) prices duration: without it the
    effort terms alone always prefer slower flight. ``dF/dt_f`` comes exactly from the
    implicit gradient (envelope theorem: ``dJ*/dt_f = ∂J/∂t_f`` at the optimum); steps
    are Newton-like on ``log t_f`` with a secant curvature estimate and backtracking,
    kept inside ``bounds`` [s].

    Returns:
      :class:`FreeTimeResult`.
    """
    if not (time_weight >= 0 and math.isfinite(time_weight)):
        raise ValueError(f"time_weight must be finite and >= 0, got {time_weight}")
    lo, hi = bounds
    if not (0 < lo < hi):
        raise ValueError(f"bounds must satisfy 0 < low < high, got {bounds}")
    if not (lo <= float(t_f) <= hi):
        raise ValueError(f"t_f = {t_f} is outside bounds {bounds}")

    def objective(log_tf):
        tf = jnp.exp(log_tf)
        traj = optimize_trajectory(
            start, goal, points_world, goal_pixels, camera, tf, **solve_kwargs
        )
        return traj.info.cost + time_weight * tf, traj

    value_and_grad = jax.jit(jax.value_and_grad(objective, has_aux=True))  # one compile
    x = math.log(float(t_f))
    (f, traj), g = value_and_grad(x)
    f, g = float(f), float(g)
    history = [(float(t_f), f)]
    step = 0.3  # initial trust in log-time
    prev = None
    for _ in range(int(steps)):
        if prev is not None and abs(x - prev[0]) > 1e-12:
            curv = (g - prev[1]) / (x - prev[0])
            delta = -g / curv if curv > 0 else -math.copysign(step, g)
        else:
            delta = -math.copysign(step, g)
        delta = max(-step, min(step, delta))
        accepted = False
        for _ in range(6):
            xn = min(max(x + delta, math.log(lo)), math.log(hi))
            (fn, trajn), gn = value_and_grad(xn)
            if float(fn) < f:
                prev = (x, g)
                x, f, g, traj = xn, float(fn), float(gn), trajn
                history.append((math.exp(x), f))
                accepted = True
                break
            delta *= 0.5
        if not accepted or abs(g) < 1e-9:
            break
    return FreeTimeResult(traj, math.exp(x), f, history)


@dataclasses.dataclass(frozen=True)
class TuneResult:
    """Result of :func:`tune_weights`.

    Attributes:
      weights: tuned :class:`Weights`.
      initial_weights: the starting :class:`Weights`.
      history: list of dicts per step: ``objective``, ``max_pixel_error``,
        ``rms_thrust`` (worst over the batch), ``image`` (H), ``thrust`` (R_T).
    """

    weights: object
    initial_weights: object
    history: list


def tuning_objective(
    trajectories, thrust_budget: float, *, temperature: float = 20.0, penalty: float = 100.0
):
    """Smooth version of "worst image error over speeds and time, subject to an RMS
    thrust budget":

    ``τ·logsumexp(e_{b,k}/τ) + ρ·Σ_b max(0, RMS_T_b - T_budget)²`` with e_{b,k} the
    plan's mean pixel error at sample k of speed b (τ = ``temperature`` [px],
    ρ = ``penalty`` [1/N²]). Returns ``(objective, max_pixel_error, worst_rms_thrust)``.
    """
    e = trajectories.image_error
    smooth_max = temperature * jax.nn.logsumexp(e / temperature)
    rms = jnp.sqrt(jnp.mean(trajectories.thrust**2, axis=-1))
    over = jnp.maximum(rms - thrust_budget, 0.0)
    return smooth_max + penalty * jnp.sum(over**2), jnp.max(e), jnp.max(rms)


def tune_weights(
    start,
    goal,
    points_world,
    goal_pixels,
    camera,
    final_times,
    *,
    thrust_budget: float,
    weights=None,
    tune_thrust_weight: bool = False,
    steps: int = 5,
    learning_rate: float = 0.2,
    optimizer: Callable | None = None,
    **solve_kwargs,
) -> TuneResult:
    """Tune the image weight H (and optionally the thrust weight R_T) with optax
    (for vehicles whose controls end with a thrust and whose weights have
    ``image`` and ``control`` fields, as the quadrotor's :class:`~ovs_jax.Weights`).

    Minimizes :func:`tuning_objective` over ``log H`` (and ``log R_T``) by gradient
    descent (``optax.adam(learning_rate)`` unless ``optimizer`` is given), every
    objective evaluation being one batched solve over ``final_times`` and every
    gradient the implicit gradient through it.

    Returns:
      :class:`TuneResult` with the best weights seen (lowest objective).
    """
    weights = default_vehicle().default_weights() if weights is None else weights
    final_times = jnp.asarray(final_times, jnp.result_type(float))
    if final_times.ndim != 1 or final_times.shape[0] < 1:
        raise ValueError(f"final_times must be a non-empty 1-D array, got {final_times.shape}")
    if not (thrust_budget > 0 and math.isfinite(thrust_budget)):
        raise ValueError(f"thrust_budget must be finite and > 0, got {thrust_budget}")
    if float(weights.image) <= 0:
        raise ValueError("tune_weights tunes OVS: weights.image must be > 0")

    def build(theta):
        w = weights.replace(image=jnp.exp(theta[0]))
        if tune_thrust_weight:
            w = w.replace(control=jnp.asarray(weights.control).at[3].set(jnp.exp(theta[1])))
        return w

    def loss(theta):
        trajs = optimize_trajectory(
            start,
            goal,
            points_world,
            goal_pixels,
            camera,
            final_times,
            weights=build(theta),
            **solve_kwargs,
        )
        obj, emax, rms = tuning_objective(trajs, thrust_budget)
        return obj, (emax, rms)

    value_and_grad = jax.jit(jax.value_and_grad(loss, has_aux=True))  # one compile
    theta = jnp.array(
        [math.log(float(weights.image)), math.log(float(np.asarray(weights.control)[3]))]
    )
    opt = optimizer or optax.adam(learning_rate)
    state = opt.init(theta)
    history = []
    best = (math.inf, theta)
    for _ in range(int(steps) + 1):
        (obj, (emax, rms)), grad = value_and_grad(theta)
        if not tune_thrust_weight:
            grad = grad.at[1].set(0.0)
        history.append(
            dict(
                objective=float(obj),
                max_pixel_error=float(emax),
                rms_thrust=float(rms),
                image=float(jnp.exp(theta[0])),
                thrust=float(jnp.exp(theta[1])),
            )
        )
        if float(obj) < best[0]:
            best = (float(obj), theta)
        if len(history) > steps:
            break
        updates, state = opt.update(grad, state, theta)
        theta = optax.apply_updates(theta, updates)
    final = build(best[1])
    final = final.replace(image=float(final.image), control=np.asarray(final.control, dtype=float))
    return TuneResult(final, weights, history)
