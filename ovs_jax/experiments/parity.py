"""The same point-to-point problem through this project's API and through
python-control's ``control.flatsys`` (its ``kincar-flatsys`` lane-change example).

The kinematic car (wheelbase 3 m) goes from x0 = (0, -2, 0) with u0 = (10 m/s, 0) to
xf = (100, 2, 0) with uf = (10 m/s, 0) in Tf = 10 s; both fix the flat outputs and
their first two derivatives at both ends (p, ṗ, p̈: :class:`~ovs_jax.Car` with
``boundary_order=2`` and ``arrival_speed=10``) and minimize the quadratic input cost
``∫ (u - u_f)ᵀ R (u - u_f) dt`` with R = diag(0.1, 1), on the same Bézier basis
(20 control points) and the same 65 time points (python-control sums the interior
points times Δt, this project the Riemann sum of all points times ``t_f/N``: the
end points' inputs are fixed by the boundary conditions, so both have the same
minimizer). :func:`input_cost` evaluates either solution's inputs on a fine grid,
so that the two optima are compared on one yardstick.

``control`` (python-control) is needed only by :func:`solve_with_python_control`
(``pip install 'ovs_jax[test]'``); ``benchmarks/flatsys_parity.py`` prints the rows.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from ..geometry.camera import Camera
from ..geometry.rotations import yaw_rotation
from ..planning import bezier as bz
from ..planning.constraints import Cylinder
from ..planning.optimize import optimize_trajectory
from ..vehicles.car import Car, CarStart, CarWeights
from ..vehicles.state import HoverGoal, State

__all__ = [
    "LANE_CHANGE",
    "OBSTACLE",
    "LaneChange",
    "Obstacle",
    "boundary_errors",
    "input_cost",
    "obstacle_violation",
    "lane_change_arguments",
    "ovs_jax_inputs",
    "solve_with_ovs_jax",
    "solve_with_python_control",
]


class LaneChange(NamedTuple):
    """python-control's kinematic-car lane change (``examples/kincar-flatsys.py``)."""

    wheelbase: float = 3.0
    x0: tuple = (0.0, -2.0, 0.0)
    u0: tuple = (10.0, 0.0)
    xf: tuple = (100.0, 2.0, 0.0)
    uf: tuple = (10.0, 0.0)
    t_f: float = 10.0
    input_weights: tuple = (0.1, 1.0)
    num_control_points: int = 20
    num_segments: int = 64


LANE_CHANGE = LaneChange()


class Obstacle(NamedTuple):
    """A circular obstacle between the lanes (the lane change must pass around it): the
    rear axle keeps ``‖p − center‖ ≥ radius``."""

    center: tuple = (40.0, 0.0)
    radius: float = 2.0


OBSTACLE = Obstacle()


def lane_change_arguments(problem: LaneChange = LANE_CHANGE):
    """``(args, kwargs)`` of the :func:`~ovs_jax.optimize_trajectory` call: a
    :class:`~ovs_jax.Car` with ``boundary_order=2`` and ``arrival_speed = uf[0]``, the
    start moving at ``u0[0]`` with zero acceleration (steering 0, v̇ = 0: python-control's
    forward map), no features, H = 0, :class:`~ovs_jax.CarWeights` with R on
    ``u - u_f`` only (no steering-bound penalty)."""
    car = Car(
        wheelbase=problem.wheelbase,
        boundary_order=2,
        arrival_speed=problem.uf[0],
        max_steering=1.5,
        camera_height=1.0,
    )
    th0 = problem.x0[2]
    start = State(
        np.array([problem.x0[0], problem.x0[1], 1.0]),
        problem.u0[0] * np.array([np.cos(th0), np.sin(th0), 0.0]),
        np.asarray(yaw_rotation(th0)),
        np.zeros(3),
    )
    goal = HoverGoal(np.array([problem.xf[0], problem.xf[1], 1.0]), problem.xf[2])
    weights = CarWeights(
        control=np.asarray(problem.input_weights),
        control_reference=np.asarray(problem.uf),
        acceleration=np.zeros(2),
        image=0.0,
        steering_bound_weight=0.0,
    )
    args = (start, goal, np.zeros((0, 3)), np.zeros((0, 2)), Camera.default(), problem.t_f)
    kwargs = dict(
        vehicle=car,
        weights=weights,
        start_derivatives=CarStart(),
        num_control_points=problem.num_control_points,
        num_segments=problem.num_segments,
        rtol=1e-12,
        max_iterations=50,
    )
    return args, kwargs


def solve_with_ovs_jax(problem: LaneChange = LANE_CHANGE, obstacle: Obstacle | None = None):
    """The lane change through :func:`~ovs_jax.optimize_trajectory` (with ``obstacle``:
    a :class:`~ovs_jax.planning.Cylinder` constraint); returns the
    :class:`~ovs_jax.planning.Trajectory`."""
    args, kwargs = lane_change_arguments(problem)
    if obstacle is not None:
        kwargs["constraints"] = (Cylinder(obstacle.center, obstacle.radius),)
    return optimize_trajectory(*args, **kwargs)


