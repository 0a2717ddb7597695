"""From a :class:`~ovs_jax.planning.PlanningProblem` to the least-squares problem the
solver sees (paper eq. 1–2; docs/design.md §2).

Boundary conditions: the start's flat derivatives 0..b (from the vehicle's
``start_boundary``) and the goal's (``goal_boundary``) stacked as ``B K = Y``; the
particular solution ``K_R = pinv(B) Y`` and the nullspace basis ``B_N`` give every
``K = B_N S + K_R`` that meets them exactly. At the samples t_k = k t_f / N the flat
derivatives are affine in S, ``F[k] = F_R[k] + G[:, k] S`` with
``G = t_f^{-d} Φ_d B_N``. The initial S fits the Hermite interpolant of the boundary
conditions (cold; from rest to rest a straight line under a smooth timing law) or the
previous plan (warm: its derivatives when it has the same layout, its positions
when it has another number of control points; with ``compare_cold_start`` whichever
of the warm fit and the cold start costs less).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry.rotations import yaw_rotation
from . import bezier as bz
from .cost import SampleData, sample_cost, sample_normal, sample_residual
from .moving_goal import goal_pose_derivatives, rigid_motion
from .problem import PlannerConfig, PlanningProblem

__all__ = ["Discretization", "cold_start", "discretize", "goal_boundary", "smooth_ramp"]


def smooth_ramp(s):
    """Septic timing law ``35s⁴ - 84s⁵ + 70s⁶ - 20s⁷``: 0→1 with zero 1st–3rd derivatives."""
    return s**4 * (35.0 - 84.0 * s + 70.0 * s**2 - 20.0 * s**3)


class Discretization(NamedTuple):
    """The sampled least-squares problem of one solve (see the module docstring).

    Attributes:
      s_init: ``(n_free, m)`` initial nullspace weights S.
      basis: G ``(d+1, N+1, n_free)``.
      offset: F_R ``(N+1, d+1, m)``.
      k_r: ``(n_k, m)`` particular solution K_R.
      times: ``(N+1,)`` sample times [s].
      data: the :class:`~ovs_jax.planning.cost.SampleData` every sample shares.
      unit_basis: Φ_d B_N ``(d+1, N+1, n_free)``, a constant of the layout.
      basis_scale: ``(d+1,)`` t_f^{-d}: ``basis = basis_scale[:, None, None] * unit_basis``.
      sample_motion: None (a goal at rest), or ``(R (N+1, 3, 3), o (N+1, 3))``: at
        sample k a point of the moving target is at ``R_k P + o_k``
        (:func:`~ovs_jax.planning.moving_goal.rigid_motion`); :meth:`data_at` moves
        the features and the goal there.
    """

    s_init: jax.Array
    basis: jax.Array
    offset: jax.Array
    k_r: jax.Array
    times: jax.Array
    data: SampleData
    unit_basis: jax.Array
    basis_scale: jax.Array
    sample_motion: tuple | None = None

    def data_at(self, k) -> SampleData:
        """The sample data of sample k: :attr:`data`, with a moving target's features
        and goal moved to where they are at t_k (``R_k P + o_k``)."""
        if self.sample_motion is None:
            return self.data
        rotation, offset = self.sample_motion[0][k], self.sample_motion[1][k]
        data = self.data
        return data._replace(
            points_world=data.points_world @ rotation.T + offset,
            goal_position=rotation @ data.goal_position + offset,
            goal_rotation=rotation @ data.goal_rotation,
        )

    def residual(self, flat, k):
        """Sample residual ``(flat (d+1, m), k) -> (r,)`` (:func:`sample_residual`)."""
        return sample_residual(flat, self.data_at(k))

    def normal(self, flat, k, gram_dtype=None):
        """Sample normal equations ``(flat, k) -> (½‖r‖², Aᵀr, AᵀA)`` (:func:`sample_normal`;
        the image block's per-point sums in ``gram_dtype``, None: the problem's)."""
        return sample_normal(flat, self.data_at(k), gram_dtype)

    def sample_cost(self, flat, k):
        """Sample cost ``(flat, k) -> ½‖r‖²`` (:func:`sample_cost`)."""
        return sample_cost(flat, self.data_at(k))

    def flats(self, s):
        """Flat derivatives at the samples ``(N+1, d+1, m)`` for weights S."""
        return self.offset + jnp.einsum("dkl,lj->kdj", self.basis, s)

    def residual_vector(self, s):
        """The stacked residual h(ξ), ξ = S.ravel(): ``(Σ_k r,)``."""
        ks = jnp.arange(self.offset.shape[0])
        return jax.vmap(self.residual)(self.flats(s), ks).reshape(-1)

    def cost(self, s):
        """``J = ½ h(ξ)ᵀ h(ξ)`` for weights S: ``()`` (summed per sample, the residual
        vector never formed)."""
        if self.sample_motion is None:
            return jnp.sum(jax.vmap(lambda f: sample_cost(f, self.data))(self.flats(s)))
        ks = jnp.arange(self.offset.shape[0])
        return jnp.sum(jax.vmap(self.sample_cost)(self.flats(s), ks))


@functools.lru_cache(maxsize=64)
def _unit_basis(num_control_points, num_samples, order, spec) -> np.ndarray:
    """Φ_d B_N at the uniform samples, d = 0..order (a NumPy constant per layout)."""
    out = bz.sample_bases(num_control_points, num_samples, order) @ np.asarray(spec.nullspace)
    out.setflags(write=False)
    return out


def goal_boundary(problem: PlanningProblem, start_flat, order: int):
    """The vehicle's goal boundary (``goal_boundary``) of ``problem``: at rest at its
    goal, or, with a ``target_motion``, the goal carried to ``t_f`` with its
    derivatives 1..``order`` (:func:`~ovs_jax.planning.moving_goal.goal_pose_derivatives`)."""
    goal, vehicle = problem.goal, problem.vehicle
    if problem.target_motion is None:
        return vehicle.goal_boundary(goal.position, goal.yaw, start_flat)
    pose = goal_pose_derivatives(problem.target_motion, goal.position, goal.yaw, problem.t_f, order)
    return vehicle.goal_boundary(pose[0, :3], pose[0, 3], start_flat, motion=pose[1:])


def cold_start(spec, config: PlannerConfig, k_r, s_samples, y_boundary, t_f):
    """The cold-start weights S (paper eq. 2): the fit of the Hermite interpolant of the
    boundary conditions ``y_boundary (2(b+1), m)`` (normalized-time derivatives 0..b
    at s = 0, then at s = 1, as :func:`~ovs_jax.planning.bezier.boundary_values`):
    the polynomial of degree 2b + 1 that meets them all. From rest to rest (every
    derivative above the 0th zero) with b = 3 it is the straight line under the septic
    :func:`smooth_ramp`; where the vehicle moves at an end it leaves along its velocity
    there instead of bending back to a standstill."""
    b = spec.boundary_order
    hermite = bz.basis_matrix(s_samples, 2 * (b + 1), 0) @ jnp.asarray(
        bz.hermite_inverse(b), y_boundary.dtype
    )
    y_init = hermite @ y_boundary
    return bz.fit_weights(spec, k_r, s_samples, y_init, t_f, smooth_weight=config.smooth_weight)


def discretize(problem: PlanningProblem, config: PlannerConfig) -> Discretization:
    """Boundary conditions, initial guess, bases and sample data of one solve (no batch dims)."""
    spec, num_segments = config.spec, config.num_segments
    vehicle, t_f = problem.vehicle, problem.t_f
    dtype = problem.start.position.dtype
    order = vehicle.flat_order
    b = spec.boundary_order
    y0 = vehicle.start_boundary(problem.start, problem.start_derivatives)
    goal = goal_boundary(problem, y0[0], b)
    y1 = goal.flat
    y_boundary = bz.boundary_values(y0[: b + 1], y1, t_f)
    k_r = bz.particular_solution(spec, y_boundary)

    s_samples = jnp.linspace(0.0, 1.0, num_segments + 1, dtype=dtype)
    times = s_samples * t_f
    warm = problem.warm_start
    # past its end a previous plan hovers, or, meeting a moving target, coasts on
    previous_at = bz.evaluate_held if problem.target_motion is None else bz.evaluate_coasting
    if warm is not None and warm.control_points.shape[-2] != spec.num_control_points:
        # A previous plan of another layout: its derivatives of a different degree
        # cannot be matched all at once (a lower degree fits them wildly), so fit its
        # positions with the cold start's smoothing instead (paper eq. 2).
        y_prev = previous_at(warm.control_points, warm.offset + times, warm.t_f, 0)[0]
        y_prev = vehicle.align_flat(y_prev, y0[0])
        s_init = bz.fit_weights(
            spec, k_r, s_samples, y_prev, t_f, smooth_weight=config.smooth_weight
        )
    elif warm is not None:
        # Warm start: fit all derivatives 0..d of the previous plan, shifted by its
        # offset. Past the previous plan's end it hovers (zero derivatives) or coasts.
        d_init = previous_at(warm.control_points, warm.offset + times, warm.t_f, order)
        d_init = d_init.at[0].set(vehicle.align_flat(d_init[0], y0[0]))
        scale = t_f ** jnp.arange(order + 1)
        targets = d_init * scale[:, None, None]  # normalized-time derivatives
        s_init = bz.fit_derivatives(spec, k_r, targets)
    else:
        s_init = cold_start(spec, config, k_r, s_samples, y_boundary, t_f)

    nk = spec.num_control_points
    b_null = jnp.asarray(spec.nullspace, dtype)
    inv_tf = 1.0 / t_f
    phis = (
        jnp.asarray(bz.sample_bases(nk, num_segments + 1, order), dtype)
        * (inv_tf ** jnp.arange(order + 1))[:, None, None]
    )  # (d+1, K, n_k)
    basis = phis @ b_null  # (d+1, K, n_free)
    offset = jnp.einsum("dkn,nj->kdj", phis, k_r)
    basis_scale = inv_tf ** jnp.arange(order + 1, dtype=dtype)
    unit_basis = jnp.asarray(_unit_basis(nk, num_segments + 1, order, spec), dtype)

    sample_motion, goal_position, goal_rotation = None, problem.goal.position, goal.rotation
    if problem.target_motion is not None:
        # the data of sample k moves from where the target is at the start (data_at)
        sample_motion = jax.vmap(lambda t: rigid_motion(problem.target_motion, t))(times)
        goal_rotation = yaw_rotation(problem.goal.yaw)
    features = problem.features
    count = jnp.sum(features.mask)
    feature_weights = features.mask / jnp.where(count > 0, count, 1.0)
    data = SampleData(
        weights=problem.weights,
        vehicle=vehicle,
        camera=problem.camera,
        goal_position=goal_position,
        goal_rotation=goal_rotation,
        points_world=features.points,
        goal_pixels=features.pixels,
        feature_weights=feature_weights,
        time_step=t_f / num_segments,
    )
    disc = Discretization(
        s_init, basis, offset, k_r, times, data, unit_basis, basis_scale, sample_motion
    )
    if warm is not None and config.compare_cold_start:
        # Start from the better of the warm fit and the cold start (a NaN warm cost
        # picks the cold start).
        s_cold = cold_start(spec, config, k_r, s_samples, y_boundary, t_f)
        better = disc.cost(s_init) <= disc.cost(s_cold)
        disc = disc._replace(s_init=jnp.where(better, s_init, s_cold))
    return disc
