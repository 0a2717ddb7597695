"""The vehicle seam: what the planner, the cost and the closed loop need of a vehicle.

:mod:`ovs_jax.planning` and :mod:`ovs_jax.simulation` reach a vehicle only through
the :class:`FlatVehicle` protocol below. A vehicle is a frozen pytree (its physical
parameters are leaves, so they can be traced, batched and differentiated) whose
class attributes describe its flat outputs. :class:`~ovs_jax.vehicles.Quadrotor`
implements it; docs/design.md §2 ("The vehicle seam") explains each member.

Notation: m flat outputs, boundary order b (derivatives 0..b of the flat outputs are
fixed at both ends), flat order d (the maps need derivatives 0..d). A *flat sample*
is an array ``(d+1, m)``: row j holds the j-th time derivative of the flat outputs.
"""

from __future__ import annotations

import functools
from typing import Any, ClassVar, NamedTuple, Protocol, runtime_checkable

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry.rotations import vee
from ..geometry.rotations import yaw_rotation as _yaw
from .state import State

__all__ = [
    "CostRowStructure",
    "FlatVehicle",
    "GoalBoundary",
    "OPTIONAL_MEMBERS",
    "body_pose_jacobian",
    "check_cost_structure",
    "check_vehicle_shapes",
    "is_flat_vehicle",
    "missing_members",
]


class CostRowStructure(NamedTuple):
    """Which entries of a flattened flat sample ``(d+1) m`` the control/state rows use.

    Attributes:
      dynamic_index: the entries the nonlinear rows depend on (the planner takes
        forward-mode derivatives along these only).
      diagonal_index: entries that each enter exactly one row, linearly.
      diagonal_rows: the row each of those entries enters (same length).
    """

    dynamic_index: np.ndarray
    diagonal_index: np.ndarray
    diagonal_rows: np.ndarray


class GoalBoundary(NamedTuple):
    """The flat boundary values at the goal and the goal attitude.

    Attributes:
      flat: ``(b+1, m)`` derivatives 0..b of the flat outputs at the goal.
      rotation: ``(3, 3)`` R_WB at the goal (for attitude-error rows).
    """

    flat: jax.Array
    rotation: jax.Array


@runtime_checkable
class FlatVehicle(Protocol):
    """A differentially flat vehicle carrying a camera (see the module docstring).

    Class attributes:
      flat_dim: m.
      boundary_order: b; the Bézier curves need more than 2(b+1) control points.
      flat_order: d.
      num_controls: n_u, the length of a control vector.
      pose_index: ``(k,)`` entries of a flattened flat sample that the body pose
        depends on (the image term's inputs).
      cost_structure: :class:`CostRowStructure` of :meth:`cost_rows`.
      flat_position_columns: optional, the flat outputs that are the position
        ``(x, y[, z])`` (the others constant); with it the obstacle constraints
        bound their rows between the dense grid's samples (a guarantee at every t);
        with a ``thrust_model() -> (m, |g|)`` (thrust ``m ‖p̈ + |g| e_z‖``) so do
        the thrust and tilt bounds.
    """

    flat_dim: ClassVar[int]
    boundary_order: ClassVar[int]
    flat_order: ClassVar[int]
    num_controls: ClassVar[int]
    pose_index: ClassVar[np.ndarray]
    cost_structure: ClassVar[CostRowStructure]

    def default_weights(self) -> Any:
        """The vehicle's default cost weights (with an ``image`` field, H)."""

    def default_start(self) -> Any:
        """The ``start`` argument of :meth:`start_boundary` when the caller gives none."""

    def flat_to_state_and_controls(self, flat) -> tuple[State, jax.Array]:
        """Flat samples ``(..., d+1, m)`` → (:class:`State` ``(...)``, controls ``(..., n_u)``)."""

    def named_controls(self, controls) -> Any:
        """Controls ``(..., n_u)`` as a named tuple of their physical parts."""

    def body_pose(self, pose) -> tuple[jax.Array, jax.Array]:
        """``pose (k,)`` (entries :attr:`pose_index` of a flat sample) → position
        ``(3,)`` and attitude R_WB ``(3, 3)`` of the body frame that carries the camera
        (the :class:`~ovs_jax.Camera` sits at its origin with its own mount pitch);
        differentiable."""

    def body_pose_jacobian(self, pose) -> tuple[jax.Array, jax.Array]:
        """``(∂p/∂pose (3, k), ∂θ_B/∂pose (3, k))`` of :meth:`body_pose`, with the body
        rotation increment ``δθ_B = vee(R_WBᵀ δR_WB)`` (:func:`body_pose_jacobian`
        computes it by forward-mode autodiff for any vehicle)."""

    def start_boundary(self, state: State, start) -> jax.Array:
        """Flat derivatives 0..b ``(b+1, m)`` at a start ``state``; ``start`` holds what
        the state does not fix (vehicle-specific, e.g. thrust and its rate): a pytree
        whose leaves are scalars (a leading batch dim batches the solve)."""

    def goal_boundary(self, goal_position, goal_yaw, start_flat, motion=None) -> GoalBoundary:
        """The equilibrium goal's flat boundary values, angles unwrapped to within π of
        the start's flat outputs ``start_flat (m,)``. ``motion``: None (at rest), or
        ``(b, 4)`` the derivatives 1..b of the goal's position and yaw ``(x, y, z, γ)``
        when the goal moves (a moving target; the planner passes it only then, so a
        vehicle that never meets one may leave the argument out)."""

    def align_flat(self, values, reference) -> jax.Array:
        """Flat output values ``(..., m)`` with angular outputs unwrapped to within π of
        ``reference (m,)``."""

    def cost_rows(self, flat, weights, goal_position, goal_rotation) -> tuple:
        """Control-effort and state-error rows of flat samples ``(..., d+1, m)`` as a
        tuple of ``(...)`` arrays (unscaled by the time step)."""

    def diagonal_scales(self, weights) -> jax.Array:
        """Derivatives of the rows ``cost_structure.diagonal_rows`` with respect to the
        entries ``cost_structure.diagonal_index``."""

    def start_from_plan(self, flat) -> Any:
        """The ``start`` argument of :meth:`start_boundary` that continues a plan whose
        flat derivatives at the re-planning instant are ``flat (b+1, m)``."""

    def hover_start(self, state: State) -> Any:
        """The ``start`` argument of a first plan from ``state`` (no plan flown yet)."""

    def effort_metrics(self, controls) -> dict:
        """Control-effort figures ``{name: float | None}`` of applied controls
        ``(K, n_u)`` (host arrays), reported per trial."""

    def control_series(self, controls) -> dict:
        """Scalar series ``{name: (K,)}`` of applied controls ``(K, n_u)`` to plot."""

    def step(self, state: State, stage_controls, dt, force) -> State:
        """One integration step of ``dt`` [s] with controls ``(3, n_u)`` at t, t + dt/2,
        t + dt and an external force ``(3,)`` [N] in W."""


