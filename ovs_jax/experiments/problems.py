"""Canonical planning problems without images: the CLI demo, the tests and the
benchmarks all use these.

The default scenario's start and goal (docs/design.md §6) with landmarks on a
synthetic facade plane 10 m beyond the goal, and their pixels in the goal camera.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import numpy as np

from ..geometry.camera import Camera, project_points
from ..geometry.rotations import yaw_rotation
from ..vehicles.defaults import default_vehicle
from ..vehicles.state import HoverGoal, State

__all__ = ["ExampleProblem", "example_problems", "facade_features", "facade_problem"]

START_POSITION = (0.0, 0.0, 2.0)
GOAL_POSITION = (8.0, 2.0, 2.0)


class ExampleProblem(NamedTuple):
    """The arguments of one :func:`ovs_jax.optimize_trajectory` call.

    Attributes:
      name: a short label (test ids, benchmark rows).
      start, goal: :class:`~ovs_jax.State`, :class:`~ovs_jax.HoverGoal`.
      points_world ``(M, 3)``, goal_pixels ``(M, 2)``: the features.
      camera: :class:`~ovs_jax.Camera`.
      t_f: final time [s].
      weights: the vehicle's cost weights (OVS or PBVS).
    """

    name: str
    start: State
    goal: HoverGoal
    points_world: np.ndarray
    goal_pixels: np.ndarray
    camera: Camera
    t_f: float
    weights: Any

    def arguments(self) -> tuple:
        """``(start, goal, points_world, goal_pixels, camera, t_f)``: the positional
        arguments of :func:`ovs_jax.optimize_trajectory` (pass ``weights=`` too)."""
        return (self.start, self.goal, self.points_world, self.goal_pixels, self.camera, self.t_f)


def facade_features(num: int = 100, seed: int = 0, x: float = 18.0, goal_yaw: float = 0.0):
    """``num`` points on the facade plane ``x = const`` (y ∈ [-2, 6], z ∈ [0.2, 5] m,
    uniform, ``numpy.random.default_rng(seed)``) and their pixels ``(num, 2)`` in the
    default camera at the goal (8, 2, 2) with heading ``goal_yaw``."""
    rng = np.random.default_rng(seed)
    pts = np.stack([np.full(num, x), rng.uniform(-2.0, 6.0, num), rng.uniform(0.2, 5.0, num)], 1)
    cam = Camera.default()
    pix = np.asarray(
        project_points(cam, pts, np.asarray(GOAL_POSITION), yaw_rotation(goal_yaw)).pixels
    )
    return pts, pix


def facade_problem(
    num_features: int = 100,
    seed: int = 0,
    *,
    t_f: float = 3.0,
    goal_yaw: float = 0.0,
    pbvs: bool = False,
    name: str = "facade",
) -> ExampleProblem:
    """Start (0, 0, 2) at rest, goal (8, 2, 2) with heading ``goal_yaw``, ``num_features``
    facade features (:func:`facade_features`), the default camera, OVS weights (PBVS
    with ``pbvs=True``)."""
    pts, pix = facade_features(num_features, seed, goal_yaw=goal_yaw)
    weights = default_vehicle().default_weights()
    if pbvs:
        weights = dataclasses.replace(weights, image=0.0)
    return ExampleProblem(
        name,
        State.at_rest(list(START_POSITION)),
        HoverGoal(np.asarray(GOAL_POSITION), goal_yaw),
        pts,
        pix,
        Camera.default(),
        float(t_f),
        weights,
    )


def example_problems(num_features: int = 100) -> list[ExampleProblem]:
    """The solver's test problems: a turning goal (heading 0.5 rad, OVS), PBVS, and
    OVS with few (10) features."""
    return [
        facade_problem(num_features, goal_yaw=0.5, name="turning_goal"),
        facade_problem(num_features, pbvs=True, name="pbvs"),
        facade_problem(10, seed=1, name="few_features"),
    ]
