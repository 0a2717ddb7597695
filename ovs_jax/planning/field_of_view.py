"""The field-of-view constraint: features inside the image and in front of the camera
along the whole plan, with its Jacobian by hand.

:class:`FieldOfView` has the rows of :mod:`.constraints`' protocol and its own
``linearize``. Its rows are order statistics of the features' slacks (the few
smallest, or the k-th largest), so a sample has a handful of rows whatever the number
of features, and their Jacobian is the attaining features' in the camera frame,
lifted to the flat sample's pose entries. Both selections are free of sorts (a sort
of M values per sample is what dominated such a row's cost on CPU): r masked mins
(:func:`smallest`), and an exact bisection on the floats' order-preserving integer
keys (:func:`kth_largest`).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry.camera import DEFAULT_NEAR
from ..validation import register_checked_dataclass
from .constraints import ConstraintSample, HashableConstraint, nonnegative_parameter
from .cost import camera_frame_points

__all__ = ["FieldOfView", "kth_largest", "smallest"]

_MASKED_SLACK = 1e3  # [px] a padded slot's slack: never binding, never counted


def _order_keys(x):
    """Integer keys with the order of the floats ``x`` (IEEE bits, negatives flipped)."""
    int_dtype = {8: jnp.int64, 4: jnp.int32, 2: jnp.int16}[x.dtype.itemsize]
    bits = jax.lax.bitcast_convert_type(x, int_dtype)
    low = jnp.asarray(np.iinfo(int_dtype).max, int_dtype)
    return jnp.where(bits < 0, bits ^ low, bits)


def kth_largest(values, k: int):
    """``(value (), index ())``: the k-th largest of ``values (M,)`` (1 ≤ k ≤ M, static)
    and the index of one entry that holds it, exactly.

    Bisection on the integer keys K of the floats (the same order): the largest T with
    ``#{i : K_i ≥ T} ≥ k`` is the k-th largest key; ``bits`` halvings (the key width)
    reach it from ``[min K, max K + 1)``, each one count over the M values: O(M · 64)
    comparisons, without the comparator calls of a sort. The value is gathered from
    ``values``, so its derivative is that entry's."""
    m = values.shape[0]
    if not 1 <= k <= m:
        raise ValueError(f"kth_largest needs 1 <= k <= {m}, got k = {k}")
    keys = _order_keys(values)
    lo, hi = jnp.min(keys), jnp.max(keys)

    def halve(_, bounds):
        lo, hi = bounds  # #{K ≥ lo} ≥ k, #{K > hi} < k
        mid = (lo >> 1) + (hi >> 1) + ((lo | hi) & 1)  # ⌈(lo + hi)/2⌉, no overflow
        ok = jnp.sum(keys >= mid) >= k
        return jnp.where(ok, mid, lo), jnp.where(ok, hi, mid - 1)

    lo, _ = jax.lax.fori_loop(0, 8 * keys.dtype.itemsize, halve, (lo, hi))
    index = jnp.argmax(keys == lo)
    return values[index], index


def _camera_pose(sample: ConstraintSample):
    """``(pose (k,), position (3,), R_WC (3, 3))`` of the sample: its pose entries, the
    body position and the camera's orientation."""
    vehicle = sample.vehicle
    pose = sample.flat.reshape(-1)[vehicle.pose_index]
    position, r_wb = vehicle.body_pose(pose)
    return pose, position, r_wb @ sample.camera.body_to_camera


def _lift(sample: ConstraintSample, pose, r_wc):
    """``M (6, k)``: from the pose entries to the camera twist (t_C, θ_C),
    ``[[R_CW ∂p/∂pose], [R_CB ∂θ_B/∂pose]]`` (as in
    :func:`ovs_jax.planning.cost.image_normal`)."""
    dp, dtheta = sample.vehicle.body_pose_jacobian(pose)
    return jnp.concatenate([r_wc.T @ dp, sample.camera.body_to_camera.T @ dtheta], axis=0)


def smallest(values, r: int):
    """``(r,)`` the r smallest distinct values of ``values (M,)`` in increasing order
    (equal values count once; +inf where fewer than r are distinct), by r masked mins
    (r ≪ M, static): no sort, no argmin (a variadic reduction, several times slower
    than a min on CPU)."""
    out, previous = [], -jnp.inf
    for _ in range(r):
        previous = jnp.min(jnp.where(values > previous, values, jnp.inf))
        out.append(previous)
    return jnp.stack(out)


def _attaining(values, picked, *fields):
    """Each of ``fields`` (``(M,)`` each) at, for each of ``picked (r,)``, the first
    entry of ``values (M,)`` equal to it (``(r,)`` each), and whether there is one
    (``(r,)`` bool), by one integer min and a gather per field (no argmin, no one-hot
    sums over the M entries, no stacked copy of the fields)."""
    m = values.shape[0]
    first = jnp.min(jnp.where(values[None, :] == picked[:, None], jnp.arange(m), m), axis=1)
    index = jnp.minimum(first, m - 1)
    return tuple(f[index] for f in fields), first < m


