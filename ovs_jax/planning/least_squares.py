"""The planning problem as a plain nonlinear least-squares problem, for any solver.

The decision variable is ``y = vec(S)``, the Bézier nullspace weights (paper eq. 1:
``K = B_N S + K_R`` meets every boundary condition for any S). :func:`residual` and
:func:`cost` are pure functions in optimistix's ``fn(y, args)`` convention with
``args`` the :class:`~ovs_jax.planning.discretization.Discretization` of one
problem, so that a user can hand the problem to any least-squares solver
(``optimistix.least_squares(residual, optimistix.LevenbergMarquardt(...), y0,
args)``, ``scipy.optimize.least_squares``) and compare it with this project's
structured Gauss–Newton solver on the same residual and from the same start.
``benchmarks/solver_latency.py`` does exactly that.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from .discretization import Discretization, discretize
from .optimize import plan_arguments, prepare

__all__ = ["LeastSquaresProblem", "cost", "least_squares_problem", "residual"]


def residual(y, args: Discretization):
    """``h(y)``: the stacked residual of every sample (control effort, state error and
    image rows, times sqrt(t_f/N)), ``J = ½‖h‖²``.

    Args:
      y: ``(n_free · m,)`` decision vector vec(S).
      args: the problem's :class:`~ovs_jax.planning.discretization.Discretization`.

    Returns:
      ``(Σ_k r_k,)`` = ``(N+1)(n_rows + 2M)``.
    """
    return args.residual_vector(jnp.reshape(y, args.s_init.shape))


def cost(y, args: Discretization):
    """``J(y) = ½‖h(y)‖²`` (:func:`residual`), summed per sample: ``()``."""
    return args.cost(jnp.reshape(y, args.s_init.shape))


class LeastSquaresProblem(NamedTuple):
    """What :func:`least_squares_problem` returns.

    Attributes:
      y0: ``(n_free · m,)`` the initial decision vector (cold start, paper eq. 2, or
        the fit of the warm start).
      args: the :class:`~ovs_jax.planning.discretization.Discretization` to pass as
        ``args`` to :func:`residual` and :func:`cost`.
    """

    y0: jnp.ndarray
    args: Discretization


def least_squares_problem(*args, **kwargs) -> LeastSquaresProblem:
    """The least-squares problem of one :func:`ovs_jax.optimize_trajectory` call (same
    arguments, same checks; no batch dims): its initial decision vector and the
    ``args`` of :func:`residual` / :func:`cost`.

    The structured solver minimizes the same ``½‖residual(y, args)‖²`` from the
    same ``y0`` (``optimize_trajectory(...).info.initial_cost == cost(y0, args)``).
    """
    problem, config, axes = prepare(*plan_arguments(*args, **kwargs))
    if any(a is not None for a in axes):
        raise ValueError("least_squares_problem takes one problem, not a batch")
    disc = discretize(problem, config)
    return LeastSquaresProblem(jnp.reshape(disc.s_init, -1), disc)
