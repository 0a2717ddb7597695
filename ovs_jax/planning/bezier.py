"""Bézier curves over the flat outputs, with exact boundary conditions (paper §II-C, D).

Each of the m flat outputs is a Bézier curve of degree ``n = n_k - 1`` in
normalized time ``s = t / t_f ∈ [0, 1]``:

    y(t) = Σ_i b_{i,n}(s) k_i,   b_{i,n}(s) = C(n, i) s^i (1 - s)^{n-i},  i = 0..n.

The derivative of a degree-n curve is ``n Σ_i b_{i,n-1}(s) (k_{i+1} - k_i)`` (factor n,
not n_k), and each time derivative carries ``1/t_f``:  y^{(d)}(t) = t_f^{-d} d^d y/ds^d.

Boundary conditions (paper eq. 1) fix derivatives 0..b at s = 0 and s = 1:
``B K = Y``. We build B in *normalized* time, so B, its pseudo-inverse and its
nullspace do not depend on t_f (one set of constants serves a whole speed
sweep); the physical boundary derivatives are scaled by ``t_f^d`` into Y. The
particular solution is ``K_R = B⁺ Y`` and the nullspace basis B_N the right
singular vectors of B beyond its rank, so every ``K = B_N S + K_R`` meets the
boundary conditions exactly.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax.numpy as jnp
import numpy as np

from ..validation import as_float_array, check_int, check_positive

__all__ = [
    "BezierSpec",
    "basis_matrix",
    "basis_matrix_np",
    "bernstein",
    "boundary_values",
    "hermite_inverse",
    "checked_final_time",
    "derivative_norm_bounds",
    "control_points",
    "derivative_fit_operator",
    "evaluate",
    "evaluate_held",
    "evaluate_held_np",
    "evaluate_coasting",
    "fit_derivatives",
    "fit_weights",
    "particular_solution",
    "sample_bases",
]


@functools.lru_cache(maxsize=64)
def _difference_matrix(num_points: int, order: int) -> np.ndarray:
    """Matrix mapping n_k control points to those of the ``order``-th s-derivative
    curve (degree n - order): ``(n_k - order, n_k)``. Entry factors
    n (n-1) ... (n-order+1) times the forward differences."""
    mat = np.eye(num_points)
    for j in range(order):
        deg = num_points - 1 - j  # degree of the curve being differentiated
        rows = mat.shape[0]
        diff = np.zeros((rows - 1, rows))
        idx = np.arange(rows - 1)
        diff[idx, idx] = -1.0
        diff[idx, idx + 1] = 1.0
        mat = deg * diff @ mat
    return mat


def bernstein(s, degree: int):
    """Bernstein polynomials ``b_{i,n}(s)``, i = 0..n.  ``(T,) -> (T, n+1)``.

    Evaluated as ``C(n,i) s^i (1-s)^(n-i)`` (stable for the degrees used here, n ≲ 30),
    the powers by repeated multiplication (one fused elementwise pass; ``pow`` with
    array exponents costs several times more).
    """
    s = jnp.asarray(s)
    t = 1.0 - s
    ps, ts = [jnp.ones_like(s)], [jnp.ones_like(s)]
    for _ in range(degree):
        ps.append(ps[-1] * s)
        ts.append(ts[-1] * t)
    return jnp.stack([math.comb(degree, k) * ps[k] * ts[degree - k] for k in range(degree + 1)], -1)


def basis_matrix(s, num_control_points: int, order: int = 0):
    """Row-basis of the ``order``-th s-derivative: ``y^{(d)}_s(s) = Φ_d(s) K``.

    ``Φ_d = bernstein(s, n - d) @ D_d`` with D_d from the forward differences.
    ``(T,) -> (T, n_k)``. Divide by ``t_f^d`` for physical time derivatives.
    """
    n = num_control_points - 1
    if order > n:
        return jnp.zeros(jnp.shape(s) + (num_control_points,))
    return bernstein(s, n - order) @ jnp.asarray(_difference_matrix(num_control_points, order))


def basis_matrix_np(s, num_control_points: int, order: int = 0) -> np.ndarray:
    """NumPy float64 twin of :func:`basis_matrix`, for constants built once."""
    n = num_control_points - 1
    s = np.asarray(s, dtype=np.float64)
    if order > n:
        return np.zeros(s.shape + (num_control_points,))
    deg = n - order
    i = np.arange(deg + 1)
    binom = np.array([math.comb(deg, k) for k in i], dtype=np.float64)
    bern = binom * s[..., None] ** i * (1.0 - s[..., None]) ** (deg - i)
    return bern @ _difference_matrix(num_control_points, order)


@dataclasses.dataclass(frozen=True)
class BezierSpec:
    """Static description of the flat-output parametrization (hashable; a valid
    ``jax.jit`` static argument).

    Attributes:
      num_control_points: n_k (degree n_k - 1). Must satisfy n_k > 2(b+1).
      boundary_order: b; derivatives 0..b are fixed at both ends (quadrotor: 3).
      num_outputs: m, the number of flat outputs (quadrotor: 4 = x, y, z, yaw).
    """

    num_control_points: int = 20
    boundary_order: int = 3
    num_outputs: int = 4

    def __post_init__(self):
        nk = check_int(self.num_control_points, "num_control_points", minimum=1)
        b = check_int(self.boundary_order, "boundary_order", minimum=0)
        check_int(self.num_outputs, "num_outputs", minimum=1)
        if nk <= 2 * (b + 1):
            raise ValueError(
                f"num_control_points must be > 2(boundary_order + 1) = {2 * (b + 1)} so the "
                f"boundary conditions leave free weights, got {nk}"
            )

    @property
    def degree(self) -> int:
        """Polynomial degree n = n_k - 1."""
        return self.num_control_points - 1

    @property
    def num_free(self) -> int:
        """Nullspace dimension n_k - 2(b+1) (rows of S)."""
        return self.num_control_points - 2 * (self.boundary_order + 1)

    @property
    def boundary_matrix(self) -> np.ndarray:
        """B of paper eq. 1 in normalized time: rows d = 0..b at s = 0, then d = 0..b
        at s = 1.  ``(2(b+1), n_k)``."""
        return _boundary_constants(self.num_control_points, self.boundary_order)[0]

    @property
    def pseudo_inverse(self) -> np.ndarray:
        """B⁺ (Moore-Penrose), ``(n_k, 2(b+1))``."""
        return _boundary_constants(self.num_control_points, self.boundary_order)[1]

    @property
    def nullspace(self) -> np.ndarray:
        """B_N, orthonormal basis of null(B): right singular vectors beyond rank(B).
        ``(n_k, n_k - 2(b+1))``."""
        return _boundary_constants(self.num_control_points, self.boundary_order)[2]


@functools.lru_cache(maxsize=64)
def _boundary_constants(num_control_points: int, boundary_order: int):
    nk, b = num_control_points, boundary_order
    rows = []
    for s in (0.0, 1.0):
        for d in range(b + 1):
            rows.append(basis_matrix_np(np.array([s]), nk, d)[0])
    bmat = np.stack(rows)
    _, sing, vt = np.linalg.svd(bmat)
    rank = int(np.sum(sing > sing[0] * 1e-12))
    if rank != 2 * (b + 1):  # pragma: no cover - cannot happen for Bernstein bases
        raise RuntimeError(f"boundary matrix has rank {rank}, expected {2 * (b + 1)}")
    null = vt[rank:].T.copy()
    pinv = np.linalg.pinv(bmat)
    for a in (bmat, pinv, null):
        a.setflags(write=False)
    return bmat, pinv, null


@functools.lru_cache(maxsize=8)
def hermite_inverse(boundary_order: int) -> np.ndarray:
    """The inverse of the square boundary matrix of 2(b+1) control points,
    ``(2(b+1), 2(b+1))``: ``Φ_0(s) hermite_inverse(b) Y`` is the Hermite interpolant of
    degree 2b + 1 of the normalized boundary values Y (:func:`boundary_values`)."""
    nk = 2 * (boundary_order + 1)
    rows = [
        basis_matrix_np(np.array([s]), nk, d)[0]
        for s in (0.0, 1.0)
        for d in range(boundary_order + 1)
    ]
    out = np.linalg.inv(np.stack(rows))
    out.setflags(write=False)
    return out


def boundary_values(derivatives_start, derivatives_end, t_f):
    """Stack physical-time boundary derivatives into the normalized Y of eq. 1.

    Args:
      derivatives_start: ``(b+1, m)`` rows y(0), ẏ(0), ..., y^{(b)}(0).
      derivatives_end: ``(b+1, m)`` the same at t = t_f.
      t_f: final time [s] (scalar).

    Returns:
      ``(2(b+1), m)``: row d scaled by ``t_f^d`` (d/ds = t_f d/dt).
    """
    b1 = derivatives_start.shape[-2]
    scale = jnp.asarray(t_f)[..., None, None] ** jnp.arange(b1)[:, None]
    return jnp.concatenate([derivatives_start * scale, derivatives_end * scale], axis=-2)


def particular_solution(spec: BezierSpec, y_boundary):
    """``K_R = B⁺ Y``: ``(2(b+1), m) -> (n_k, m)``."""
    return jnp.asarray(spec.pseudo_inverse) @ y_boundary


def control_points(spec: BezierSpec, weights, k_particular):
    """``K = B_N S + K_R``: ``S (n_k - 2(b+1), m)``, ``K_R (n_k, m) -> (n_k, m)``."""
    return jnp.asarray(spec.nullspace) @ weights + k_particular


def evaluate(control_pts, times, t_f, max_order: int = 0):
    """Evaluate a Bézier curve and its time derivatives at physical times.

    Args:
      control_pts: ``(n_k, m)`` control points K.
      times: ``(T,)`` times in [0, t_f] (clipped to that range).
      t_f: final time [s].
      max_order: highest derivative returned.

    Returns:
      ``(max_order + 1, T, m)`` with entry d = ``t_f^{-d} Φ_d(t/t_f) K``.
    """
    nk = control_pts.shape[-2]
    s = jnp.clip(jnp.asarray(times) / t_f, 0.0, 1.0)
    out = [basis_matrix(s, nk, d) @ control_pts / t_f**d for d in range(max_order + 1)]
    return jnp.stack(out)


def evaluate_held(control_pts, times, t_f, max_order: int = 0):
    """:func:`evaluate` for a plan that hovers after its end: derivatives of order ≥ 1
    are zero for ``t > t_f`` (position and yaw hold their final values).

    The comparison has a relative tolerance, ``t > t_f (1 + 1e-9)``, so that a sample
    meant to be exactly at the end (``offset + t'_f`` with ``offset + t'_f = t_f`` up
    to rounding) keeps the end's derivatives: zeroing its snap would skew a fit.

    Returns ``(max_order + 1, T, m)`` like :func:`evaluate`.
    """
    out = evaluate(control_pts, times, t_f, max_order)
    past = (jnp.asarray(times) > t_f * (1.0 + 1e-9))[None, :, None] & (
        jnp.arange(max_order + 1) > 0
    )[:, None, None]
    return jnp.where(past, 0.0, out)


def evaluate_held_np(control_pts: np.ndarray, t: float, t_f: float, max_order: int = 0):
    """NumPy twin of :func:`evaluate_held` at one time ``t`` [s] (no JAX call: for a
    host thread that must not wait on the device): ``(n_k, m)`` NumPy control points
    -> ``(max_order + 1, m)``, entry d = ``t_f^{-d} Φ_d(clip(t/t_f, 0, 1)) K``, zero
    for d ≥ 1 past ``t_f (1 + 1e-9)``."""
    k = np.asarray(control_pts, np.float64)
    s = np.clip(np.asarray([t], np.float64) / t_f, 0.0, 1.0)
    past = t > t_f * (1.0 + 1e-9)
    return np.stack([
        np.zeros(k.shape[-1]) if past and d > 0
        else (basis_matrix_np(s, k.shape[-2], d) @ k)[0] / t_f**d
        for d in range(max_order + 1)
    ])  # fmt: skip


def evaluate_coasting(control_pts, times, t_f, max_order: int = 0):
    """:func:`evaluate` for a plan that ends moving (a moving goal): for ``t > t_f`` it
    coasts at its final velocity, ``y(t) = y(t_f) + ẏ(t_f) (t - t_f)``, ``ẏ(t) = ẏ(t_f)``,
    higher derivatives zero (at rest at the end it holds, as :func:`evaluate_held`).
    Returns ``(max_order + 1, T, m)`` like :func:`evaluate`."""
    times = jnp.asarray(times)
    out = evaluate_held(control_pts, times, t_f, max_order)
    end_velocity = evaluate(control_pts, jnp.reshape(t_f, (1,)), t_f, 1)[1, 0]  # (m,)
    past = times > t_f * (1.0 + 1e-9)
    coast = jnp.maximum(times - t_f, 0.0)[:, None] * end_velocity
    out = out.at[0].add(jnp.where(past[:, None], coast, 0.0))
    if max_order >= 1:
        out = out.at[1].set(jnp.where(past[:, None], end_velocity, out[1]))
    return out


def fit_weights(
    spec: BezierSpec,
    k_particular,
    s_samples,
    y_samples,
    t_f,
    *,
    smooth_weight: float = 1e-3,
    smooth_order: int = 4,
):
    """Weighted least-squares initialization of S (paper eq. 2).

    Minimizes ``Σ_j ||Φ_0(s_j) K - y_j||² + w² Σ_j ||t_f^{-d} Φ_d(s_j) K||²`` over S,
    with ``K = B_N S + K_R`` and d = ``smooth_order`` (4: snap). In the paper's
    notation ``A = [Φ_0; Φ_d/t_f^d]``, ``W = diag(1, w²)``, and
    ``S = [(A B_N)ᵀ W (A B_N)]⁻¹ (A B_N)ᵀ W (Y_init - A K_R)``.

    Args:
      spec: :class:`BezierSpec`.
      k_particular: ``(n_k, m)`` K_R.
      s_samples: ``(T,)`` normalized sample times.
      y_samples: ``(T, m)`` flat outputs to fit.
      t_f: final time [s] (sets the physical scale of the snap rows).
      smooth_weight: w, weight of the derivative rows relative to the fit rows
        (per output, in units of s^d).
      smooth_order: d.

    Returns:
      ``(n_k - 2(b+1), m)`` nullspace weights S.
    """
    nk = spec.num_control_points
    b_null = jnp.asarray(spec.nullspace)
    phi0 = basis_matrix(s_samples, nk, 0)
    phid = basis_matrix(s_samples, nk, smooth_order) * (smooth_weight / t_f**smooth_order)
    a = jnp.concatenate([phi0, phid], axis=0)
    target = jnp.concatenate([y_samples, jnp.zeros_like(y_samples)], axis=0) - a @ k_particular
    ab = a @ b_null
    # Least squares via SVD (not the normal equations, whose condition is squared).
    return jnp.linalg.lstsq(ab, target, rcond=None)[0]


def fit_derivatives(spec: BezierSpec, k_particular, targets):
    """Least-squares fit of S to sampled derivatives of a known curve (MPC warm start).

    Minimizes ``Σ_d Σ_j ‖Φ_d(s_j) K - Y_d[j]‖²`` with ``K = B_N S + K_R`` at the
    uniform samples ``s_j = j/(T-1)``, where ``Y_d`` are *normalized-time*
    derivatives (``t_f^d y^{(d)}``). Fitting all derivatives, not just positions,
    keeps the high derivatives (snap → torque) of the previous plan, which a
    position-only fit of a degree-19 curve does not. The pseudo-inverse is a
    constant per layout (:func:`derivative_fit_operator`).

    Args:
      spec: :class:`BezierSpec`.
      k_particular: ``(n_k, m)``.
      targets: ``(D+1, T, m)`` normalized-time derivatives 0..D at the uniform samples.

    Returns:
      ``(n_k - 2(b+1), m)`` S.
    """
    num_orders, num_samples, m = targets.shape
    dtype = targets.dtype
    phis = jnp.asarray(sample_bases(spec.num_control_points, num_samples, num_orders - 1), dtype)
    resid = (targets - jnp.einsum("dkn,nj->dkj", phis, k_particular)).reshape(-1, m)
    op = jnp.asarray(derivative_fit_operator(spec, num_samples, num_orders - 1), dtype)
    return op @ resid


@functools.lru_cache(maxsize=64)
def sample_bases(num_control_points: int, num_samples: int, max_order: int) -> np.ndarray:
    """Φ_d at the uniform samples ``s_k = k/(K-1)``, d = 0..max_order, as NumPy
    float64 constants: ``(max_order + 1, K, n_k)`` (built once per layout)."""
    s = np.linspace(0.0, 1.0, num_samples)
    out = np.stack([basis_matrix_np(s, num_control_points, d) for d in range(max_order + 1)])
    out.setflags(write=False)
    return out


@functools.lru_cache(maxsize=64)
def derivative_fit_operator(spec: BezierSpec, num_samples: int, max_order: int) -> np.ndarray:
    """Pseudo-inverse P of ``A B_N``, ``A = [Φ_0; ...; Φ_D]`` at the uniform samples (a
    constant): :func:`fit_derivatives` is ``S = P (Y - A K_R)``.
    ``(n_free, (D+1) K)``."""
    phis = sample_bases(spec.num_control_points, num_samples, max_order)
    a = phis.reshape(-1, spec.num_control_points) @ spec.nullspace
    out = np.linalg.pinv(a)
    out.setflags(write=False)
    return out


def checked_final_time(t_f, name: str = "t_f"):
    """Validate a final time: a scalar or a ``(B,)`` batch with B ≥ 1, finite and > 0.

    Raises:
      ValueError: an empty or zero-size ``t_f``, or a value
        that is not finite and > 0 (named ``name``)."""
    t_f = as_float_array(t_f, name)
    if t_f.size == 0:
        raise ValueError(
            f"{name} is empty (shape {tuple(t_f.shape)}): give a final time [s] > 0 "
            "or a (B,) batch of them, B >= 1"
        )
    check_positive(t_f, name)
    return t_f


def _split(points: np.ndarray, t: float):
    """de Casteljau split of control points ``(n_k, …)`` at parameter t: (left, right)."""
    levels = [points]
    while levels[-1].shape[0] > 1:
        p = levels[-1]
        levels.append((1.0 - t) * p[:-1] + t * p[1:])
    left = np.stack([lv[0] for lv in levels])
    right = np.stack([lv[-1] for lv in levels[::-1]])
    return left, right


@functools.lru_cache(maxsize=32)
def subdivision_matrix(num_control_points: int, pieces: int) -> np.ndarray:
    """``(pieces · n_k, n_k)`` D: ``D K`` stacks the control points of the curve's
    restrictions to ``[j/P, (j+1)/P]``, j = 0..P−1 (de Casteljau). Each piece lies in
    the convex hull of its points, which hugs the curve ~P² times closer than the
    whole curve's hull, so hull constraints on ``D K`` are less conservative."""
    eye = np.eye(num_control_points)
    out = []
    for j in range(pieces):
        a, b = j / pieces, (j + 1) / pieces
        left, _ = _split(eye, b)
        _, piece = _split(left, a / b) if a > 0 else (None, left)
        out.append(piece)
    d = np.concatenate(out)
    d.setflags(write=False)
    return d