def _slack_gradient(cam, x, y, z, arms, s):
    """``∂s/∂(t_C, θ_C)`` ``(r, 6)`` of the slacks ``s (r,)`` of features with
    camera-frame components ``x, y, z (r,)`` and arms ``arms`` (5 of ``(r,)``): the
    derivative of each slack's smallest arm (the first of ties), see
    :meth:`FieldOfView.linearize`."""
    inv = 1.0 / jnp.maximum(z, DEFAULT_NEAR)
    a, c = cam.fx * inv, cam.fy * inv
    taken = [arms[0] == s]
    for arm in arms[1:]:
        taken.append((arm == s) & ~functools.reduce(jnp.logical_or, taken))
    one = jnp.ones_like(x)
    su = jnp.where(taken[0], one, jnp.where(taken[1], -one, 0.0))
    sv = jnp.where(taken[2], one, jnp.where(taken[3], -one, 0.0))
    sz = jnp.where(taken[4], cam.fx, 0.0)
    front = z > DEFAULT_NEAR
    b, d = jnp.where(front, -a * x * inv, 0.0), jnp.where(front, -c * y * inv, 0.0)
    return jnp.stack(
        [
            -su * a,
            -sv * c,
            -su * b - sv * d - sz,
            -su * b * y + sv * (c * z - d * y) - sz * y,
            su * (b * x - a * z) + sv * d * x + sz * x,
            su * a * y - sv * c * x,
        ],
        -1,
    )


