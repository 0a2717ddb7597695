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

from . import bezier as bz
from .augmented import (
    Multipliers,
    constraint_rows,
    initial_multipliers,
    max_row_violation,
    per_row,
    row_values,
    solve_augmented,
    with_violations,
)
from .dense_check import dense_violation
from .discretization import Discretization, discretize
from .problem import PlannerConfig, PlanningProblem
from .solver import SolverInfo, solve_structured

__all__ = [
    "DIFFERENTIATION_POLISH",
    "cost_gradient",
    "differentiable_solution",
    "kkt_polish",
    "optimal_constrained_weights",
    "optimal_cost",
    "optimal_weights",
    "unrolled_constrained_weights",
    "unrolled_weights",
]

DIFFERENTIATION_POLISH = 2
"""Exact-Newton polishing steps that run whenever the solve is differentiated in
reverse mode (at least this many; more when ``PlannerConfig.polish_iterations``
asks for more). The implicit rule assumes ∂J/∂S = 0 at S*; a solve stopped by its
relative tolerance (1e-7) leaves a gradient of the optimum off by ~1e-3 relative,
two Newton steps bring it to ~1e-6."""


def cost_gradient(s, problem: PlanningProblem, config: PlannerConfig):
    """``∂J/∂S`` at S: ``(n_free, m)``."""
    return jax.grad(discretize(problem, config).cost)(s)


def _gauss_newton(config: PlannerConfig, problem: PlanningProblem):
    """The discretization and the structured Gauss–Newton solve of ``problem``."""
    disc = discretize(problem, config)
    s, info = solve_structured(
        disc.residual,
        disc.unit_basis,
        disc.offset,
        disc.s_init,
        config.options,
        functools.partial(disc.normal, gram_dtype=config.gram_dtype),
        disc.sample_cost,
        disc.basis_scale,
    )
    return disc, s, info


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def optimal_weights(config: PlannerConfig, problem: PlanningProblem):
    """``S*(θ) = argmin_S J(S; θ)`` by the structured Gauss–Newton solver, with a
    reverse-mode rule from the implicit function theorem (see :func:`_optimal_weights_bwd`).

    θ = ``problem``: every input of the solve (start, goal, features, camera, t_f,
    weights, vehicle parameters). Returns ``(S* (n_free, m), SolverInfo)``.
    """
    disc, s, info = _gauss_newton(config, problem)
    if config.polish_iterations > 0:
        s, info, _ = _newton_polish(s, info, disc, config.polish_iterations)
    return s, info


def unrolled_weights(config: PlannerConfig, problem: PlanningProblem):
    """``S(θ)`` as the structured Gauss–Newton solver computes it, differentiated
    through the iterations that ran (``PlannerConfig.gradient = "unrolled"``): no
    custom rule and no polishing beyond ``polish_iterations``, so that a derivative is
    that of the forward computation itself. The real-time mode's exactly-k
    ``fori_loop`` (its full-or-no step judged by Armijo, no inner search) goes through
    reverse mode as it is; a converging solve runs its bounded, reverse-differentiable
    form (``SolverOptions.reverse_differentiable``: the same iterations). Returns
    ``(S (n_free, m), SolverInfo)``, the info's cost differentiable as computed."""
    disc, s, info = _gauss_newton(_reverse_differentiable(config), problem)
    if config.polish_iterations > 0:
        s, info, _ = _newton_polish(s, info, disc, config.polish_iterations)
    return s, info


def unrolled_constrained_weights(config: PlannerConfig, problem: PlanningProblem):
    """``(S(θ), SolverInfo, Multipliers)`` of a constrained problem as the
    augmented-Lagrangian solve computes it (:mod:`.augmented`), differentiated through
    the passes and iterations that ran (``PlannerConfig.gradient = "unrolled"``): the
    inner solves' bounded, reverse-differentiable form, the multiplier and penalty
    updates and the dense check's tightening by ordinary AD (the real-time mode: one
    inner solve of k iterations and one update; the convergence mode: the outer
    passes as a bounded ``fori_loop``). No polishing; ``info.cost`` is J(S) as
    computed."""
    _, _, s, info, mult = _augmented(_reverse_differentiable(config), problem)
    return s, info, mult


