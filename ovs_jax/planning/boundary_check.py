"""The fixed ends of a constrained problem against its constraints, before the solve:
the boundary conditions fix the start and the goal (with their derivatives up to the
boundary order), so a constraint violated there cannot be met by any plan, and the
problem is refused (:func:`check_boundary_constraints`, called by
:func:`ovs_jax.optimize_trajectory`)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from ..compilation import jit
from ..validation import is_concrete
from .augmented import constraint_sample
from .constraints import constraint_name, sample_rows
from .discretization import goal_boundary
from .moving_goal import rigid_motion

__all__ = ["boundary_row_maxima", "check_boundary_constraints"]


@jit
def boundary_row_maxima(problem):
    """``(2, n_c)`` each constraint's largest row at the start (row 0) and at the goal
    (row 1) of ``problem``: ``max g`` of its dense rows (:func:`sample_rows`) at the
    start boundary and the goal boundary padded to the flat order (−inf for a
    constraint without rows there). One compiled call (evaluated eagerly it cost
    several times the solve of a small problem such as the lane change)."""
    vehicle = problem.vehicle
    order = vehicle.flat_order
    y0 = jnp.asarray(vehicle.start_boundary(problem.start, problem.start_derivatives))
    goal = goal_boundary(problem, y0[0], vehicle.boundary_order)

    def padded(y):
        y = jnp.asarray(y)
        return jnp.concatenate([y, jnp.zeros((order + 1 - y.shape[0], y.shape[1]), y.dtype)])

    moving = problem.target_motion
    at_goal = None if moving is None else rigid_motion(moving, problem.t_f)
    ends = []
    for flat, pose in ((padded(y0), None), (padded(goal.flat), at_goal)):
        sample = constraint_sample(problem, flat, pose)
        ends.append(
            jnp.stack(
                [
                    jnp.max(sample_rows((c,), sample, dense=True), initial=-jnp.inf)
                    for c in problem.constraints
                ]
            )
        )
    return jnp.stack(ends)


def check_boundary_constraints(problem, config) -> None:
    """Refuse a constrained problem whose start or goal violates a constraint (by more
    than the tolerance): no plan can meet it, the boundary conditions fix those
    points. ``ValueError`` naming the constraint, the end and the violation. Runs on
    concrete, unbatched problems only (a batch, or a problem being traced, is checked
    by the solve's status instead); the rows come from :func:`boundary_row_maxima`."""
    leaves = jax.tree_util.tree_leaves(
        (problem.start, problem.goal, problem.start_derivatives, problem.constraints)
    )
    if not all(is_concrete(leaf) for leaf in leaves) or problem.start.position.ndim != 1:
        return
    if problem.goal.position.ndim != 1 or jnp.ndim(problem.t_f) != 0:
        return
    if not problem.constraints:
        return
    tol = config.constraint_options.tolerance
    ends = dataclasses.replace(problem, warm_start=None, multipliers=None)
    worst = np.asarray(boundary_row_maxima(ends))
    for row, end in enumerate(("start", "goal")):
        for c, g in zip(problem.constraints, worst[row], strict=True):
            if g > tol:
                raise ValueError(
                    f"{constraint_name(c)} is violated at the {end} by {float(g):.4g} "
                    f"(rows g <= 0): no plan can meet it, the {end} is fixed"
                )