@register_checked_dataclass
@dataclasses.dataclass(frozen=True, eq=False)
class FieldOfView(HashableConstraint):
    """Keep the features in view: at every time of the plan, the features (all of
    them, or at least ``min_features``) project inside the image shrunk by
    ``margin_px`` and lie in front of the camera.

    For feature i with camera-frame point (X, Y, Z) and pinhole pixel (u, v) the slack
    is ``s_i = min(u − m, W − m − u, v − m, H − m − v, f (Z − z_near))`` [px] (the
    depth row scaled by the focal length f = fx; z_near = 0.05 m; the pixel is
    ``u = fx X/Ẑ + cx`` with ``Ẑ = max(Z, z_near)``, the pinhole's wherever the depth
    row holds).

    Rows. With every feature required the rows are the order statistics
    ``−s_(1), …, −s_(r)``, the ``binding`` smallest slacks (r = min(binding, M); equal
    slacks count once):
    ``−s_(1) ≤ 0`` is the constraint (every feature inside), the others give the solver
    the gradients of the next features that bind; padded slots never bind. With
    ``min_features = k`` the one row is ``−s_[k]``, the k-th largest slack of the real
    features (padded slots never count: with fewer than k features the row cannot
    hold). The dense check reads the first row. Each order statistic is continuous in
    the plan, with the gradient of the feature that attains it.

    Attributes:
      margin_px: [px] ≥ 0.
      min_features: k ≥ 1, or None for every (unmasked) feature. Static.
      binding: r ≥ 1, rows per sample with every feature required (default 1: the
        constraint alone; docs/design.md §14 compares r = 1 and 4). Static.
    """

    margin_px: float | jax.Array = 0.0
    min_features: int | None = dataclasses.field(default=None, metadata=dict(static=True))
    binding: int = dataclasses.field(default=1, metadata=dict(static=True))

    def __post_init__(self):
        margin = nonnegative_parameter("FieldOfView.margin_px", self.margin_px)
        object.__setattr__(self, "margin_px", margin)
        for name, value, none_ok in (
            ("min_features", self.min_features, True),
            ("binding", self.binding, False),
        ):
            if value is None and none_ok:
                continue
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(
                    f"FieldOfView.{name} must be an int >= 1{', or None' if none_ok else ''}, "
                    f"got {value!r}"
                )

    def check_features(self, num_features: int) -> None:
        """Refuse ``min_features = k`` above the ``num_features`` feature slots a
        problem gives: the k-th largest slack of fewer than k features cannot hold
        (``ValueError`` naming both counts)."""
        if self.min_features is not None and self.min_features > int(num_features):
            raise ValueError(
                f"FieldOfView.min_features = {self.min_features} but the problem has "
                f"{int(num_features)} features: at least {self.min_features} in view can "
                "never hold"
            )

    def _arms(self, sample: ConstraintSample, position, r_wc):
        """``(x, y, z, arms, s)``: the features' camera-frame components (camera at
        ``position``, ``r_wc``), the five arms (each ``(M,)``) and the slacks s ``(M,)``
        (padded slots: ±_MASKED_SLACK, + with every feature required, − in the k-of-M
        form)."""
        cam = sample.camera
        x, y, z = camera_frame_points(sample.points_world, position, r_wc)
        inv = 1.0 / jnp.maximum(z, DEFAULT_NEAR)
        u, v = cam.fx * inv * x + cam.cx, cam.fy * inv * y + cam.cy
        m = self.margin_px
        arms = (u - m, cam.width - m - u, v - m, cam.height - m - v, cam.fx * (z - DEFAULT_NEAR))
        masked = _MASKED_SLACK if self.min_features is None else -_MASKED_SLACK
        s = jnp.where(sample.feature_mask > 0, functools.reduce(jnp.minimum, arms), masked)
        return x, y, z, arms, s

    def slacks(self, sample: ConstraintSample):
        """``(M,)`` the slack s_i of every feature [px] (padded slots: ±1e3)."""
        _, position, r_wc = _camera_pose(sample)
        return self._arms(sample, position, r_wc)[4]

    def _selected(self, s):
        """``(r,)`` the slacks the rows take (see the class docstring)."""
        if self.min_features is None:
            # fewer distinct slacks than rows (padded slots share theirs): never binding
            picked = smallest(s, min(self.binding, s.shape[0]))
            return jnp.where(jnp.isfinite(picked), picked, _MASKED_SLACK)
        return kth_largest(s, min(self.min_features, s.shape[0]))[0][None]

    def rows(self, sample: ConstraintSample):
        """``(r,)`` −s_(1..r), or ``(1,)`` −s_[k] with ``min_features = k``."""
        return -self._selected(self.slacks(sample))

    def dense_rows(self, sample: ConstraintSample):
        """``(1,)`` the first row: the constraint itself (−min_i s_i with every feature
        required)."""
        s = self.slacks(sample)
        if self.min_features is None:
            return -jnp.min(s, keepdims=True)
        return -self._selected(s)

    def dense_worst(self, sample_of, flats):
        """``()`` the worst violation over the grid ``flats`` (leading axis T: the
        samples ``(T, d+1, m)``, or a pytree with each time's motion; ``sample_of``:
        one element -> ConstraintSample): ``max(0, max_t −min_i s_i)``; with
        ``min_features = k``, 0 when at least k slacks are ≥ 0 at every sample (then
        s_[k] ≥ 0 everywhere), else the exact ``max_t max(0, −s_[k])``, by
        :func:`kth_largest` at every sample (only then, outside ``vmap``)."""
        s = jax.vmap(lambda f: self.slacks(sample_of(f)))(flats)  # (T, M)
        if self.min_features is None:
            return jnp.maximum(-jnp.min(s), 0.0)
        k = min(self.min_features, s.shape[1])

        def exact(s):
            kth = jax.vmap(lambda row: kth_largest(row, k)[0])(s)
            return jnp.maximum(-jnp.min(kth), 0.0)

        enough = jnp.all(jnp.sum(s >= 0.0, axis=1) >= k)
        return jax.lax.cond(enough, lambda s: jnp.zeros((), s.dtype), exact, s)

    def linearize(self, sample: ConstraintSample):
        """``(g (c,), (−∂s/∂(t_C, θ_C) (c, 6), M (6, k)), columns)``: the rows of
        :meth:`rows` and their exact Jacobian w.r.t. the flat sample's pose entries
        (``columns = vehicle.pose_index`` into ``flat.reshape(-1)``) as its two factors,
        ``∂g/∂pose = −∂s/∂(t_C, θ_C) · M`` with the lift M of
        :func:`ovs_jax.planning.cost.image_normal`.

        With ``a = fx/Ẑ``, ``c = fy/Ẑ``, σ = 1[Z > z_near], ``b = −a X σ/Ẑ``,
        ``d = −c Y σ/Ẑ`` and ``∂P_C/∂t_C = −I``, ``∂P_C/∂θ_C = [P_C]×``:
        ``∂u = (−a, 0, −b, −bY, bX − aZ, aY)``, ``∂v = (0, −c, −d, cZ − dY, dX, −cX)``,
        ``∂Z = (0, 0, −1, −Y, X, 0)``; a slack takes the derivative of its smallest arm
        (±∂u, ±∂v, fx ∂Z), the first feature's where several attain it; a padded slot's
        is 0."""
        pose, position, r_wc = _camera_pose(sample)
        x, y, z, arms, s = self._arms(sample, position, r_wc)
        values = self._selected(s)
        picked, found = _attaining(s, values, x, y, z, *arms, sample.feature_mask)
        ds = _slack_gradient(sample.camera, *picked[:3], tuple(picked[3:8]), values)
        real = (found & (picked[8] > 0)).astype(s.dtype)
        columns = np.asarray(sample.vehicle.pose_index)
        return -values, (-ds * real[:, None], _lift(sample, pose, r_wc)), columns