def _reverse_differentiable(config: PlannerConfig) -> PlannerConfig:
    """``config`` whose solver runs its loops in their bounded, reverse-differentiable
    form (``SolverOptions.reverse_differentiable``)."""
    options = dataclasses.replace(config.options, reverse_differentiable=True)
    return dataclasses.replace(config, options=options)


def _cost_hessian(disc: Discretization, s):
    """The exact Hessian ``∂²J/∂S²`` ``(n, n)`` (n = S.size) of the cost of one
    discretized problem, forward over reverse mode, with the discretization built
    once outside the differentiation. (``jax.jacfwd`` of :func:`cost_gradient`, which
    discretizes inside, gives the same matrix but ran ~100× slower on CPU: 0.97 s
    against 10 ms for n_k = 12, N = 16, M = 20.)"""
    return jax.hessian(disc.cost)(s).reshape(s.size, s.size)


def _newton_polish(s, info: SolverInfo, disc: Discretization, iterations: int):
    """Exact Newton steps ``S ← S - H⁻¹ ∂J/∂S`` (exact, symmetrized Hessian) after
    Gauss–Newton, each kept only if it does not raise the cost: quadratic convergence
    to the stationary point that implicit differentiation assumes.

    One ``fori_loop`` of ``iterations + 1`` passes, each evaluating ∂J/∂S and H at the
    current S (the last pass takes no step), so that the program holds one copy of
    the Hessian. Returns ``(S, info, H at S (n, n))``: the implicit rule reuses H."""
    n = s.size

    def derivatives(w):
        h = _cost_hessian(disc, w)
        return jax.grad(disc.cost)(w), 0.5 * (h + h.T)

    def step(i, carry):
        w, c, _, _ = carry
        g, h = derivatives(w)
        new = w - jnp.linalg.solve(h, g.reshape(n)).reshape(w.shape)
        c_new = disc.cost(new)
        ok = (i < iterations) & jnp.isfinite(c_new) & (c_new <= c)
        return jnp.where(ok, new, w), jnp.where(ok, c_new, c), g, h

    init = (s, info.cost, jnp.zeros_like(s), jnp.zeros((n, n), s.dtype))
    s, c, g, h = jax.lax.fori_loop(0, iterations + 1, step, init)
    return s, dataclasses.replace(info, cost=c, gradient_norm=jnp.linalg.norm(g)), h


def _optimal_weights_fwd(config, problem):
    """The solve, then max(``polish_iterations``, :data:`DIFFERENTIATION_POLISH`)
    Newton steps that make S* stationary enough for the implicit rule: a
    differentiated solve returns the polished optimum. Keeps S* and its Hessian."""
    disc, s, info = _gauss_newton(config, problem)
    iterations = max(config.polish_iterations, DIFFERENTIATION_POLISH)
    s, info, hess = _newton_polish(s, info, disc, iterations)
    return (s, info), (s, hess, problem)


def _optimal_weights_bwd(config, residuals, cotangents):
    """Implicit differentiation at the optimum.

    Stationarity ``g(S*, θ) = ∂J/∂S (S*, θ) = 0`` gives ``dS*/dθ = -H⁻¹ ∂g/∂θ`` with
    the exact Hessian ``H = ∂g/∂S`` (not the Gauss–Newton one; the forward pass's
    polishing evaluated it at S*). For a cotangent S̄: solve ``H λ = S̄`` and return
    ``θ̄ = -(∂g/∂θ)ᵀ λ`` (one VJP). No iteration is differentiated.
    """
    s, hess, problem = residuals
    s_bar = cotangents[0]
    lam = jnp.linalg.solve(hess, s_bar.reshape(s.size)).reshape(s.shape)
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


# --------------------------------------------------------------------- constrained


