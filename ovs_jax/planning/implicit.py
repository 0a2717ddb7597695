"""The solve as a differentiable function of its problem (implicit function theorem).

:func:`optimal_weights` returns ``S*(θ) = argmin_S J(S; θ)`` for a
:class:`~ovs_jax.planning.PlanningProblem` θ by the structured Gauss–Newton solver
of :mod:`.solver`, with a reverse-mode rule that differentiates the optimality
condition instead of the iterations; :func:`optimal_cost` returns J(S*; θ) with the
envelope-theorem derivative. Optional exact-Newton polishing steps
(``PlannerConfig.polish_iterations``) converge S* to machine precision, which the
implicit rule assumes.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

from .discretization import Discretization, discretize
from .problem import PlannerConfig, PlanningProblem
from .solver import SolverInfo, solve_structured

__all__ = ["DIFFERENTIATION_POLISH", "cost_gradient", "optimal_cost", "optimal_weights"]

DIFFERENTIATION_POLISH = 2
"""Exact-Newton polishing steps that run whenever the solve is differentiated in
reverse mode (at least this many; more when ``PlannerConfig.polish_iterations``
asks for more). The implicit rule assumes ∂J/∂S = 0 at S*; a solve stopped by its
relative tolerance (1e-7) leaves a gradient of the optimum off by ~1e-3 relative,
two Newton steps bring it to ~1e-6."""


def cost_gradient(s, problem: PlanningProblem, config: PlannerConfig):
    """``∂J/∂S`` at S: ``(n_free, m)``."""
    return jax.grad(discretize(problem, config).cost)(s)


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def optimal_weights(config: PlannerConfig, problem: PlanningProblem):
    """``S*(θ) = argmin_S J(S; θ)`` by the structured Gauss–Newton solver, with a
    reverse-mode rule from the implicit function theorem (see :func:`_optimal_weights_bwd`).

    θ = ``problem``: every input of the solve (start, goal, features, camera, t_f,
    weights, vehicle parameters). Returns ``(S* (n_free, m), SolverInfo)``.
    """
    disc = discretize(problem, config)
    s, info = solve_structured(
        disc.residual,
        disc.unit_basis,
        disc.offset,
        disc.s_init,
        config.options,
        disc.normal,
        disc.sample_cost,
        disc.basis_scale,
    )
    if config.polish_iterations > 0:
        s, info = _newton_polish(s, info, disc, problem, config, config.polish_iterations)
    return s, info


def _newton_polish(
    s, info: SolverInfo, disc: Discretization, problem, config: PlannerConfig, iterations: int
):
    """Exact Newton steps ``S ← S - H⁻¹ ∂J/∂S`` (exact Hessian) after Gauss–Newton, each
    kept only if it does not raise the cost: quadratic convergence to the stationary
    point that implicit differentiation assumes."""
    n = s.size

    def step(_, carry):
        w, c = carry
        g = cost_gradient(w, problem, config)
        h = jax.jacfwd(cost_gradient, argnums=0)(w, problem, config).reshape(n, n)
        new = w - jnp.linalg.solve(0.5 * (h + h.T), g.reshape(n)).reshape(w.shape)
        c_new = disc.cost(new)
        ok = jnp.isfinite(c_new) & (c_new <= c)
        return jnp.where(ok, new, w), jnp.where(ok, c_new, c)

    s, c = jax.lax.fori_loop(0, iterations, step, (s, info.cost))
    g = cost_gradient(s, problem, config)
    return s, dataclasses.replace(info, cost=c, gradient_norm=jnp.linalg.norm(g))


def _optimal_weights_fwd(config, problem):
    """The solve, then (when the configuration polishes less) the
    :data:`DIFFERENTIATION_POLISH` Newton steps that make S* stationary enough for
    the implicit rule: a differentiated solve returns the polished optimum."""
    s, info = optimal_weights(config, problem)
    extra = DIFFERENTIATION_POLISH - config.polish_iterations
    if extra > 0:
        disc = discretize(problem, config)
        s, info = _newton_polish(s, info, disc, problem, config, extra)
    return (s, info), (s, problem)


def _optimal_weights_bwd(config, residuals, cotangents):
    """Implicit differentiation at the optimum.

    Stationarity ``g(S*, θ) = ∂J/∂S (S*, θ) = 0`` gives ``dS*/dθ = -H⁻¹ ∂g/∂θ`` with
    the exact Hessian ``H = ∂g/∂S`` (not the Gauss–Newton one). For a cotangent S̄:
    solve ``H λ = S̄`` and return ``θ̄ = -(∂g/∂θ)ᵀ λ`` (one VJP). No iteration is
    differentiated; the cost is one 4(n_k - 8)-square Hessian and one solve.
    """
    s, problem = residuals
    s_bar = cotangents[0]
    n = s.size
    hess = jax.jacfwd(cost_gradient, argnums=0)(s, problem, config).reshape(n, n)
    hess = 0.5 * (hess + hess.T)
    lam = jnp.linalg.solve(hess, s_bar.reshape(n)).reshape(s.shape)
    _, vjp = jax.vjp(lambda p: cost_gradient(s, p, config), problem)
    (problem_bar,) = vjp(-lam)
    return (problem_bar,)


optimal_weights.defvjp(_optimal_weights_fwd, _optimal_weights_bwd)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def optimal_cost(config: PlannerConfig, value, s, problem: PlanningProblem):
    """``J(S, θ)`` whose value the solver already computed (``value``): returns it, and
    differentiates as ``dJ = ∂J/∂S dS + ∂J/∂θ dθ`` (the tangent of ``value`` is ignored)."""
    del s, problem
    return value


@optimal_cost.defjvp
def _optimal_cost_jvp(config, primals, tangents):
    value, s, problem = primals
    _, ds, dproblem = tangents

    def cost(w, p):
        return discretize(p, config).cost(w)

    return value, jax.jvp(cost, (s, problem), (ds, dproblem))[1]