OPTIONAL_MEMBERS = ("check_problem", "plan_feasible", "tracking_control")
"""Members a vehicle may add: ``check_problem(start, goal)`` (raise ``ValueError`` for a
start and goal it cannot plan between; called with host values before a solve),
``plan_feasible(flat (K, d+1, m)) -> () bool`` (False: the solve's status becomes
``CONTROL_LIMITS``) and ``tracking_control(state, ref_flat, gains)`` (the controller of
the plan-once-and-track mode)."""


def body_pose_jacobian(vehicle, pose):
    """``(∂p/∂pose (3, k), ∂θ_B/∂pose (3, k))`` of ``vehicle.body_pose`` at ``pose (k,)``
    by one ``jax.jacfwd``: ``∂θ_B/∂pose_j = vee(R_WBᵀ ∂R_WB/∂pose_j)``. A vehicle can
    return this from its ``body_pose_jacobian``, or something cheaper of its own."""
    r_wb = vehicle.body_pose(pose)[1]
    dp, dr = jax.jacfwd(vehicle.body_pose)(pose)  # (3, k), (3, 3, k)
    return dp, vee(jnp.einsum("ji,jkc->cik", r_wb, dr)).T


def check_vehicle_shapes(vehicle, weights, start) -> None:
    """Raise ``ValueError`` naming the member when a vehicle's maps return arrays of the
    wrong shapes, found by abstract evaluation (``jax.eval_shape``: traced, never
    compiled or run) on a flat sample ``(d+1, m)`` of zeros, a state at rest and
    ``start`` (its start argument): ``start_boundary`` and ``goal_boundary(...).flat``
    must be ``(b+1, m)``, the goal rotation ``(3, 3)``; ``flat_to_state_and_controls``
    a State of ``(3,), (3,), (3, 3), (3,)`` and controls ``(n_u,)``; ``body_pose`` of
    ``pose_index`` entries ``(3,)`` and ``(3, 3)``; ``cost_rows`` scalars; the indices of
    ``pose_index`` and ``cost_structure`` inside the ``(d+1) m`` entries. Checked
    once per vehicle type and layout."""
    m, b, d = vehicle.flat_dim, vehicle.boundary_order, vehicle.flat_order
    key = (type(vehicle), m, b, d, vehicle.num_controls)
    if key in _SHAPES_CHECKED:
        return
    name = type(vehicle).__name__
    n = (d + 1) * m
    indices = {
        "pose_index": vehicle.pose_index,
        **{f"cost_structure.{k}": v for k, v in vehicle.cost_structure._asdict().items()},
    }
    for what, idx in indices.items():
        idx = np.asarray(idx)
        outside = idx.size and (idx.min() < 0 or idx.max() >= n)
        if what != "cost_structure.diagonal_rows" and outside:
            raise ValueError(f"{name}.{what} indexes outside the {n} entries of a flat sample")
    flat = jax.ShapeDtypeStruct((d + 1, m), jnp.result_type(float))
    state = State(np.zeros(3), np.zeros(3), np.eye(3), np.zeros(3))

    def shapes(fn, *args):
        try:
            return jax.tree_util.tree_map(lambda a: tuple(a.shape), jax.eval_shape(fn, *args))
        except Exception as exc:  # noqa: BLE001 - any failure is the vehicle's, named
            raise ValueError(
                f"{name}'s flat-vehicle maps fail on a flat sample of shape {flat.shape}: "
                f"{type(exc).__name__}: {exc}"
            ) from exc

    def expect(what, got, want):
        if got != want:
            raise ValueError(f"{name}.{what} returns shapes {got}, expected {want}")

    expect("start_boundary", shapes(lambda: vehicle.start_boundary(state, start)), (b + 1, m))
    goal = shapes(lambda f: vehicle.goal_boundary(jnp.zeros(3), 0.0, f[0]), flat)
    expect("goal_boundary", (goal.flat, goal.rotation), ((b + 1, m), (3, 3)))
    st, u = shapes(vehicle.flat_to_state_and_controls, flat)
    got = (st.position, st.velocity, st.rotation, st.angular_velocity, u)
    expect("flat_to_state_and_controls", got, ((3,), (3,), (3, 3), (3,), (vehicle.num_controls,)))
    pose = jax.ShapeDtypeStruct((len(vehicle.pose_index),), flat.dtype)
    expect("body_pose", tuple(shapes(vehicle.body_pose, pose)), ((3,), (3, 3)))
    rows = shapes(lambda f: vehicle.cost_rows(f, weights, jnp.zeros(3), jnp.eye(3)), flat)
    if not isinstance(rows, tuple) or any(r != () for r in rows):
        raise ValueError(f"{name}.cost_rows must return a tuple of scalars, got shapes {rows}")
    # concrete even when the first solve of this vehicle type is being traced (inside
    # jax.jit or jax.grad the checks' jnp operations would otherwise be staged)
    with jax.ensure_compile_time_eval():
        check_cost_structure(vehicle, weights)
    _SHAPES_CHECKED.add(key)