def _augmented(config: PlannerConfig, problem: PlanningProblem):
    """The discretization, constraint rows and augmented-Lagrangian solve of ``problem``."""
    disc = discretize(problem, config)
    rows = constraint_rows(problem, disc, config.spec)
    mult0 = problem.multipliers
    if mult0 is None:
        mult0 = initial_multipliers(
            rows, disc.offset.shape[0], disc.offset.dtype, config.constraint_options
        )
    s, info, mult = solve_augmented(disc, rows, config, mult0, problem)
    return disc, rows, s, info, mult


def _active(mult: Multipliers):
    """The active rows: positive multipliers (the exempt rows at t = 0 have none)."""
    return mult.sample > 0, mult.hull > 0


def _kkt_solve(hess, jac, rhs_s, rhs_g):
    """Solve ``[[H, Aᵀ], [A, 0]] [v; w] = [rhs_s; rhs_g]`` for the active rows' Jacobian
    A ``(R, n)`` (inactive rows zeroed), through the eigendecomposition of ``AᵀA``
    (n × n, branch-free): ``v = v_r + v_n`` with ``v_r = A⁺ rhs_g`` in A's row space and
    ``v_n`` in its nullspace solving ``P H P v_n = P (rhs_s − H v_r)``; then the
    minimum-norm ``w = A (AᵀA)⁺ (rhs_s − H v)``."""
    n = hess.shape[0]
    gram = jac.T @ jac
    e, vecs = jnp.linalg.eigh(gram)
    in_range = e > 1e-10 * jnp.maximum(jnp.max(e), 1e-300)
    inv = jnp.where(in_range, 1.0 / jnp.where(in_range, e, 1.0), 0.0)
    pinv = (vecs * inv) @ vecs.T  # (AᵀA)⁺
    proj_range = (vecs * in_range) @ vecs.T
    proj_null = jnp.eye(n, dtype=hess.dtype) - proj_range
    v_r = pinv @ (jac.T @ rhs_g)
    lhs = proj_null @ hess @ proj_null + proj_range
    v_n = jnp.linalg.solve(lhs, proj_null @ (rhs_s - hess @ v_r))
    v = v_r + v_n
    w = jac @ (pinv @ (rhs_s - hess @ v))
    return v, w


def _cost_and_active_rows(w, problem, config, mult, disc=None):
    """``(J(W), the active rows (R,), their multipliers (R,))`` at weights W: the sample
    rows then the hull rows, the inactive ones (ν = 0) zeroed. ``problem`` is
    discretized inside unless ``disc`` is given, so that derivatives in θ include the
    boundary conditions'. The Lagrangian is ``J + ν · rows``."""
    disc = discretize(problem, config) if disc is None else disc
    rows = constraint_rows(problem, disc, config.spec)
    on_s, on_h = _active(mult)
    flats = disc.flats(w)
    g_s = jax.vmap(rows.sample)(flats, jnp.arange(flats.shape[0]))
    active = jnp.concatenate(
        [jnp.where(on_s, g_s, 0.0).reshape(-1), jnp.where(on_h, rows.hull(w), 0.0)]
    )
    nu = jnp.concatenate(
        [jnp.where(on_s, mult.sample, 0.0).reshape(-1), jnp.where(on_h, mult.hull, 0.0)]
    )
    return disc.cost(w), active, nu


def _lagrangian(w, problem, config, mult, disc=None):
    """``L = J + Σ_A ν g`` at weights W (see :func:`_cost_and_active_rows`)."""
    cost, active, nu = _cost_and_active_rows(w, problem, config, mult, disc)
    return cost + jnp.dot(nu, active)


