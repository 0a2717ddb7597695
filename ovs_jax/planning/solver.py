"""Structured Gauss–Newton / Levenberg–Marquardt over Bézier nullspace weights.

The decision variable is ``S`` ``(n_free, m)`` (ξ = S.ravel()). Flat derivatives at
the samples are affine in S,

    F[k, d, j] = F_R[k, d, j] + Σ_l G[d, k, l] S[l, j],

(G = t_f^{-d} Φ_d B_N, F_R the particular solution's derivatives), and sample k's
residual r_k depends on S only through F[k]. So the Gauss–Newton matrices are
assembled from per-sample Jacobians ``A_k = ∂r_k/∂F[k]`` ``(r, (d+1) m)`` — exact,
from ``jax.jacfwd`` — as

    JᵀJ = Σ_k L_kᵀ (A_kᵀ A_k) L_k,   Jᵀh = Σ_k L_kᵀ A_kᵀ r_k,

with ``L_k = ∂F[k]/∂S`` the constant map above, never forming the dense
``(Σ_k r, n_free m)`` Jacobian. A step solves ``(JᵀJ + λ D) δ = -Jᵀh``
(D = diag(JᵀJ) + tiny·I, Levenberg–Marquardt), then a backtracking line search
tries α = 1, ½, ¼, ⅛ in turn and keeps the first with Armijo decrease. λ shrinks
after full steps and grows after rejected ones. The normal equations are evaluated
at the top of an iteration (kept from the last one after a rejected step), so the
compiled loop holds one copy of them and one of the cost. Real-time iterations
(``fixed_iterations``: exactly k iterations, one trial point each, no branch)
evaluate them at the trial points instead, whose cost comes with them: k
iterations cost k evaluations of the normal equations and one of the cost.

Stops (inside jit, never raising) with a :class:`SolverStatus`: CONVERGED when the
relative cost decrease of an accepted step falls below ``rtol`` or the step below
``xtol``, or when no step decreases the cost even at large damping; MAX_ITERATIONS;
NONFINITE when the cost is NaN/inf.
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax.scipy.linalg  # noqa: F401  (jax.scipy.linalg.cho_solve)

from ..compilation import batched_like

__all__ = [
    "SolverInfo",
    "SolverOptions",
    "SolverStatus",
    "normal_from_residual",
    "solve_structured",
]


class SolverStatus(enum.IntEnum):
    """Result codes of the trajectory solver (``SolverInfo.status``).

    CONVERGED, MAX_ITERATIONS and NONFINITE come from the iterations.
    FEATURES_BEHIND_CAMERA is set by :func:`ovs_jax.planning.solve` on an OVS plan
    (H > 0) with no (unmasked) feature in front of the camera at the goal pose: the
    goal pixels cannot be the features' projections there, so the image term is
    meaningless whatever the iterations did.
    CONTROL_LIMITS is set by :func:`ovs_jax.planning.solve` on a plan that a vehicle
    with a ``plan_feasible`` check refuses (e.g. the car's steering limit exceeded:
    the boundary conditions ask for a turn tighter than the car can make).
    """

    CONVERGED = 0
    MAX_ITERATIONS = 1
    NONFINITE = 2
    FEATURES_BEHIND_CAMERA = 3
    CONTROL_LIMITS = 4


@dataclasses.dataclass(frozen=True)
class SolverOptions:
    """Static solver configuration (hashable).

    Attributes:
      max_iterations: iteration cap.
      rtol: stop when an accepted step lowers the cost by less than ``rtol·cost``.
      xtol: stop when ``‖αδ‖ ≤ xtol (‖ξ‖ + xtol)``.
      initial_damping: λ₀ (relative to diag(JᵀJ)). 1e-3: from an MPC warm start
        the first step at 1e-4 overshot (gain ratio 0.18) and a re-plan took 3
        iterations instead of 2.
      jacobian: ``"exact"`` (structured autodiff) or ``"forward_difference"``
        (dense one-sided differences of the whole residual, the paper's method;
        for benchmarks).
      fd_step: relative step of the forward differences.
      fixed_iterations: real-time iterations: run exactly ``max_iterations``
        iterations (an iterate that met the tolerance stays where it is), each with
        one trial point (no line search: a rejected step only raises the
        Levenberg–Marquardt damping; the normal equations are evaluated at the
        trial points, so k iterations cost k of them and one cost evaluation) and
        no data-dependent branch, so that a
        ``vmap``-ped batch costs the work of its iterations (the convergence mode's
        ``while_loop`` runs every element until the slowest stops and evaluates both
        branches of its line search). ``num_iterations`` still counts the iterations
        up to convergence; a status of MAX_ITERATIONS means the tolerance was not met.
      unroll_limit: in the fixed mode, budgets up to this many iterations are
        unrolled into straight-line code (one copy of the iteration per step: at
        paper size k = 2 unrolled compiled 10 s longer than the rolled loop and
        ran no faster on CPU, hence 1).
    """

    max_iterations: int = 50
    rtol: float = 1e-7
    xtol: float = 1e-9
    initial_damping: float = 1e-3
    jacobian: str = "exact"
    fd_step: float = 1e-6
    fixed_iterations: bool = False
    unroll_limit: int = 1

    def __post_init__(self):
        if self.jacobian not in ("exact", "forward_difference"):
            raise ValueError(
                f"jacobian must be 'exact' or 'forward_difference', got {self.jacobian!r}"
            )
        if int(self.max_iterations) < 0:
            raise ValueError(f"max_iterations must be >= 0, got {self.max_iterations}")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SolverInfo:
    """What the solver did.

    Attributes:
      status: ``()`` int, a :class:`SolverStatus`.
      num_iterations: ``()`` int, iterations taken.
      cost: ``()`` final cost J = ½‖h‖².
      initial_cost: ``()`` cost of the initial guess.
      cost_history: ``(max_iterations + 1,)`` cost after each iteration
        (entry 0 = initial); entries past ``num_iterations`` repeat the final cost.
      gradient_norm: ``()`` ‖Jᵀh‖ at the solution.
    """

    status: jax.Array
    num_iterations: jax.Array
    cost: jax.Array
    initial_cost: jax.Array
    cost_history: jax.Array
    gradient_norm: jax.Array

    @property
    def converged(self):
        """``status == CONVERGED``."""
        return self.status == SolverStatus.CONVERGED


class _Carry(NamedTuple):
    s: jax.Array
    cost: jax.Array  # at s; with grad and hess, the normal equations at s
    grad: jax.Array
    hess: jax.Array
    damping: jax.Array
    iteration: jax.Array
    status: jax.Array  # -1 while running
    history: jax.Array
    grad_norm: jax.Array
    fresh: jax.Array  # cost, grad and hess hold the normal equations at s


_STEPS = (1.0, 0.5, 0.25, 0.125)


def normal_from_residual(sample_residual: Callable) -> Callable:
    """Per-sample Gauss–Newton terms from a residual by ``jax.jacfwd``.

    Returns ``(flat, k) -> (r, A)`` with ``A = ∂r/∂flat`` reshaped ``(r, (d+1) m)``.
    """

    def fn(flat, k):
        r = sample_residual(flat, k)
        a = jax.jacfwd(sample_residual)(flat, k)
        return r, a.reshape(r.shape[0], -1)

    return fn


def solve_structured(
    sample_residual: Callable,
    basis,
    offset,
    s0,
    options: SolverOptions,
    sample_normal: Callable | None = None,
    sample_cost: Callable | None = None,
    basis_scale=None,
):
    """Minimize ``½ Σ_k ‖r_k(F_R[k] + G[:, k] S)‖²`` over S.

    Args:
      sample_residual: ``(flat (d+1, m), k ()) -> (r,)``, pure and jittable.
      basis: G ``(d+1, K, n_free)``.
      offset: F_R ``(K, d+1, m)``.
      s0: ``(n_free, m)`` initial weights.
      options: :class:`SolverOptions`.
      sample_normal: optional ``(flat, k) -> (½‖r‖², A_kᵀ r_k ((d+1) m,),
        A_kᵀ A_k ((d+1) m, (d+1) m))``, exploiting more structure than a dense
        ``jacfwd`` (default: built from :func:`normal_from_residual`).
      sample_cost: optional ``(flat, k) -> ½‖r_k‖²`` without forming r_k (the line
        search evaluates it; default: from ``sample_residual``).
      basis_scale: optional ``(d+1,)`` c_d: then G = c_d · ``basis`` (for the
        planner c_d = t_f^{-d} and ``basis`` the constant Φ_d B_N, so that under
        ``vmap`` over final times the products with the basis stay products with a
        constant, which batch into large matrix products).

    Returns:
      ``(S (n_free, m), SolverInfo)``.
    """
    num_samples = offset.shape[0]
    ks = jnp.arange(num_samples)
    n_free, m = s0.shape
    n = n_free * m
    if sample_normal is None:
        jac_fn = normal_from_residual(sample_residual)

        def sample_normal(flat, k):
            r, a = jac_fn(flat, k)
            return 0.5 * jnp.sum(r * r), a.T @ r, a.T @ a

    scale = jnp.ones(basis.shape[0], s0.dtype) if basis_scale is None else basis_scale

    def flats(s):
        return offset + jnp.einsum("dkl,lj->kdj", basis, s) * scale[:, None]

    def residuals(s):
        return jax.vmap(sample_residual)(flats(s), ks)

    def cost_of(s):
        if sample_cost is not None:
            return jnp.sum(jax.vmap(sample_cost)(flats(s), ks))
        r = residuals(s)
        return 0.5 * jnp.sum(r * r)

    def normal_exact(s):
        f = flats(s)
        costs, g, gram = jax.vmap(sample_normal)(f, ks)
        d1, m_ = f.shape[1:]
        gram = gram.reshape(num_samples, d1, m_, d1, m_)
        gram = gram * (scale[:, None, None, None] * scale[None, None, :, None])
        g = g.reshape(f.shape) * scale[:, None]
        tmp = jnp.einsum("dkl,kdjei->kljei", basis, gram)
        hess = jnp.einsum("kljei,ekq->ljqi", tmp, basis).reshape(n, n)
        grad = jnp.einsum("dkl,kdj->lj", basis, g).reshape(n)
        return jnp.sum(costs), grad, hess

    def normal_fd(s):
        r0 = residuals(s).reshape(-1)
        x0 = s.reshape(-1)
        eps = options.fd_step * (1.0 + jnp.abs(x0))

        def column(i):
            e = jnp.zeros(n, x0.dtype).at[i].set(eps[i])
            return (residuals((x0 + e).reshape(s.shape)).reshape(-1) - r0) / eps[i]

        jac = jax.lax.map(column, jnp.arange(n)).T  # (R, n), one residual pass per column
        return 0.5 * jnp.sum(r0 * r0), jac.T @ r0, jac.T @ jac

    normal = normal_exact if options.jacobian == "exact" else normal_fd
    steps = jnp.asarray(_STEPS, s0.dtype)

    def lm_step(s, grad, hess, damping):
        """The Levenberg–Marquardt step ``δ = -(JᵀJ + λ D)⁻¹ Jᵀh`` from S with the
        normal equations (grad, hess) there, and its slope ``Jᵀh · δ``."""
        # (jnp.diag lowers through a platform-dependent cond; an explicit gather and
        # mask keep the loop body free of any cond)
        eye = jnp.eye(n, dtype=hess.dtype)
        diag = jnp.sum(hess * eye, axis=1)
        scale = diag + 1e-9 * (jnp.max(diag) + 1.0)
        lhs = hess + damping * scale[:, None] * eye
        # lhs is symmetric positive definite: Cholesky (a NaN from a numerically
        # indefinite one fails the step, which raises the damping).
        delta = -jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(lhs), grad)
        delta = delta.reshape(s.shape)
        return delta, jnp.dot(grad, delta.reshape(-1))  # slope < 0: a descent direction

    def armijo(trial, cost, alpha, slope):
        """Whether the cost ``trial`` at S + α δ is finite and decreases ``cost`` (at S)
        by Armijo's rule for the step's slope ``Jᵀh · δ``."""
        return (trial <= cost + 1e-4 * alpha * slope) & jnp.isfinite(trial)

    def finished(ok, cost, new_cost, step_norm, s, damping):
        """Whether an iteration ends the solve: an accepted step (``ok``) that lowered
        the cost by less than rtol (relative) or was shorter than xtol, or a rejected
        one at damping so large that no step descends."""
        rel_drop = (cost - new_cost) / jnp.maximum(cost, 1e-300)
        small = ok & (
            (rel_drop <= options.rtol)
            | (step_norm <= options.xtol * (jnp.linalg.norm(s) + options.xtol))
        )
        stuck = (~ok) & (damping >= 1e15)
        return small | stuck

    def iterate(c: _Carry, cost, grad, hess):
        """One damped Gauss–Newton step from ``c.s`` with the normal equations
        (cost, grad, hess) there and a backtracking line search: (new S, new cost,
        damping, accepted, done)."""
        delta, slope = lm_step(c.s, grad, hess, c.damping)
        full = cost_of(c.s + delta)
        full_ok = armijo(full, cost, 1.0, slope)

        # The full step first, then α = ½, ¼, ⅛ one after another until one passes
        # Armijo (a while_loop with one copy of the cost: a single evaluation when the
        # full step passes, as it mostly does).
        def untried(carry):
            j, ok, _ = carry
            return ~ok & (j < steps.shape[0] - 1)

        def shorter(carry):
            j, _, _ = carry
            trial = cost_of(c.s + steps[j + 1] * delta)
            return j + 1, armijo(trial, cost, steps[j + 1], slope), trial

        idx, any_ok, new_cost = jax.lax.while_loop(
            untried, shorter, (batched_like(jnp.asarray(0, jnp.int32), full), full_ok, full)
        )
        alpha = steps[idx]
        damping = jnp.where(
            any_ok, jnp.where(idx == 0, c.damping / 3.0, c.damping * 2.0), c.damping * 10.0
        )
        new_cost = jnp.where(any_ok, new_cost, cost)
        new_s = jnp.where(any_ok, c.s + alpha * delta, c.s)
        damping = jnp.clip(damping, 1e-12, 1e16)
        done = finished(any_ok, cost, new_cost, alpha * jnp.linalg.norm(delta), c.s, damping)
        return new_s, new_cost, damping, any_ok, done

    def status_after(cost, grad, done, it):
        return jnp.where(
            ~jnp.isfinite(cost) | ~jnp.all(jnp.isfinite(grad)),
            SolverStatus.NONFINITE,
            jnp.where(
                done,
                SolverStatus.CONVERGED,
                jnp.where(it >= options.max_iterations, SolverStatus.MAX_ITERATIONS, -1),
            ),
        ).astype(jnp.int32)

    def with_history(history, it, new_cost):
        history = history.at[it].set(new_cost)
        return jnp.where(jnp.arange(history.shape[0]) > it, new_cost, history)

    if options.fixed_iterations:
        return _solve_fixed(
            s0, cost_of, normal, lm_step, armijo, finished, status_after, with_history, options
        )

    def body(c: _Carry) -> _Carry:
        # The normal equations at c.s: from the carry after a rejected step (the point
        # did not move), else evaluated here: one copy of them in the program (the
        # first iteration evaluates them at s0).
        cost, grad, hess = jax.lax.cond(
            c.fresh, lambda: (c.cost, c.grad, c.hess), lambda: normal(c.s)
        )
        new_s, new_cost, damping, any_ok, done = iterate(c, cost, grad, hess)
        first = c.iteration == 0
        # A non-finite cost at s0 stops before the first iteration, at s0.
        bad_start = first & ~jnp.isfinite(cost)
        new_s = jnp.where(bad_start, c.s, new_s)
        new_cost = jnp.where(bad_start, cost, new_cost)
        it = jnp.where(bad_start, 0, c.iteration + 1)
        status = status_after(cost, grad, done, it)
        history = jnp.where(first, jnp.full_like(c.history, cost), c.history)
        return _Carry(
            new_s,
            new_cost,
            grad,
            hess,
            damping,
            it,
            status,
            with_history(history, it, new_cost),
            jnp.where(bad_start, jnp.inf, jnp.linalg.norm(grad)),
            ~any_ok,
        )

    if options.max_iterations == 0:
        cost0 = cost_of(s0)
        status0 = jnp.where(
            jnp.isfinite(cost0), SolverStatus.MAX_ITERATIONS, SolverStatus.NONFINITE
        ).astype(jnp.int32)
    else:
        # The first iteration evaluates the normal equations, and with them the cost,
        # at s0 (no separate cost evaluation of the start).
        cost0 = jnp.asarray(jnp.nan, s0.dtype)
        status0 = jnp.asarray(-1, jnp.int32)
    carry0 = _Carry(
        s0,
        cost0,
        jnp.zeros(n, s0.dtype),
        jnp.zeros((n, n), s0.dtype),
        jnp.asarray(options.initial_damping, s0.dtype),
        jnp.asarray(0, jnp.int32),
        status0,
        jnp.full((options.max_iterations + 1,), cost0),
        jnp.asarray(jnp.inf, s0.dtype),
        jnp.asarray(False),
    )
    # under vmap: every carry entry per problem from the start, the body traced once
    carry0 = batched_like(carry0, s0.reshape(-1)[0])
    out = jax.lax.while_loop(lambda c: c.status < 0, body, carry0)
    info = SolverInfo(
        out.status, out.iteration, out.cost, out.history[0], out.history, out.grad_norm
    )
    return out.s, info


class _FixedCarry(NamedTuple):
    s: jax.Array  # the current iterate
    cost: jax.Array  # with grad and hess, the normal equations at s
    grad: jax.Array
    hess: jax.Array
    damping: jax.Array
    trial: jax.Array  # s + δ, the current iteration's trial point
    delta: jax.Array
    slope: jax.Array  # Jᵀh · δ
    iteration: jax.Array
    status: jax.Array  # -1 while running
    history: jax.Array
    grad_norm: jax.Array


def _solve_fixed(
    s0, cost_of, normal, lm_step, armijo, finished, status_after, with_history, options
):
    """Exactly ``k = options.max_iterations`` iterations (real-time iterations): each
    takes the Levenberg–Marquardt step from the current S and judges one trial point
    S + δ by Armijo (a rejected step raises the damping for the next); an iterate
    that met the tolerance (or failed) is frozen by ``jnp.where``. No data-dependent
    branch, so under ``vmap`` a batch costs its iterations' work.

    The normal equations are evaluated at the trial points, not at the accepted
    iterates: iteration i's trial point is judged by the cost that comes with the
    normal equations there, which are the next iteration's when it is accepted and
    are dropped (the carried ones kept) when it is not. So k iterations cost k
    evaluations of the normal equations (the first at s0) and one of the cost (the
    last trial point), where evaluating them at the top of each iteration costs k of
    each; the iterates are the same. ``num_iterations`` counts the iterations that
    moved or tried to (up to convergence)."""
    k = options.max_iterations
    dtype = s0.dtype
    if k == 0:
        cost0 = cost_of(s0)
        status = jnp.where(
            jnp.isfinite(cost0), SolverStatus.MAX_ITERATIONS, SolverStatus.NONFINITE
        ).astype(jnp.int32)
        info = SolverInfo(
            status,
            jnp.asarray(0, jnp.int32),
            cost0,
            cost0,
            cost0[None],
            jnp.asarray(jnp.inf, dtype),
        )
        return s0, info

    def judged(c: _FixedCarry, trial_cost, trial_grad=None, trial_hess=None) -> _FixedCarry:
        """The carry after the current iteration's trial point was evaluated: accepted
        (Armijo) or not, the damping, the status and the cost history updated."""
        running = c.status < 0
        ok = armijo(trial_cost, c.cost, 1.0, c.slope)
        damping = jnp.clip(jnp.where(ok, c.damping / 3.0, c.damping * 10.0), 1e-12, 1e16)
        new_cost = jnp.where(ok, trial_cost, c.cost)
        done = finished(ok, c.cost, new_cost, jnp.linalg.norm(c.delta), c.s, damping)
        it = c.iteration + running.astype(jnp.int32)
        # the status from the normal equations at the top of the iteration (at c.s)
        status = status_after(c.cost, c.grad, done, it)
        move = running & (status != SolverStatus.NONFINITE) & ok
        grad = c.grad if trial_grad is None else jnp.where(move, trial_grad, c.grad)
        hess = c.hess if trial_hess is None else jnp.where(move, trial_hess, c.hess)
        return _FixedCarry(
            jnp.where(move, c.trial, c.s),
            jnp.where(move, trial_cost, c.cost),
            grad,
            hess,
            jnp.where(running, damping, c.damping),
            c.trial,
            c.delta,
            c.slope,
            it,
            jnp.where(running, status, c.status),
            jnp.where(running, with_history(c.history, it, new_cost), c.history),
            jnp.where(running, jnp.linalg.norm(c.grad), c.grad_norm),
        )

    def body(i, c: _FixedCarry) -> _FixedCarry:
        cost, grad, hess = normal(c.trial)  # at s0 on iteration 0
        start = c._replace(cost=cost, grad=grad, hess=hess, history=jnp.full_like(c.history, cost))
        c = jax.tree_util.tree_map(
            lambda a, b: jnp.where(i == 0, a, b), start, judged(c, cost, grad, hess)
        )
        delta, slope = lm_step(c.s, c.grad, c.hess, c.damping)
        return c._replace(trial=c.s + delta, delta=delta, slope=slope)

    n = s0.size
    carry0 = _FixedCarry(
        s0,
        jnp.asarray(jnp.nan, dtype),
        jnp.zeros(n, dtype),
        jnp.zeros((n, n), dtype),
        jnp.asarray(options.initial_damping, dtype),
        s0,
        jnp.zeros_like(s0),
        jnp.asarray(0.0, dtype),
        jnp.asarray(0, jnp.int32),
        jnp.asarray(-1, jnp.int32),
        jnp.zeros((k + 1,), dtype),
        jnp.asarray(jnp.inf, dtype),
    )
    carry0 = batched_like(carry0, s0.reshape(-1)[0])  # under vmap: the body traced once
    out = jax.lax.fori_loop(0, k, body, carry0, unroll=k <= options.unroll_limit)
    out = judged(out, cost_of(out.trial))  # the last iteration's trial point: its cost
    info = SolverInfo(
        out.status, out.iteration, out.cost, out.history[0], out.history, out.grad_norm
    )
    return out.s, info