def obstacle_violation(positions, obstacle: Obstacle = OBSTACLE) -> float:
    """The worst violation ``max(0, radius − ‖p − center‖)`` [m] over positions ``(T, 2)``."""
    d = np.linalg.norm(np.asarray(positions)[:, :2] - np.asarray(obstacle.center), axis=1)
    return float(max(0.0, np.max(obstacle.radius - d)))


def ovs_jax_inputs(trajectory, times):
    """Inputs u = (v, φ) ``(T, 2)`` and flat derivatives ``(T, 3, 2)`` of a plan at ``times``."""
    flat = bz.evaluate(trajectory.control_points, jnp.asarray(times), trajectory.t_f, 3)
    flat = jnp.moveaxis(flat, 0, 1)
    _, u = trajectory.vehicle.flat_to_state_and_controls(flat)
    return np.asarray(u), np.asarray(flat[:, :3])


def solve_with_python_control(problem: LaneChange = LANE_CHANGE, obstacle: Obstacle | None = None):
    """The lane change through ``control.flatsys.point_to_point`` (same basis, time
    points and cost; with ``obstacle``, ``trajectory_constraints`` holding
    ``‖p − center‖² ≥ radius²`` at its time points, solved by SciPy's SLSQP); returns
    its ``SystemTrajectory``."""
    import control.flatsys as fs
    import control.optimal as opt
    from scipy.optimize import NonlinearConstraint

    b = problem.wheelbase

    def forward(x, u, params=None):
        thdot = (u[0] / b) * np.tan(u[1])
        return [
            np.array([x[0], u[0] * np.cos(x[2]), -u[0] * thdot * np.sin(x[2])]),
            np.array([x[1], u[0] * np.sin(x[2]), u[0] * thdot * np.cos(x[2])]),
        ]

    def reverse(zflag, params=None):
        th = np.arctan2(zflag[1][1], zflag[0][1])
        v = zflag[0][1] * np.cos(th) + zflag[1][1] * np.sin(th)
        thdot_v = zflag[1][2] * np.cos(th) - zflag[0][2] * np.sin(th)
        return np.array([zflag[0][0], zflag[1][0], th]), np.array(
            [v, np.arctan2(thdot_v, v**2 / b)]
        )

    def update(t, x, u, params):
        return np.array([np.cos(x[2]) * u[0], np.sin(x[2]) * u[0], (u[0] / b) * np.tan(u[1])])

    sys = fs.FlatSystem(
        forward,
        reverse,
        update,
        inputs=("v", "delta"),
        outputs=("x", "y"),
        states=("x", "y", "theta"),
    )
    cost = opt.quadratic_cost(sys, None, np.diag(problem.input_weights), u0=np.asarray(problem.uf))
    timepts = np.linspace(0.0, problem.t_f, problem.num_segments + 1)
    basis = fs.BezierFamily(problem.num_control_points, problem.t_f)
    extra = {}
    if obstacle is not None:
        cx, cy = obstacle.center

        def away(x, u):
            return np.array([(x[0] - cx) ** 2 + (x[1] - cy) ** 2])

        extra["trajectory_constraints"] = [
            (NonlinearConstraint, away, np.array([obstacle.radius**2]), np.array([np.inf]))
        ]
    return fs.point_to_point(
        sys,
        timepts,
        list(problem.x0),
        list(problem.u0),
        list(problem.xf),
        list(problem.uf),
        cost=cost,
        basis=basis,
        **extra,
    )


def input_cost(inputs, times, problem: LaneChange = LANE_CHANGE) -> float:
    """``∫ (u - u_f)ᵀ R (u - u_f) dt`` of inputs ``(T, 2)`` at ``times (T,)`` (trapezoid)."""
    du = np.asarray(inputs) - np.asarray(problem.uf)
    integrand = du**2 @ np.asarray(problem.input_weights)
    return float(np.sum(0.5 * (integrand[1:] + integrand[:-1]) * np.diff(times)))


def boundary_errors(flat_start, flat_end, problem: LaneChange = LANE_CHANGE) -> float:
    """Largest deviation of p, ṗ, p̈ ``(3, 2)`` at t = 0 and t = Tf from the boundary
    conditions of ``problem`` (python-control's forward map of x0, u0 and xf, uf)."""

    def flag(x, u):
        v, th = u[0], x[2]
        thdot = v / problem.wheelbase * np.tan(u[1])
        return np.array(
            [
                [x[0], x[1]],
                [v * np.cos(th), v * np.sin(th)],
                [-v * thdot * np.sin(th), v * thdot * np.cos(th)],
            ]
        )

    want0, want1 = flag(problem.x0, problem.u0), flag(problem.xf, problem.uf)
    return float(max(np.abs(flat_start - want0).max(), np.abs(flat_end - want1).max()))