def kkt_polish(s, info, mult, disc, rows, problem, config, iterations=None):
    """Newton steps on the KKT conditions of the active rows A (λ > 0) after the
    augmented Lagrangian, which stops once every row is within its tolerance (1e-6),
    its multipliers still moving: ``∇J(S) + Aᵀν = 0`` and ``g_A(S) + c_A = 0`` (c the
    backoff and tightening the solve enforces, so the active rows stay where the solve
    put them), each step

        [[H, Aᵀ], [A, 0]] [δS; ν⁺] = −[∇J; g_A + c_A]

    with H the exact Hessian of the Lagrangian ``J + ν·g_A`` (:func:`_kkt_solve`).
    A step is kept only if it lowers the KKT residual ``‖∇J + Aᵀν‖ + ‖g_A + c_A‖``,
    keeps ν ≥ 0 and every row within the tolerance (the samples', the hull's and the
    dense grid's); then S and the active rows' λ are those of the polished point.
    ``iterations``: default ``config.polish_iterations``. Returns ``(S, info, mult)``
    (the info's cost and violations at the returned S, its ``gradient_norm`` the
    stationarity residual ``‖∇J + Aᵀν‖``)."""
    copts = config.constraint_options
    iterations = config.polish_iterations if iterations is None else iterations
    n = s.size
    on_s, on_h = _active(mult)
    tight = per_row(rows.sample_sizes, mult.tightening) + copts.backoff
    shift = jnp.concatenate(
        [jnp.where(on_s, tight, 0.0).reshape(-1), jnp.where(on_h, copts.backoff, 0.0)]
    )
    on = jnp.concatenate([on_s.reshape(-1), on_h])

    def active_rows(w):
        return _cost_and_active_rows(w, problem, config, mult, disc)[1] + shift

    def kkt(w, nu):
        jac = jax.jacfwd(active_rows)(w).reshape(-1, n)
        grad = jax.grad(disc.cost)(w).reshape(n)
        g = active_rows(w)
        return jnp.linalg.norm(grad + jac.T @ nu) + jnp.linalg.norm(g), grad, jac, g

    def feasible(w):
        worst = max_row_violation(*row_values(disc, rows, w))  # the plain rows, g
        dense = dense_violation(problem, config, rows, bz.control_points(config.spec, w, disc.k_r))
        return jnp.maximum(worst, jnp.max(dense, initial=0.0)) <= copts.tolerance

    nu0 = _cost_and_active_rows(s, problem, config, mult, disc)[2]

    def step(_, carry):
        w, nu, res = carry
        _, grad, jac, g = kkt(w, nu)
        hess = jax.hessian(lambda x: disc.cost(x) + jnp.dot(nu, active_rows(x)))(w)
        hess = hess.reshape(n, n)
        delta, nu_new = _kkt_solve(0.5 * (hess + hess.T), jac, -grad, -g)
        new = w + delta.reshape(w.shape)
        res_new = kkt(new, nu_new)[0]
        ok = jnp.isfinite(res_new) & (res_new < res) & jnp.all(jnp.where(on, nu_new >= 0, True))
        ok = ok & feasible(new)
        return jnp.where(ok, new, w), jnp.where(ok, nu_new, nu), jnp.where(ok, res_new, res)

    res0 = kkt(s, nu0)[0]
    s, nu, _ = jax.lax.fori_loop(0, iterations, step, (s, nu0, res0))
    _, grad, jac, _ = kkt(s, nu)
    num_sample = mult.sample.size
    mult = dataclasses.replace(
        mult,
        sample=jnp.where(on_s, nu[:num_sample].reshape(mult.sample.shape), mult.sample),
        hull=jnp.where(on_h, nu[num_sample:], mult.hull),
    )
    dense = dense_violation(problem, config, rows, bz.control_points(config.spec, s, disc.k_r))
    info = dataclasses.replace(
        info, cost=disc.cost(s), gradient_norm=jnp.linalg.norm(grad + jac.T @ nu)
    )
    return s, with_violations(info, dense, rows, s), mult


def _constrained_hessian_and_jacobian(s, problem, config, mult):
    """The Lagrangian's exact Hessian ``(n, n)`` at S and the active rows' Jacobian
    ``(R, n)`` (sample rows then hull rows; inactive rows zero), with the
    discretization built once outside the differentiation."""
    disc = discretize(problem, config)
    n = s.size
    hess = jax.hessian(lambda w: _lagrangian(w, problem, config, mult, disc))(s)
    jac = jax.jacfwd(lambda w: _cost_and_active_rows(w, problem, config, mult, disc)[1])(s)
    hess = hess.reshape(n, n)
    return 0.5 * (hess + hess.T), jac.reshape(-1, n)


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def optimal_constrained_weights(config: PlannerConfig, problem: PlanningProblem):
    """``S*(θ)`` of the constrained problem by the augmented Lagrangian
    (:mod:`.augmented`), with a reverse-mode rule from the KKT conditions at the
    optimum, active constraints included (see :func:`_constrained_bwd`).

    Returns ``(S* (n_free, m), SolverInfo, Multipliers)``.
    """
    disc, rows, s, info, mult = _augmented(config, problem)
    if config.polish_iterations > 0:
        s, info, mult = kkt_polish(s, info, mult, disc, rows, problem, config)
    return s, info, mult