def derivative_norm_bounds(control_pts, t_f, order: int, columns, pieces: int = 1):
    """``(pieces,)`` upper bounds of ``‖y^(r)(t)[columns]‖`` on each of ``pieces``
    equal parts of [0, t_f], r = ``order``.

    The r-th s-derivative of a degree-n curve is a degree-(n−r) Bézier curve with
    control points ``D_r K`` (:func:`_difference_matrix`); each part of it (de
    Casteljau, :func:`subdivision_matrix`) lies in the convex hull of its control
    points, and a norm is convex, so ``‖y^(r)(t)‖ ≤ max_i ‖(D_r K)^{(j)}_i‖ / t_f^r``
    for t in part j. ``control_pts (n_k, m)``; ``columns``: a static tuple of the
    flat outputs that enter the norm; differentiable (the norm is smoothed by 1e-18)."""
    n_k = control_pts.shape[0]
    if order >= n_k:
        return jnp.zeros((pieces,), control_pts.dtype)
    cols = np.asarray(columns, dtype=int)
    diff = _difference_matrix(n_k, order)
    split = subdivision_matrix(n_k - order, pieces) @ diff
    pts = jnp.asarray(split, control_pts.dtype) @ control_pts[:, cols]
    norms = jnp.sqrt(jnp.sum(pts * pts, axis=-1) + 1e-18).reshape(pieces, n_k - order)
    return jnp.max(norms, axis=1) / t_f**order
