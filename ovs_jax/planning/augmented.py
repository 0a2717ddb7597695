"""The constrained solve: an augmented Lagrangian on the structured Gauss–Newton.

For rows ``g(S) ≤ 0`` (:mod:`.constraints`: sample rows ``g_k`` at the samples
t_k, k = 1..N, and hull rows on the free control points) with multipliers λ ≥ 0 and
per-row penalties μ > 0, the inner problem at fixed (λ, μ) is

    min_S  J(S) + Σ_rows ½ μ max(0, g + λ/μ)²,

a least-squares problem again: each row adds the residual ``√μ max(0, g + λ/μ)`` —
to sample k's residual (so the structured normal equations of :mod:`.solver` keep
their per-sample form; the row's Jacobian ``∂g_k/∂F[k]`` comes from the constraint's
own ``linearize`` where it has one, else from ``jax.jacfwd``)
or, for the hull rows, as a term outside the sample sum (linear in S). After each
inner solve ALTRO's per-constraint update

    λ ← max(0, λ + μ g),   μ ← min(φ μ, μ_max) where g > tolerance

runs, until every row is within the tolerance or the outer budget is spent
(:class:`~ovs_jax.planning.constraints.ConstraintOptions`); with
``SolverOptions.reverse_differentiable`` the same passes run as a bounded
``fori_loop`` of ``cond``s, which reverse mode goes through (unrolled gradients of a
constrained plan, :func:`~ovs_jax.planning.implicit.unrolled_weights`). The real-time mode
(``fixed_iterations``) makes one inner solve of exactly k iterations and one update,
branch-free: the MPC loop warm-starts (λ, μ) from the previous plan, so the updates
accumulate across re-plans. The rows at t = 0 and on the control points the start
fixes are data, not decisions: they are left out (a start that violates is refused by
:func:`ovs_jax.optimize_trajectory` before the solve).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import bezier as bz
from .constraints import (
    ConstraintOptions,
    ConstraintSample,
    has_hull_rows,
    hull_rows,
    sample_rows,
)
from .dense_check import dense_violation, dense_worst
from .moving_goal import rigid_motion
from .solver import GaussNewton, SolverInfo, SolverStatus, structured_problem

__all__ = [
    "Multipliers",
    "constraint_rows",
    "initial_multipliers",
    "linearize_rows",
    "max_row_violation",
    "shift_multipliers",
    "solve_augmented",
    "with_violations",
]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Multipliers:
    """Augmented-Lagrangian multipliers and penalties of one constrained plan.

    Attributes:
      sample: ``(K, c)`` λ of the sample rows (K = N + 1 samples, c rows each).
      sample_penalty: ``(K, c)`` μ of the sample rows.
      hull: ``(h,)`` λ of the hull rows.
      hull_penalty: ``(h,)`` μ of the hull rows.
      tightening: ``(n_c,)`` per constraint, how much its sample rows are tightened
        (``g + tightening ≤ 0`` is what the solver enforces): the excess the dense
        check found between the samples, accumulated over the outer passes (and
        over MPC re-plans), so that the constraint holds between the samples too.
    """

    sample: jax.Array
    sample_penalty: jax.Array
    hull: jax.Array
    hull_penalty: jax.Array
    tightening: jax.Array


def constraint_sample(problem, flat, pose=None) -> ConstraintSample:
    """The :class:`ConstraintSample` of one flat sample ``(d+1, m)`` of ``problem``; a
    moving target's features where its motion carries them then, ``pose = (R (3, 3),
    o (3,))`` (:func:`~ovs_jax.planning.moving_goal.rigid_motion`: ``R P + o``)."""
    vehicle = problem.vehicle
    state, controls = vehicle.flat_to_state_and_controls(flat)
    points = problem.features.points
    if pose is not None:
        points = points @ pose[0].T + pose[1]
    return ConstraintSample(
        flat, state, controls, vehicle, problem.camera, points, problem.features.mask
    )


class ConstraintRows(NamedTuple):
    """The rows of a problem's constraints as functions of the solver's variables.

    Attributes:
      sample: ``(flat (d+1, m), k) -> (c,)`` the sample rows at sample k.
      dense: ``(flats (T+1, d+1, m), times (T+1,), control_points (n_k, m)) ->
        (n_c,)`` per constraint its worst violation on the grid, or at every t for
        one with ``interval_bounds`` (:func:`dense_worst`; 0 for the constraints with
        hull rows: those imply theirs at every t).
      hull: ``S (n_free, m) -> (h,)`` the hull rows on the control points the start
        does not fix.
      linearized: ``(flat, k) -> ((start, g, jac, columns), ...)`` for each constraint with
        sample rows: where its rows start in the sample rows, the rows ``g (c_j,)``
        and their Jacobian ``jac (c_j, q)`` w.r.t. the entries ``columns (q,)`` of
        ``flat.reshape(-1)`` (None: all of them); see :func:`linearize_rows`.
      sample_sizes, hull_sizes: per constraint, its number of rows.
    """

    sample: callable
    dense: callable
    hull: callable
    linearized: callable
    sample_sizes: tuple
    hull_sizes: tuple


def linearize_rows(constraint, sample_of, flat):
    """``(g (c,), jac, columns)`` of one constraint's sample rows at ``flat``: its own
    ``linearize(sample)`` when it has one (``columns``: the static indices of the flat
    entries its rows depend on, None: all; ``jac`` ``(c, q)``, or the factors
    ``(inner (c, p), lift (p, q))`` of ``jac = inner @ lift``), else forward mode over
    every flat entry (``jax.jacfwd``, ``columns = None``). ``sample_of``: flat ->
    ConstraintSample."""
    own = getattr(constraint, "linearize", None)
    if callable(own):
        g, jac, columns = own(sample_of(flat))
        g = jnp.reshape(g, (-1,)).astype(flat.dtype)
        if isinstance(jac, tuple):  # the factors (inner (c, p), lift (p, q))
            inner, lift = jac
            jac = (jnp.reshape(inner, (g.shape[0], -1)).astype(flat.dtype), lift)
        else:
            jac = jnp.reshape(jac, (g.shape[0], -1)).astype(flat.dtype)
        return g, jac, None if columns is None else np.asarray(columns)

    def rows_of(f):
        return sample_rows((constraint,), sample_of(f))

    g = rows_of(flat)
    return g, jax.jacfwd(rows_of)(flat).reshape(g.shape[0], -1), None


def _weighted_normal(jac, r, w):
    """``(J_wᵀ r (q,), J_wᵀ J_w (q, q))`` with ``J_w = diag(w) J`` for ``jac`` J
    ``(c, q)`` or its factors ``(inner (c, p), lift (p, q))`` (then
    ``J_wᵀ J_w = liftᵀ (inner_wᵀ inner_w) lift``). The factored form as small matrix
    products (under ``vmap`` over the samples XLA ran them faster than broadcast sums
    of the same products: a paper-size re-plan with the field of view 1.69× → 1.57×
    the unconstrained one), the plain one as broadcast sums."""
    if isinstance(jac, tuple):
        inner, lift = jac
        wi = inner * w[:, None]
        return lift.T @ (wi.T @ r), lift.T @ (wi.T @ wi) @ lift
    wj = jac * w[:, None]
    return jnp.sum(wj * r[:, None], axis=0), jnp.sum(wj[:, :, None] * wj[:, None, :], axis=0)


def _placed(values, columns, n: int):
    """``values`` ``(q,)`` or ``(q, q)`` on the flat entries ``columns`` placed into
    ``(n,)`` / ``(n, n)`` zeros by one constant gather (``columns = None``: already
    full size)."""
    if columns is None:
        return values
    pos = np.full(n, len(columns))
    pos[np.asarray(columns)] = np.arange(len(columns))
    zero = jnp.zeros(1, values.dtype)
    if values.ndim == 1:
        return jnp.concatenate([values, zero])[pos]
    q = len(columns)
    index = np.where(
        (pos[:, None] < q) & (pos[None, :] < q), pos[:, None] * q + pos[None, :], q * q
    )
    return jnp.concatenate([values.reshape(-1), zero])[index]


def constraint_rows(problem, disc, spec) -> ConstraintRows:
    """:class:`ConstraintRows` of ``problem.constraints`` on its discretization (a
    moving target's features moved to each sample's and each grid time's place)."""
    constraints = problem.constraints
    fixed = spec.boundary_order + 1
    motion = problem.target_motion

    def sample_of(flat, pose=None):
        return constraint_sample(problem, flat, pose)

    def at_sample(k):
        if disc.sample_motion is None:
            return None
        return disc.sample_motion[0][k], disc.sample_motion[1][k]

    def sample(flat, k):
        return sample_rows(constraints, sample_of(flat, at_sample(k)))

    def dense(flats, times, control_points):
        if not constraints:
            return jnp.zeros((0,), flats.dtype)
        grid, of = flats, sample_of
        if motion is not None:  # the grid carries each time's motion (a pytree)
            grid = (flats, *jax.vmap(lambda t: rigid_motion(motion, t))(times))
            of = lambda g: sample_of(g[0], g[1:])  # noqa: E731
        # a constraint with hull rows is guaranteed by them at every t: the grid
        # checks the others
        zero = jnp.zeros((), flats.dtype)
        plan = (control_points, problem.t_f, problem.vehicle)
        worst = [zero if has_hull_rows(c) else dense_worst(c, of, grid, plan) for c in constraints]
        return jnp.stack(worst)

    def hull(s):
        return hull_rows(constraints, bz.control_points(spec, s, disc.k_r), fixed)

    flat0 = disc.offset[0]
    cp0 = disc.k_r

    def sizes(fn_of_one, arg):
        return tuple(int(jax.eval_shape(fn_of_one(c), arg).shape[0]) for c in constraints)

    sample_sizes = sizes(lambda c: lambda f: sample_rows((c,), sample_of(f)), flat0)
    hull_sizes = sizes(lambda c: lambda k: hull_rows((c,), k, fixed), cp0)
    starts = np.cumsum((0,) + sample_sizes)[:-1]

    def linearized(flat, k):
        return tuple(
            (int(start), *linearize_rows(c, lambda f: sample_of(f, at_sample(k)), flat))
            for c, start, size in zip(constraints, starts, sample_sizes, strict=True)
            if size
        )

    return ConstraintRows(sample, dense, hull, linearized, sample_sizes, hull_sizes)


def initial_multipliers(rows: ConstraintRows, num_samples: int, dtype, options) -> Multipliers:
    """λ = 0 and μ = μ₀ for every row."""
    c, h = sum(rows.sample_sizes), sum(rows.hull_sizes)
    mu = options.initial_penalty
    return Multipliers(
        jnp.zeros((num_samples, c), dtype),
        jnp.full((num_samples, c), mu, dtype),
        jnp.zeros((h,), dtype),
        jnp.full((h,), mu, dtype),
        jnp.zeros((len(rows.sample_sizes),), dtype),
    )


def shift_multipliers(mult: Multipliers, old_t_f, offset, new_t_f, options) -> Multipliers:
    """A previous plan's multipliers carried to a new plan that starts ``offset`` [s]
    into it: the sample rows' (λ, μ) linearly interpolated at the new samples'
    times ``offset + k t'_f / N`` on the old samples (past its end: its last), the hull
    rows' by their control points' Greville-like times ``i/(h-1)`` the same way;
    penalties never below μ₀."""
    num = mult.sample.shape[0]
    # the new samples' places on the old uniform grid, shared by every row
    place = jnp.clip((offset + jnp.linspace(0.0, 1.0, num) * new_t_f) / old_t_f, 0.0, 1.0)
    place = place * (num - 1)
    left = jnp.clip(jnp.floor(place).astype(jnp.int32), 0, num - 2)
    frac = (place - left)[:, None]

    def interp(values):
        return values[left] * (1.0 - frac) + values[left + 1] * frac

    h = mult.hull.shape[0]
    if h > 0:
        old_h = jnp.linspace(0.0, 1.0, h) * old_t_f
        new_h = offset + jnp.linspace(0.0, 1.0, h) * new_t_f
        hull = jnp.interp(new_h, old_h, mult.hull)
        hull_pen = jnp.interp(new_h, old_h, mult.hull_penalty)
    else:
        hull, hull_pen = mult.hull, mult.hull_penalty
    mu0 = options.initial_penalty
    return Multipliers(
        interp(mult.sample),
        jnp.maximum(interp(mult.sample_penalty), mu0),
        hull,
        jnp.maximum(hull_pen, mu0),
        mult.tightening,
    )


def _al_rows(g, lam, mu, active_mask=None):
    """``(√μ max(0, g + λ/μ), √μ · 1[g + λ/μ > 0])`` of rows g."""
    shifted = g + lam / mu
    on = shifted > 0
    if active_mask is not None:
        on = on & active_mask
    root = jnp.sqrt(mu)
    return jnp.where(on, root * shifted, 0.0), jnp.where(on, root, 0.0)


def augmented_problem(disc, rows: ConstraintRows, mult: Multipliers, config, backoff):
    """The :class:`~ovs_jax.planning.solver.StructuredProblem` of the inner solve at
    fixed multipliers (see the module docstring)."""
    gram_dtype = config.gram_dtype
    has_sample_rows = sum(rows.sample_sizes) > 0
    row_backoff = backoff + per_row(rows.sample_sizes, mult.tightening)

    def al_sample(flat, k):
        g = rows.sample(flat, k) + row_backoff
        r, w = _al_rows(g, mult.sample[k], mult.sample_penalty[k], jnp.full(g.shape, k > 0))
        return g, r, w

    def sample_normal(flat, k):
        cost, grad, hess = disc.normal(flat, k, gram_dtype=gram_dtype)
        n = flat.size
        # per constraint: its rows' AL residuals and their Jacobian on the flat
        # entries the rows depend on, placed into the (n,) and (n, n) terms
        for start, g, jac, columns in rows.linearized(flat, k):
            part = slice(start, start + g.shape[0])
            r, w = _al_rows(
                g + row_backoff[part],
                mult.sample[k, part],
                mult.sample_penalty[k, part],
                jnp.full(g.shape, k > 0),
            )
            row_grad, row_gram = _weighted_normal(jac, r, w)
            cost = cost + 0.5 * jnp.sum(r * r)
            grad = grad + _placed(row_grad, columns, n)
            hess = hess + _placed(row_gram, columns, n)
        return cost, grad, hess

    def sample_cost(flat, k):
        cost = disc.sample_cost(flat, k)
        if has_sample_rows:
            _, r, _ = al_sample(flat, k)
            cost = cost + 0.5 * jnp.sum(r * r)
        return cost

    def sample_residual(flat, k):
        base = disc.residual(flat, k)
        if not has_sample_rows:
            return base
        return jnp.concatenate([base, al_sample(flat, k)[1]])

    extra = None
    if sum(rows.hull_sizes) > 0:

        def extra(s):
            g = rows.hull(s) + backoff
            r, w = _al_rows(g, mult.hull, mult.hull_penalty)
            jac = jax.jacfwd(rows.hull)(s).reshape(g.shape[0], -1) * w[:, None]
            return 0.5 * jnp.sum(r * r), jac.T @ r, jac.T @ jac

    return structured_problem(
        sample_residual,
        disc.unit_basis,
        disc.offset,
        sample_normal,
        sample_cost,
        disc.basis_scale,
        extra,
        config.options.jacobian,
        config.options.fd_step,
    )


def per_row(sizes: tuple, values):
    """Per-constraint ``values (n_c,)`` repeated over each constraint's rows: ``(c,)``."""
    if not sizes:
        return jnp.zeros((0,), values.dtype)
    return jnp.concatenate([jnp.full((n,), values[i]) for i, n in enumerate(sizes)])


def per_constraint_max(sizes: tuple, g):
    """``(n_c,)`` the largest of each constraint's rows in ``g (..., c)`` (−inf for a
    constraint without rows)."""
    out, i = [], 0
    for n in sizes:
        out.append(jnp.max(g[..., i : i + n], initial=-jnp.inf))
        i += n
    return jnp.stack(out) if out else jnp.zeros((0,), g.dtype)


def row_values(disc, rows: ConstraintRows, s, backoff=0.0, sample_backoff=0.0):
    """``(g_sample (K, c), g_hull (h,))`` at S plus ``backoff`` (and on the sample rows
    ``sample_backoff``, a scalar or ``(c,)``; the rows at t = 0 set to −inf: exempt)."""
    flats = disc.flats(s)
    g_s = jax.vmap(rows.sample)(flats, jnp.arange(flats.shape[0])) + backoff + sample_backoff
    g_s = g_s.at[0].set(-jnp.inf)
    g_h = rows.hull(s) + backoff
    return g_s, g_h


def update_multipliers(mult: Multipliers, g_s, g_h, options: ConstraintOptions) -> Multipliers:
    """ALTRO's per-constraint update (module docstring); exempt rows (g = −inf) keep
    λ = 0 and their μ."""

    def one(lam, mu, g):
        g = jnp.where(jnp.isfinite(g), g, jnp.finfo(g.dtype).min)
        new_lam = jnp.maximum(0.0, lam + mu * g)
        new_mu = jnp.where(
            g > options.tolerance, jnp.minimum(mu * options.penalty_growth, options.max_penalty), mu
        )
        return new_lam, new_mu

    ls, ms = one(mult.sample, mult.sample_penalty, g_s)
    lh, mh = one(mult.hull, mult.hull_penalty, g_h)
    return Multipliers(ls, ms, lh, mh, mult.tightening)


def _penalty_cost(g_s, g_h, mult: Multipliers):
    """``()`` the penalty terms ``Σ_rows ½ μ max(0, g + λ/μ)²`` of the inner problem at
    the rows ``g_s (K, c)``, ``g_h (h,)`` of :func:`row_values` (backoff and
    tightening included; exempt rows −inf) and the multipliers ``mult``."""
    r_s, _ = _al_rows(g_s, mult.sample, mult.sample_penalty)
    r_h, _ = _al_rows(g_h, mult.hull, mult.hull_penalty)
    return 0.5 * (jnp.sum(r_s * r_s) + jnp.sum(r_h * r_h))


def max_row_violation(g_s, g_h):
    """``()`` the largest ``max(0, g)`` over the rows ``g_s (K, c)`` and ``g_h (h,)``
    (0 without rows)."""
    parts = [jnp.max(jnp.maximum(g, 0.0), initial=0.0) for g in (g_s, g_h) if g.size]
    return jnp.max(jnp.stack(parts)) if parts else jnp.zeros(())


def with_violations(info: SolverInfo, dense, rows: ConstraintRows, s) -> SolverInfo:
    """``info`` with the violations a plan reports: per constraint the worst of its
    dense check ``dense (n_c,)`` (:func:`~.dense_check.dense_violation`) and of its
    hull rows at S (without the backoff: 0 exactly where they hold), and their
    largest."""
    per = jnp.maximum(dense, jnp.maximum(per_constraint_max(rows.hull_sizes, rows.hull(s)), 0.0))
    return dataclasses.replace(
        info, max_violation=jnp.max(per, initial=0.0), constraint_violation=per
    )


class _Outer(NamedTuple):
    s: jax.Array
    mult: Multipliers
    outer: jax.Array
    iterations: jax.Array
    status: jax.Array  # the last inner status
    violation: jax.Array
    info: SolverInfo


def solve_augmented(disc, rows: ConstraintRows, config, mult0: Multipliers, problem):
    """``(S, SolverInfo, Multipliers)``: the augmented-Lagrangian solve from
    ``disc.s_init`` and multipliers ``mult0`` (module docstring). ``info.cost`` is the
    plan's cost J(S) without the penalty terms; ``info.num_iterations`` counts the
    inner iterations of every outer pass; the status is the last inner solve's (the
    caller turns a violated plan INFEASIBLE); ``info.constraint_violation`` and
    ``info.max_violation`` are the returned plan's, from its pass's dense check."""
    copts = config.constraint_options
    options = config.options
    backoff = copts.backoff

    def inner(s, mult):
        gn = GaussNewton(augmented_problem(disc, rows, mult, config, backoff), options)
        return gn.run(s)

    def outer_pass(s, mult):
        s_new, info = inner(s, mult)
        tight = per_row(rows.sample_sizes, mult.tightening)
        g_s, g_h = row_values(disc, rows, s_new, backoff, tight)
        mult_new = update_multipliers(mult, g_s, g_h, copts)
        # the dense check: between the samples a row may exceed what the samples show;
        # tighten that constraint's sample rows by the excess for the next pass
        k_new = bz.control_points(config.spec, s_new, disc.k_r)
        per = dense_violation(problem, config, rows, k_new)
        g_plain = g_s - tight - backoff
        at_samples = per_constraint_max(rows.sample_sizes, g_plain)
        # only what lies between the samples, once the samples hold (their own
        # violation is the multipliers' to remove)
        gap = jnp.maximum(per - jnp.maximum(at_samples, 0.0), 0.0)
        between = (gap > copts.tolerance) & (at_samples <= copts.tolerance)
        mult_new = dataclasses.replace(
            mult_new, tightening=mult.tightening + jnp.where(between, gap, 0.0)
        )
        viol = jnp.maximum(max_row_violation(g_plain, g_h - backoff), jnp.max(per, initial=0.0))
        info = with_violations(info, per, rows, s_new)
        return s_new, info, mult_new, viol, _penalty_cost(g_s, g_h, mult)

    if options.fixed_iterations:
        # J(S) = the inner solve's cost at S less its penalty terms there (the rows
        # are at hand: no second evaluation of the cost)
        s, info, mult, _, penalty = outer_pass(disc.s_init, mult0)
        return s, dataclasses.replace(info, cost=info.cost - penalty), mult

    s1, info1, mult1, viol1, _ = outer_pass(disc.s_init, mult0)
    state0 = _Outer(
        s1, mult1, jnp.asarray(1, jnp.int32), info1.num_iterations, info1.status, viol1, info1
    )

    def cond(c: _Outer):
        return (
            (c.outer < copts.outer_iterations)
            & (c.violation > copts.tolerance)
            & (c.status != SolverStatus.NONFINITE)
        )

    def body(c: _Outer) -> _Outer:
        s, info, mult, viol, _ = outer_pass(c.s, c.mult)
        return _Outer(
            s, mult, c.outer + 1, c.iterations + info.num_iterations, info.status, viol, info
        )

    if options.reverse_differentiable:  # the while_loop's passes, bounded
        out = jax.lax.fori_loop(
            1, copts.outer_iterations, lambda i, c: jax.lax.cond(cond(c), body, lambda c: c, c),
            state0,
        )  # fmt: skip
    else:
        out = jax.lax.while_loop(cond, body, state0)
    info = dataclasses.replace(
        out.info,
        cost=disc.cost(out.s),
        num_iterations=out.iterations,
        initial_cost=disc.cost(disc.s_init),
    )
    return out.s, info, out.mult
