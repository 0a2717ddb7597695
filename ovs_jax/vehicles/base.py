"""A base class for a new flat vehicle: the :class:`~ovs_jax.vehicles.FlatVehicle`
members that have a sensible default, so that a vehicle writes only its own maps.

A subclass writes the six layout constants (``flat_dim``, ``boundary_order``,
``flat_order``, ``num_controls``, ``pose_index``, ``cost_structure``) and eight
methods: ``default_weights``, ``flat_to_state_and_controls``, ``body_pose``,
``start_boundary``, ``goal_boundary``, ``cost_rows``, ``diagonal_scales`` and
``step``. Everything else has a default here (override what does not fit):

* starts: ``hover_start(state)`` and ``default_start()`` return ``()`` (the state fixes
  the start), ``start_from_plan(flat)`` also ``()`` — a vehicle whose start boundary
  depends on more than its state (an acceleration, a thrust) returns it from
  ``start_from_plan`` so that consecutive MPC plans join smoothly;
* ``body_pose_jacobian`` by forward-mode autodiff of ``body_pose``;
* ``align_flat``: no angular flat outputs (values as they are);
* reporting: ``named_controls`` (``u0``, ``u1``, …, or the names in the class attribute
  ``control_names``), ``effort_metrics`` (the RMS of each control, ``rms_<name>``) and
  ``control_series`` (each control);
* ``sweep_scenario()``: what ``ovs sweep --vehicle module:Class`` flies (start, goal,
  final times, scene); the base raises a clear error until a subclass defines it.

The hand-written ``pose_index`` and ``cost_structure`` are checked against
``jax.jacfwd`` of the vehicle's maps when it is first planned with
(:func:`~ovs_jax.vehicles.protocol.check_cost_structure`): a wrong entry is an error
naming it, never a silently wrong Jacobian.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import jax.numpy as jnp
import numpy as np

from .protocol import body_pose_jacobian
from .state import HoverGoal, State

__all__ = ["WEIGHT_FLOOR", "FlatVehicleBase", "SweepScenario", "sqrt_weight"]


WEIGHT_FLOOR = 1e-200
"""Added under :func:`sqrt_weight`'s root: a row of weight 0 is ``1e-100 e`` rather than
0, so that ``d(r²)/dw = e²`` is finite there (``2 √w e · e / (2 √w)`` is 0 · ∞ at
w = 0). For any weight above ~1e-184 the sum rounds to the weight itself: the rows of
nonzero weights are bit-identical to ``√w e``."""


def sqrt_weight(w):
    """``sqrt(max(w, 0) + WEIGHT_FLOOR)``: the factor of a weighted residual row
    (:data:`WEIGHT_FLOOR`: the cost ``r² = (w + 1e-200) e²`` has the derivative ``e²``
    in w at w = 0, the right derivative of ``w e²``, where ``√w e`` squared has NaN)."""
    return jnp.sqrt(jnp.where(w >= 0.0, w, 0.0) + WEIGHT_FLOOR)


@dataclasses.dataclass(frozen=True)
class SweepScenario:
    """What a speed sweep of a vehicle flies (``ovs sweep --vehicle module:Class``).

    Attributes:
      start: the start :class:`~ovs_jax.State`.
      goal: the goal :class:`~ovs_jax.HoverGoal`.
      final_times: the sweep's final times [s] (``s_nom = |Δp| / t_f``).
      scene: a scene JSON file, or a packaged scene: ``"default.json"`` (the
        quadrotor's facades) or ``"street.json"`` (the default: the car's street).
      camera: the :class:`~ovs_jax.Camera` (None: the default 640×480 camera).
    """

    start: State
    goal: HoverGoal
    final_times: tuple[float, ...]
    scene: str = "street.json"
    camera: Any = None


class FlatVehicleBase:
    """Defaults for a :class:`~ovs_jax.vehicles.FlatVehicle` (see the module doc).
    Subclass it as a frozen dataclass registered as a JAX pytree (its parameters are
    leaves: traced, batched, differentiated)."""

    control_names: ClassVar[tuple[str, ...] | None] = None

    def hover_start(self, state: State | None = None) -> Any:
        """The start argument of a first plan from ``state``: ``()``, nothing beyond
        the state."""
        return ()

    def default_start(self) -> Any:
        """The start argument when the caller gives none: :meth:`hover_start`."""
        return self.hover_start(None)

    def start_from_plan(self, flat) -> Any:
        """The start argument that continues a plan with flat derivatives ``flat (b+1,
        m)`` at the re-planning instant: ``()`` by default (override when the start
        boundary needs more than the state)."""
        return ()

    def body_pose_jacobian(self, pose):
        """``(∂p/∂pose (3, k), ∂θ_B/∂pose (3, k))`` of :meth:`body_pose` by
        :func:`~ovs_jax.vehicles.protocol.body_pose_jacobian` (forward-mode autodiff)."""
        return body_pose_jacobian(self, pose)

    def align_flat(self, values, reference):
        """No angular flat outputs: ``values (..., m)`` as they are."""
        return values

    def _control_names(self) -> tuple[str, ...]:
        names = self.control_names or tuple(f"u{i}" for i in range(self.num_controls))
        if len(names) != self.num_controls:
            raise ValueError(
                f"{type(self).__name__}.control_names has {len(names)} names for "
                f"{self.num_controls} controls"
            )
        return tuple(names)

    def named_controls(self, controls) -> dict:
        """Controls ``(..., n_u)`` as ``{name: (...)}`` (names: ``control_names``)."""
        return {n: controls[..., i] for i, n in enumerate(self._control_names())}

    def effort_metrics(self, controls) -> dict:
        """``rms_<name> = sqrt(mean u_i²)`` of applied controls ``(K, n_u)`` (host
        arrays; None when K = 0)."""
        u = np.asarray(controls, float).reshape(-1, self.num_controls)
        return {
            f"rms_{n}": float(np.sqrt(np.mean(u[:, i] ** 2))) if u.shape[0] else None
            for i, n in enumerate(self._control_names())
        }

    def control_series(self, controls) -> dict:
        """Each control of ``(K, n_u)`` as a ``(K,)`` series to plot."""
        u = np.asarray(controls, float).reshape(-1, self.num_controls)
        return {n: u[:, i] for i, n in enumerate(self._control_names())}

    def sweep_scenario(self) -> SweepScenario:
        """What ``ovs sweep --vehicle module:Class`` flies: define it in the subclass."""
        raise ValueError(
            f"{type(self).__name__} has no sweep scenario: define its sweep_scenario() "
            "(an ovs_jax.vehicles.SweepScenario: start, goal, final times, scene) to run "
            "it with ovs sweep / ovs study"
        )
