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
from .structured import StructuredProblem, normal_from_residual, structured_problem

__all__ = [
    "GaussNewton",
    "SolverInfo",
    "SolverOptions",
    "SolverState",
    "SolverStatus",
    "StructuredProblem",
    "normal_from_residual",
    "solve_structured",
    "structured_problem",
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
    INFEASIBLE is set on a constrained plan (:mod:`ovs_jax.planning.constraints`)
    whose worst violation on the dense grid or its control points exceeds
    ``ConstraintOptions.tolerance`` after the solver's budget
    (``SolverInfo.constraint_violation`` says which constraint).
    """

    CONVERGED = 0
    MAX_ITERATIONS = 1
    NONFINITE = 2
    FEATURES_BEHIND_CAMERA = 3
    CONTROL_LIMITS = 4
    INFEASIBLE = 5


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
      reverse_differentiable: in the convergence mode, run the iterations as a
        ``fori_loop`` of ``max_iterations`` passes, each a ``cond`` that steps while
        the solve runs, and the line search as a chain of ``cond``s (the same
        iterations and steps as the ``while_loop``s, which reverse mode cannot go
        through), so that ``jax.grad`` differentiates the iterations that ran
        (``PlannerConfig.gradient = "unrolled"``). Under ``vmap`` every pass and
        every step length is evaluated.
    """

    max_iterations: int = 50
    rtol: float = 1e-7
    xtol: float = 1e-9
    initial_damping: float = 1e-3
    jacobian: str = "exact"
    fd_step: float = 1e-6
    fixed_iterations: bool = False
    unroll_limit: int = 1
    reverse_differentiable: bool = False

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
      max_violation: ``()`` the worst violation of the plan's constraints found (on a
        dense grid, or its bound between the grid's samples for a constraint with
        ``interval_bounds``, and on the control points; 0 without constraints).
      constraint_violation: ``(n_c,)`` the worst violation of each constraint, in the
        order they were given (``(0,)`` without constraints).
    """

    status: jax.Array
    num_iterations: jax.Array
    cost: jax.Array
    initial_cost: jax.Array
    cost_history: jax.Array
    gradient_norm: jax.Array
    max_violation: jax.Array | None = None
    constraint_violation: jax.Array | None = None

    @property
    def converged(self):
        """``status == CONVERGED``."""
        return self.status == SolverStatus.CONVERGED


class SolverState(NamedTuple):
    """The one typed state of :class:`GaussNewton` (both modes).

    Attributes:
      s: ``(n_free, m)`` the current iterate.
      cost, grad ``(n,)``, hess ``(n, n)``: the normal equations at ``s`` when
        ``fresh`` (convergence mode) / always (real-time mode, after the first pass).
      damping: ``()`` λ of Levenberg–Marquardt.
      iteration: ``()`` iterations taken.
      status: ``()`` a :class:`SolverStatus`, -1 while running.
      history: ``(max_iterations + 1,)`` cost after each iteration.
      grad_norm: ``()`` ‖Jᵀh‖ at the last evaluated normal equations.
      fresh: ``()`` bool, the convergence mode's "cost, grad, hess are at s" flag.
      trial, delta ``(n_free, m)``, slope ``()``: the real-time mode's pending trial
        point ``s + δ`` and the step's slope ``Jᵀh·δ`` (None in convergence mode).
      started: ``()`` bool, the real-time mode's "normal equations at s0 evaluated"
        (None in convergence mode).
    """

    s: jax.Array
    cost: jax.Array
    grad: jax.Array
    hess: jax.Array
    damping: jax.Array
    iteration: jax.Array
    status: jax.Array
    history: jax.Array
    grad_norm: jax.Array
    fresh: jax.Array
    trial: jax.Array | None = None
    delta: jax.Array | None = None
    slope: jax.Array | None = None
    started: jax.Array | None = None


_STEPS = (1.0, 0.5, 0.25, 0.125)


@dataclasses.dataclass(frozen=True)
class GaussNewton:
    """The damped Gauss–Newton iteration as ``init`` / ``step`` / ``terminate`` over one
    :class:`SolverState` (see the module docstring for the method).

    Convergence mode: ``while not terminate(state): state = step(state)``, then
    :meth:`result`. Real-time mode (``options.fixed_iterations``): exactly
    ``max_iterations`` steps, then :meth:`result` (which judges the last trial point).
    :meth:`run` does either.

    Attributes:
      problem: the :class:`StructuredProblem`.
      options: :class:`SolverOptions`.
    """

    problem: StructuredProblem
    options: SolverOptions

    # -- the pieces of an iteration ------------------------------------------------
    def lm_step(self, s, grad, hess, damping):
        """The Levenberg–Marquardt step ``δ = -(JᵀJ + λ D)⁻¹ Jᵀh`` from S with the
        normal equations (grad, hess) there, and its slope ``Jᵀh · δ``."""
        n = grad.shape[0]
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

    @staticmethod
    def armijo(trial, cost, alpha, slope):
        """Whether the cost ``trial`` at S + α δ is finite and decreases ``cost`` (at S)
        by Armijo's rule for the step's slope ``Jᵀh · δ``."""
        return (trial <= cost + 1e-4 * alpha * slope) & jnp.isfinite(trial)

    def finished(self, ok, cost, new_cost, step_norm, s, damping):
        """Whether an iteration ends the solve: an accepted step (``ok``) that lowered
        the cost by less than rtol (relative) or was shorter than xtol, or a rejected
        one at damping so large that no step descends."""
        options = self.options
        rel_drop = (cost - new_cost) / jnp.maximum(cost, 1e-300)
        small = ok & (
            (rel_drop <= options.rtol)
            | (step_norm <= options.xtol * (jnp.linalg.norm(s) + options.xtol))
        )
        stuck = (~ok) & (damping >= 1e15)
        return small | stuck

    def status_after(self, cost, grad, done, it):
        """The status after an iteration: NONFINITE, CONVERGED, MAX_ITERATIONS or -1."""
        return jnp.where(
            ~jnp.isfinite(cost) | ~jnp.all(jnp.isfinite(grad)),
            SolverStatus.NONFINITE,
            jnp.where(
                done,
                SolverStatus.CONVERGED,
                jnp.where(it >= self.options.max_iterations, SolverStatus.MAX_ITERATIONS, -1),
            ),
        ).astype(jnp.int32)

    @staticmethod
    def with_history(history, it, new_cost):
        """The cost history with entry ``it`` (and every later one) set to ``new_cost``."""
        history = history.at[it].set(new_cost)
        return jnp.where(jnp.arange(history.shape[0]) > it, new_cost, history)

    def line_search(self, s, damping, cost, grad, hess):
        """One damped Gauss–Newton step from ``s`` with the normal equations (cost,
        grad, hess) there and a backtracking line search: (new S, new cost, damping,
        accepted, done)."""
        steps = jnp.asarray(_STEPS, s.dtype)
        cost_of = self.problem.cost
        delta, slope = self.lm_step(s, grad, hess, damping)
        full = cost_of(s + delta)
        full_ok = self.armijo(full, cost, 1.0, slope)

        # The full step first, then α = ½, ¼, ⅛ one after another until one passes
        # Armijo (a while_loop with one copy of the cost: a single evaluation when the
        # full step passes, as it mostly does).
        def untried(carry):
            j, ok, _ = carry
            return ~ok & (j < steps.shape[0] - 1)

        def shorter(carry):
            j, _, _ = carry
            trial = cost_of(s + steps[j + 1] * delta)
            return j + 1, self.armijo(trial, cost, steps[j + 1], slope), trial

        carry = (batched_like(jnp.asarray(0, jnp.int32), full), full_ok, full)
        if self.options.reverse_differentiable:  # the same tries, as conds
            for _ in range(steps.shape[0] - 1):
                carry = jax.lax.cond(untried(carry), shorter, lambda c: c, carry)
            idx, any_ok, new_cost = carry
        else:
            idx, any_ok, new_cost = jax.lax.while_loop(untried, shorter, carry)
        alpha = steps[idx]
        new_damping = jnp.where(
            any_ok, jnp.where(idx == 0, damping / 3.0, damping * 2.0), damping * 10.0
        )
        new_cost = jnp.where(any_ok, new_cost, cost)
        new_s = jnp.where(any_ok, s + alpha * delta, s)
        new_damping = jnp.clip(new_damping, 1e-12, 1e16)
        done = self.finished(any_ok, cost, new_cost, alpha * jnp.linalg.norm(delta), s, new_damping)
        return new_s, new_cost, new_damping, any_ok, done

    # -- init / step / terminate ---------------------------------------------------
    def init(self, s0) -> SolverState:
        """The state before the first iteration at ``s0`` ``(n_free, m)`` (under
        ``vmap`` every entry per problem from the start, so the step is traced once)."""
        options = self.options
        dtype = s0.dtype
        n = s0.size
        k = options.max_iterations
        if k == 0:
            cost0 = self.problem.cost(s0)
            status0 = jnp.where(
                jnp.isfinite(cost0), SolverStatus.MAX_ITERATIONS, SolverStatus.NONFINITE
            ).astype(jnp.int32)
        else:
            # The first iteration evaluates the normal equations, and with them the
            # cost, at s0 (no separate cost evaluation of the start).
            cost0 = jnp.asarray(jnp.nan, dtype)
            status0 = jnp.asarray(-1, jnp.int32)
        grad0, hess0 = jnp.zeros(n, dtype), jnp.zeros((n, n), dtype)
        history = (
            jnp.zeros((k + 1,), dtype)
            if options.fixed_iterations and k > 0
            else jnp.full((k + 1,), cost0)
        )
        state = SolverState(
            s0,
            cost0,
            grad0,
            hess0,
            jnp.asarray(options.initial_damping, dtype),
            jnp.asarray(0, jnp.int32),
            status0,
            history,
            jnp.asarray(jnp.inf, dtype),
            jnp.asarray(False),
        )
        if options.fixed_iterations:
            state = state._replace(
                trial=s0,
                delta=jnp.zeros_like(s0),
                slope=jnp.asarray(0.0, dtype),
                started=jnp.asarray(False),
            )
            if k == 0:
                return state
        return batched_like(state, s0.reshape(-1)[0])

    @staticmethod
    def running(state: SolverState):
        """``()`` bool: the solve goes on (no status yet)."""
        return state.status < 0

    def terminate(self, state: SolverState):
        """``()`` bool: the solve has ended (its status is set)."""
        return ~self.running(state)

    def step(self, state: SolverState) -> SolverState:
        """One iteration (real-time mode: one pass of the fixed loop)."""
        if self.options.fixed_iterations:
            return self._fixed_step(state)
        c = state
        # The normal equations at c.s: from the state after a rejected step (the point
        # did not move), else evaluated here: one copy of them in the program (the
        # first iteration evaluates them at s0).
        cost, grad, hess = jax.lax.cond(
            c.fresh, lambda: (c.cost, c.grad, c.hess), lambda: self.problem.normal(c.s)
        )
        new_s, new_cost, damping, any_ok, done = self.line_search(c.s, c.damping, cost, grad, hess)
        first = c.iteration == 0
        # A non-finite cost at s0 stops before the first iteration, at s0.
        bad_start = first & ~jnp.isfinite(cost)
        new_s = jnp.where(bad_start, c.s, new_s)
        new_cost = jnp.where(bad_start, cost, new_cost)
        it = jnp.where(bad_start, 0, c.iteration + 1)
        status = self.status_after(cost, grad, done, it)
        history = jnp.where(first, jnp.full_like(c.history, cost), c.history)
        return c._replace(
            s=new_s,
            cost=new_cost,
            grad=grad,
            hess=hess,
            damping=damping,
            iteration=it,
            status=status,
            history=self.with_history(history, it, new_cost),
            grad_norm=jnp.where(bad_start, jnp.inf, jnp.linalg.norm(grad)),
            fresh=~any_ok,
        )

    def _judged(self, c: SolverState, trial_cost, trial_grad=None, trial_hess=None):
        """Real-time mode: the state after the pending trial point was evaluated:
        accepted (Armijo) or not, the damping, the status and the cost history."""
        running = c.status < 0
        ok = self.armijo(trial_cost, c.cost, 1.0, c.slope)
        damping = jnp.clip(jnp.where(ok, c.damping / 3.0, c.damping * 10.0), 1e-12, 1e16)
        new_cost = jnp.where(ok, trial_cost, c.cost)
        done = self.finished(ok, c.cost, new_cost, jnp.linalg.norm(c.delta), c.s, damping)
        it = c.iteration + running.astype(jnp.int32)
        # the status from the normal equations at the top of the iteration (at c.s)
        status = self.status_after(c.cost, c.grad, done, it)
        move = running & (status != SolverStatus.NONFINITE) & ok
        grad = c.grad if trial_grad is None else jnp.where(move, trial_grad, c.grad)
        hess = c.hess if trial_hess is None else jnp.where(move, trial_hess, c.hess)
        return c._replace(
            s=jnp.where(move, c.trial, c.s),
            cost=jnp.where(move, trial_cost, c.cost),
            grad=grad,
            hess=hess,
            damping=jnp.where(running, damping, c.damping),
            iteration=it,
            status=jnp.where(running, status, c.status),
            history=jnp.where(running, self.with_history(c.history, it, new_cost), c.history),
            grad_norm=jnp.where(running, jnp.linalg.norm(c.grad), c.grad_norm),
        )

    def _fixed_step(self, c: SolverState) -> SolverState:
        """Real-time mode: evaluate the normal equations at the pending trial point
        (at s0 on the first pass), judge it, and set the next trial point. The
        normal equations are evaluated at the trial points, not at the accepted
        iterates: accepted, they are the next iteration's; rejected, the carried ones
        stay. So k iterations cost k evaluations of them and one of the cost (the
        last trial point, in :meth:`result`)."""
        cost, grad, hess = self.problem.normal(c.trial)  # at s0 on the first pass
        start = c._replace(cost=cost, grad=grad, hess=hess, history=jnp.full_like(c.history, cost))
        c = jax.tree_util.tree_map(
            lambda a, b: jnp.where(c.started, b, a), start, self._judged(c, cost, grad, hess)
        )
        delta, slope = self.lm_step(c.s, c.grad, c.hess, c.damping)
        return c._replace(
            trial=c.s + delta, delta=delta, slope=slope, started=jnp.ones_like(c.started)
        )

    def result(self, state: SolverState):
        """``(S, SolverInfo)`` of a finished run (real-time mode: after judging the
        last trial point by its cost)."""
        if self.options.fixed_iterations and self.options.max_iterations > 0:
            state = self._judged(state, self.problem.cost(state.trial))
        info = SolverInfo(
            state.status,
            state.iteration,
            state.cost,
            state.history[0],
            state.history,
            state.grad_norm,
            jnp.zeros((), state.cost.dtype),
            jnp.zeros((0,), state.cost.dtype),
        )
        return state.s, info

    def run(self, s0):
        """``(S, SolverInfo)`` from ``s0``: the convergence mode's ``while_loop`` or the
        real-time mode's exactly-k ``fori_loop``."""
        options = self.options
        state = self.init(s0)
        k = options.max_iterations
        if options.fixed_iterations:
            if k > 0:
                state = jax.lax.fori_loop(
                    0, k, lambda i, c: self.step(c), state, unroll=k <= options.unroll_limit
                )
            return self.result(state)
        if options.reverse_differentiable:  # the while_loop's iterations, bounded
            state = jax.lax.fori_loop(
                0, k, lambda i, c: jax.lax.cond(self.running(c), self.step, lambda c: c, c), state
            )
        else:
            state = jax.lax.while_loop(self.running, self.step, state)
        return self.result(state)


def solve_structured(
    sample_residual: Callable,
    basis,
    offset,
    s0,
    options: SolverOptions,
    sample_normal: Callable | None = None,
    sample_cost: Callable | None = None,
    basis_scale=None,
    extra: Callable | None = None,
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
      extra: optional ``S -> (c, ∂c/∂S, Gram)``, a cost term outside the sample sum
        (see :func:`structured_problem`).

    Returns:
      ``(S (n_free, m), SolverInfo)``.
    """
    problem = structured_problem(
        sample_residual,
        basis,
        offset,
        sample_normal,
        sample_cost,
        basis_scale,
        extra,
        options.jacobian,
        options.fd_step,
    )
    return GaussNewton(problem, options).run(s0)
