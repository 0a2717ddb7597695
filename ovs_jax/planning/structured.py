"""The least-squares problem the Gauss–Newton solver iterates on
(:class:`StructuredProblem`): its cost, its structured normal equations and its
residuals, built from a per-sample residual over Bézier nullspace weights
(:func:`structured_problem`; the method is in :mod:`.solver`'s docstring)."""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

__all__ = ["StructuredProblem", "normal_from_residual", "structured_problem"]


def normal_from_residual(sample_residual: Callable) -> Callable:
    """Per-sample Gauss–Newton terms from a residual by ``jax.jacfwd``.

    Returns ``(flat, k) -> (r, A)`` with ``A = ∂r/∂flat`` reshaped ``(r, (d+1) m)``.
    """

    def fn(flat, k):
        r = sample_residual(flat, k)
        a = jax.jacfwd(sample_residual)(flat, k)
        return r, a.reshape(r.shape[0], -1)

    return fn


class StructuredProblem(NamedTuple):
    """The least-squares problem ``min_S ½ Σ_k ‖r_k(F_R[k] + G[:, k] S)‖² + c(S)``
    the solver iterates on, as its three evaluations.

    Attributes:
      cost: ``S (n_free, m) -> ()`` the cost J(S).
      normal: ``S -> (J, Jᵀh (n,), JᵀJ (n, n))`` the Gauss–Newton normal equations.
      residuals: ``S -> (K, r)`` the stacked sample residuals (forward differences).
    """

    cost: Callable
    normal: Callable
    residuals: Callable


def structured_problem(
    sample_residual: Callable,
    basis,
    offset,
    sample_normal: Callable | None = None,
    sample_cost: Callable | None = None,
    basis_scale=None,
    extra: Callable | None = None,
    jacobian: str = "exact",
    fd_step: float = 1e-6,
) -> StructuredProblem:
    """The :class:`StructuredProblem` of the sampled residual (arguments as in
    :func:`solve_structured`). ``extra``: optional ``S -> (c, ∂c/∂S (n,), Gram (n, n))``,
    a term of the cost that is not a sum over samples (the constraints on the Bézier
    control points, :mod:`ovs_jax.planning.constraints`), added to both evaluations."""
    num_samples = offset.shape[0]
    ks = jnp.arange(num_samples)
    d1, m = offset.shape[1:]
    n = basis.shape[2] * m
    if sample_normal is None:
        jac_fn = normal_from_residual(sample_residual)

        def sample_normal(flat, k):
            r, a = jac_fn(flat, k)
            return 0.5 * jnp.sum(r * r), a.T @ r, a.T @ a

    scale = jnp.ones(basis.shape[0], offset.dtype) if basis_scale is None else basis_scale

    def flats(s):
        return offset + jnp.einsum("dkl,lj->kdj", basis, s) * scale[:, None]

    def residuals(s):
        return jax.vmap(sample_residual)(flats(s), ks)

    def cost_of(s):
        if sample_cost is not None:
            value = jnp.sum(jax.vmap(sample_cost)(flats(s), ks))
        else:
            r = residuals(s)
            value = 0.5 * jnp.sum(r * r)
        return value if extra is None else value + extra(s)[0]

    def normal_exact(s):
        f = flats(s)
        costs, g, gram = jax.vmap(sample_normal)(f, ks)
        gram = gram.reshape(num_samples, d1, m, d1, m)
        gram = gram * (scale[:, None, None, None] * scale[None, None, :, None])
        g = g.reshape(f.shape) * scale[:, None]
        tmp = jnp.einsum("dkl,kdjei->kljei", basis, gram)
        hess = jnp.einsum("kljei,ekq->ljqi", tmp, basis).reshape(n, n)
        grad = jnp.einsum("dkl,kdj->lj", basis, g).reshape(n)
        return jnp.sum(costs), grad, hess

    def normal_fd(s):
        r0 = residuals(s).reshape(-1)
        x0 = s.reshape(-1)
        eps = fd_step * (1.0 + jnp.abs(x0))

        def column(i):
            e = jnp.zeros(n, x0.dtype).at[i].set(eps[i])
            return (residuals((x0 + e).reshape(s.shape)).reshape(-1) - r0) / eps[i]

        jac = jax.lax.map(column, jnp.arange(n)).T  # (R, n), one residual pass per column
        return 0.5 * jnp.sum(r0 * r0), jac.T @ r0, jac.T @ jac

    base = normal_exact if jacobian == "exact" else normal_fd
    if extra is None:
        normal = base
    else:

        def normal(s):
            c, g, h = base(s)
            ce, ge, he = extra(s)
            return c + ce, g + ge, h + he

    return StructuredProblem(cost_of, normal, residuals)