def _constrained_fwd(config, problem):
    """The solve, then max(``polish_iterations``, :data:`DIFFERENTIATION_POLISH`)
    Newton steps on its KKT conditions (:func:`kkt_polish`): the KKT rule assumes
    them met, which the augmented Lagrangian alone meets only to its tolerance."""
    disc, rows, s, info, mult = _augmented(config, problem)
    iterations = max(config.polish_iterations, DIFFERENTIATION_POLISH)
    s, info, mult = kkt_polish(s, info, mult, disc, rows, problem, config, iterations)
    return (s, info, mult), (s, mult, problem)


def _constrained_bwd(config, residuals, cotangents):
    """KKT sensitivity. With the active rows A (ν > 0) at S* the optimum satisfies
    ``∇_S L(S*, θ) = ∇J + Σ_A ν_i ∇g_i = 0`` and ``g_A(S*, θ) = 0``; differentiating,

        [[H, Aᵀ], [A, 0]] [dS; dν] = −[∂_θ ∇_S L; ∂_θ g_A] dθ,

    with H the Lagrangian's exact Hessian. For a cotangent S̄, solve the (symmetric)
    system ``[[H, Aᵀ], [A, 0]] [v; w] = [S̄; 0]`` (:func:`_kkt_solve`) and return
    ``θ̄ = −(∂_θ ∇_S L)ᵀ v − (∂_θ g_A)ᵀ w`` (one VJP). Rows inactive at S* do not
    move the optimum for a small dθ (strict complementarity assumed)."""
    s, mult, problem = residuals
    s_bar = cotangents[0]
    hess, jac = _constrained_hessian_and_jacobian(s, problem, config, mult)
    v, w = _kkt_solve(hess, jac, s_bar.reshape(s.size), jnp.zeros(jac.shape[0], s.dtype))

    def stationarity_and_rows(p):
        grad_l = jax.grad(lambda x: _lagrangian(x, p, config, mult))(s)
        return grad_l, _cost_and_active_rows(s, p, config, mult)[1]

    _, vjp = jax.vjp(stationarity_and_rows, problem)
    (problem_bar,) = vjp((-v.reshape(s.shape), -w))
    return (problem_bar,)


optimal_constrained_weights.defvjp(_constrained_fwd, _constrained_bwd)


def differentiable_solution(config: PlannerConfig, problem: PlanningProblem):
    """``(S, SolverInfo, multipliers)`` of ``problem``, differentiated as
    ``config.gradient`` says: the implicit rule (:func:`optimal_weights`, constrained:
    :func:`optimal_constrained_weights`; the info's cost J(S*; θ) by the envelope
    theorem, :func:`optimal_cost`) or through the iterations that ran
    (:func:`unrolled_weights`; the solver's own cost differentiated as is).
    ``multipliers`` is None without constraints.

    """
    if config.gradient == "unrolled":
        if problem.constraints:
            return unrolled_constrained_weights(config, problem)
        return (*unrolled_weights(config, problem), None)
    multipliers = None
    if problem.constraints:
        s, info, multipliers = optimal_constrained_weights(config, problem)
    else:
        s, info = optimal_weights(config, problem)
    # ∂J/∂S = 0 at S*, so dJ*/dθ = ∂J/∂θ, without a second evaluation when nothing
    # is differentiated.
    info = dataclasses.replace(info, cost=optimal_cost(config, info.cost, s, problem))
    return s, info, multipliers