def _entry(vehicle, e: int) -> str:
    """Entry ``e`` of a flattened flat sample, in words."""
    j, c = divmod(int(e), vehicle.flat_dim)
    return f"entry {int(e)} (derivative {j} of flat output {c})"


def check_cost_structure(vehicle, weights, *, samples: int = 3, seed: int = 0) -> None:
    """Raise ``ValueError`` naming the entry when a vehicle's hand-written index tables
    disagree with ``jax.jacfwd`` of its maps, at ``samples`` random flat samples
    ``(d+1, m)`` (standard normal, a random goal; fixed ``seed``).

    The planner's Jacobian of the control/state rows r (:func:`ovs_jax.planning.cost.
    sample_normal`) is exact when (``cost_structure``): every entry some row depends on
    is in ``dynamic_index`` or ``diagonal_index`` (not both); a diagonal entry enters
    only its row ``diagonal_rows[k]``, with the constant derivative
    ``diagonal_scales(weights)[k]``, that row depends on no other entry, and no two
    diagonal entries share a row. The image term's inputs must be ``pose_index``:
    ``body_pose`` of a flat sample depends on no other entry. Each is checked here."""
    m, d = vehicle.flat_dim, vehicle.flat_order
    n, name = (d + 1) * m, type(vehicle).__name__
    structure = vehicle.cost_structure
    dyn = np.asarray(structure.dynamic_index, int)
    diag = np.asarray(structure.diagonal_index, int)
    rows_of = np.asarray(structure.diagonal_rows, int)
    pose_index = np.asarray(vehicle.pose_index, int)
    if diag.shape != rows_of.shape:
        raise ValueError(
            f"{name}.cost_structure: diagonal_index and diagonal_rows differ in length"
        )
    both = sorted(set(dyn.tolist()) & set(diag.tolist()))
    if both:
        raise ValueError(
            f"{name}.cost_structure: {_entry(vehicle, both[0])} is in both dynamic_index and "
            "diagonal_index"
        )
    if len(set(rows_of.tolist())) != rows_of.size:
        raise ValueError(f"{name}.cost_structure: two diagonal entries share a row")
    dtype = jnp.result_type(float)
    rng = np.random.default_rng(seed)
    scales = np.asarray(vehicle.diagonal_scales(weights), float).reshape(-1)
    if scales.size != diag.size:
        raise ValueError(
            f"{name}.diagonal_scales returns {scales.size} values for {diag.size} diagonal entries"
        )

    def rows(f, goal, goal_r):
        return jnp.stack(vehicle.cost_rows(f.reshape(d + 1, m), weights, goal, goal_r))

    def state_pose(f):
        st = vehicle.flat_to_state_and_controls(f.reshape(d + 1, m))[0]
        return jnp.concatenate([st.position, st.rotation.reshape(-1)])

    def body_pose(f):
        p, rot = vehicle.body_pose(f[pose_index])
        return jnp.concatenate([p, rot.reshape(-1)])

    @jax.jit
    def derivatives(f, goal, goal_r):  # one compiled program for every sample
        return (
            jax.jacfwd(rows)(f, goal, goal_r),
            state_pose(f),
            body_pose(f),
            jax.jacfwd(state_pose)(f),
        )

    for _ in range(samples):
        flat = jnp.asarray(rng.standard_normal(n), dtype)
        goal = jnp.asarray(rng.standard_normal(3), dtype)
        goal_r = jnp.asarray(_yaw(rng.uniform(-np.pi, np.pi)), dtype)
        jac, want, got, jp = (np.asarray(a) for a in derivatives(flat, goal, goal_r))
        if not np.all(np.isfinite(jac)):
            continue  # a singular random sample (e.g. zero speed): says nothing
        tol = 1e-7 * max(1.0, float(np.max(np.abs(jac))))
        model = np.zeros_like(jac)
        model[:, dyn] = jac[:, dyn]
        for k, (e, r) in enumerate(zip(diag, rows_of, strict=True)):
            if r < 0 or r >= jac.shape[0]:
                raise ValueError(
                    f"{name}.cost_structure.diagonal_rows[{k}] = {r}: cost_rows has "
                    f"{jac.shape[0]} rows"
                )
            model[r, e] = scales[k]
            if np.any(np.abs(jac[r, dyn]) > tol):
                raise ValueError(
                    f"{name}.cost_structure: diagonal row {r} (of {_entry(vehicle, e)}) also "
                    "depends on dynamic_index entries; a diagonal row may depend on its "
                    "entry only"
                )
        bad = np.argwhere(np.abs(jac - model) > tol)
        if bad.size:
            r, e = (int(v) for v in bad[0])
            where = (
                "is in diagonal_index but its derivative differs from diagonal_scales"
                if e in diag
                else "is in neither dynamic_index nor diagonal_index"
            )
            raise ValueError(
                f"{name}.cost_structure disagrees with jax.jacfwd of cost_rows: row {r} "
                f"depends on {_entry(vehicle, e)}, which {where} (∂r/∂flat = "
                f"{jac[r, e]:.6g}, the table says {model[r, e]:.6g})"
            )

        if np.all(np.isfinite(want)) and not np.allclose(got, want, rtol=1e-9, atol=1e-9):
            raise ValueError(
                f"{name}.body_pose of the pose_index entries is not the pose that "
                "flat_to_state_and_controls gives the same flat sample: pose_index or "
                "body_pose is wrong"
            )
        outside = np.setdiff1d(np.arange(n), pose_index)
        if np.all(np.isfinite(jp)) and outside.size:
            big = np.max(np.abs(jp[:, outside]), axis=0)
            if np.max(big) > 1e-9 * max(1.0, float(np.max(np.abs(jp)))):
                e = outside[int(np.argmax(big))]
                raise ValueError(
                    f"{name}.pose_index misses {_entry(vehicle, e)}: the body pose depends on it"
                )


_SHAPES_CHECKED: set = set()


@functools.lru_cache(maxsize=64)
def _implements(cls: type) -> bool:
    return all(hasattr(cls, name) for name in _PROTOCOL_MEMBERS)


_PROTOCOL_MEMBERS = tuple(
    name for name in dir(FlatVehicle) if not name.startswith("_") and name not in dir(Protocol)
) + tuple(FlatVehicle.__annotations__)


def missing_members(vehicle) -> list[str]:
    """The :class:`FlatVehicle` members ``vehicle`` lacks (sorted; empty for a flat
    vehicle)."""
    return sorted({name for name in _PROTOCOL_MEMBERS if not hasattr(vehicle, name)})


def is_flat_vehicle(vehicle) -> bool:
    """Whether ``vehicle`` implements :class:`FlatVehicle` (every member present;
    checked once per class: a protocol ``isinstance`` inspects every member)."""
    return _implements(type(vehicle))
