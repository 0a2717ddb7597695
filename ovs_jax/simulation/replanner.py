"""The prepared MPC re-planner: what does not change during a flight, checked and
placed on the device once; each re-plan then runs one compiled call.

:class:`Replanner` is built from the vehicle, camera, cost weights, loop options
and feature capacity. Its :meth:`~Replanner.plan` (the first, cold plan) and
:meth:`~Replanner.replan` (warm, from the plan being flown) take only what changes
between re-plans — the state, the estimated goal, the features, the horizon and the
previous plan — and do no Python validation of the constant inputs (those were
checked at construction). Both are pure functions of their inputs, so
``jax.grad`` through them uses the implicit rule of
:mod:`ovs_jax.planning.implicit`, as :func:`ovs_jax.optimize_trajectory` does.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry.camera import Camera
from ..planning.optimize import check_planner_constants
from ..planning.problem import Features
from ..planning.trajectory import Trajectory
from ..validation import check_int, default_float
from ..vehicles.state import HoverGoal, State
from .mpc import ReplanInputs, cast_leaves, lean_plan, replan_jit
from .types import MPCOptions

__all__ = ["Replanner"]


class Replanner:
    """A re-planner prepared for one flight (see the module docstring).

    Args:
      vehicle: the :class:`~ovs_jax.vehicles.FlatVehicle`.
      camera: the :class:`~ovs_jax.Camera` the image term projects with.
      weights: the vehicle's cost weights (``weights.image = 0``: PBVS; None: the
        vehicle's defaults).
      options: :class:`~ovs_jax.MPCOptions` (iteration budgets, real-time
        iterations, n_k, N).
      max_features: the feature capacity M: every call passes ``(M, 3)`` points,
        ``(M, 2)`` pixels and an ``(M,)`` mask (default ``options.max_features``).
      lean: return lean plans (:func:`ovs_jax.simulation.mpc.lean_plan`: times,
        positions, control points, t_f, info; the other sampled fields None), the
        work of the rest left out of the compiled call. What a closed loop needs
        (it flies the curves and checks the status); default False.

    Raises:
      TypeError, ValueError: a constant input of the wrong type or value.

    Calls (no batch dims; a ``vmap`` of them batches):
      ``plan(state, goal, features, horizon)`` → :class:`~ovs_jax.planning.Trajectory`,
      the cold first plan; ``replan(state, goal, features, horizon, previous, age)``
      → the warm re-plan from ``previous`` flown for ``age`` seconds. The caller
      keeps ``previous`` when the new plan's ``info.status`` is NONFINITE
      (:func:`ovs_jax.simulation.mpc.plan_ok`).
    """

    def __init__(
        self,
        vehicle,
        camera: Camera,
        weights,
        options: MPCOptions,
        *,
        max_features: int | None = None,
        lean: bool = False,
    ):
        weights = check_planner_constants(camera, vehicle, weights)
        if not isinstance(options, MPCOptions):
            raise TypeError(f"options must be an ovs_jax.MPCOptions, got {type(options).__name__}")
        leaves = jax.tree_util.tree_leaves(weights)
        if not all(np.all(np.isfinite(np.asarray(leaf))) for leaf in leaves):
            raise ValueError("weights contain non-finite values")
        self.max_features = check_int(
            options.max_features if max_features is None else max_features,
            "max_features",
            minimum=1,
        )
        if not isinstance(lean, bool):
            raise TypeError(f"lean must be a bool, got {type(lean).__name__}")
        self.options = options
        self.lean = lean
        self.vehicle = vehicle
        dtype = default_float()
        self._dtype = dtype
        self._constant = jax.device_put(
            jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), (camera, weights, vehicle))
        )

    def features(self, points, pixels) -> Features:
        """Pad ``points (n, 3)`` and ``pixels (n, 2)`` (n ≤ M) to the capacity M with
        masked slots: the :class:`~ovs_jax.planning.Features` of a call."""
        points, pixels = np.asarray(points, float), np.asarray(pixels, float)
        n = points.shape[0]
        if n > self.max_features:
            raise ValueError(f"{n} features exceed the capacity of {self.max_features}")
        pad = self.max_features - n
        mask = np.concatenate([np.ones(n), np.zeros(pad)])
        return Features(
            np.concatenate([points, np.zeros((pad, 3))]),
            np.concatenate([pixels, np.zeros((pad, 2))]),
            mask,
        )

    def plan(self, state: State, goal: HoverGoal, features: Features, horizon) -> Trajectory:
        """The first (cold) plan from ``state`` over ``horizon`` seconds."""
        return self._call(state, goal, features, horizon, None, 0.0)

    def replan(
        self, state: State, goal: HoverGoal, features: Features, horizon, previous, age
    ) -> Trajectory:
        """A warm re-plan: the previous plan ``previous`` (a
        :class:`~ovs_jax.planning.Trajectory` of this re-planner), flown for ``age``
        seconds, shifted and refined by the iteration budget of the options."""
        return self._call(state, goal, features, horizon, previous, age)

    def _call(self, state, goal, features, horizon, previous, age):
        state, goal, features, horizon, age = cast_leaves(
            (state, goal, features, horizon, age), self._dtype
        )
        if previous is not None:  # a re-plan reads only its curves: one program for all
            previous = lean_plan(previous)
        camera, weights, vehicle = self._constant
        inputs = ReplanInputs(
            state=state,
            goal=goal,
            features=features,
            camera=camera,
            horizon=horizon,
            weights=weights,
            vehicle=vehicle,
            previous=previous,
            age=age,
        )
        return replan_jit(inputs, options=self.options, lean=self.lean)
