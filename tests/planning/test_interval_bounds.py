"""Between the dense grid's samples: the interval bounds of the obstacle and thrust rows
hold on random curves, and a CONVERGED plan keeps out of an obstacle at every t."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ovs_jax.experiments import parity
from ovs_jax.planning import Box, ControlBounds, Cylinder, SolverStatus, bezier
from ovs_jax.planning.interval_bounds import (
    distance_row_bounds,
    interval_pieces,
    tilt_row_bounds,
)

INTERVALS, FINE = 40, 100  # grid intervals, fine points per interval
T_F = 3.0


def _between(values):
    """``(T,)`` the true largest value of a finely sampled row on each grid interval."""
    return values[:-1].reshape(INTERVALS, FINE).max(axis=1).clip(min=values[::FINE][1:])


@pytest.fixture(scope="module")
def curves():
    """Five random degree-11 curves in 3-D, their position, acceleration and velocity
    finely sampled (``(5, T·FINE+1, 3)`` each)."""
    rng = np.random.default_rng(7)
    cps = jnp.asarray(rng.normal(scale=1.5, size=(5, 12, 3)))
    times = jnp.linspace(0.0, T_F, INTERVALS * FINE + 1)
    flat = jax.vmap(lambda k: bezier.evaluate(k, times, T_F, 2))(cps)
    return cps, np.asarray(flat[:, 0]), np.asarray(flat[:, 2]), np.asarray(flat[:, 1])


def test_intervals_map_to_the_pieces_they_overlap():
    first, last = interval_pieces(12, 8)
    for j in range(12):
        lo, hi = j / 12, (j + 1) / 12
        touched = [p for p in range(8) if p / 8 < hi and (p + 1) / 8 > lo]
        assert (first[j], last[j]) == (touched[0], touched[-1])


def test_the_bounds_hold_between_the_samples(curves):
    cps, pos, acc, vel = curves
    cyl = Cylinder((0.3, -0.2), 0.6, clearance=0.1)
    box = Box((0.5, 0.0, 0.2), (0.4, 0.3, 0.5), clearance=0.2)
    mass = 0.7
    for k, p, a, v in zip(cps, pos, acc, vel, strict=True):
        rows = {
            "cylinder": (
                cyl.radius + cyl.clearance - np.linalg.norm(p[:, :2] - cyl.center_xy, axis=1)
            ),
        }
        q = np.abs(p - box.center) - box.half_extents
        sd = np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)
        rows["box"] = box.clearance - sd
        thrust = mass * np.linalg.norm(a + [0.0, 0.0, 9.81], axis=1)
        rows["low thrust"], rows["high thrust"] = 4.0 - thrust, thrust - 9.0
        speed = np.linalg.norm(v[:, :2], axis=1)
        rows["low speed"], rows["high speed"] = 1.0 - speed, speed - 3.0
        x = a + [0.0, 0.0, 9.81]
        rows["tilt"] = np.cos(0.4) - x[:, 2] / np.linalg.norm(x, axis=1)
        bounds = {
            "cylinder": distance_row_bounds(
                jnp.asarray(rows["cylinder"][::FINE]), k, T_F, (0, 1), cyl.radius + cyl.clearance
            ),
            "box": distance_row_bounds(
                jnp.asarray(rows["box"][::FINE]), k, T_F, (0, 1, 2), box.clearance
            ),
            "low thrust": distance_row_bounds(
                jnp.asarray(rows["low thrust"][::FINE]), k, T_F, (0, 1, 2), 4.0 / mass, 2, mass
            ),
            "high thrust": distance_row_bounds(
                jnp.asarray(rows["high thrust"][::FINE]),
                k,
                T_F,
                (0, 1, 2),
                0.0,
                2,
                mass,
                inside=False,
            ),
            "low speed": distance_row_bounds(
                jnp.asarray(rows["low speed"][::FINE]), k, T_F, (0, 1), 1.0, 1
            ),
            "high speed": distance_row_bounds(
                jnp.asarray(rows["high speed"][::FINE]), k, T_F, (0, 1), 0.0, 1, 1.0, False
            ),
            "tilt": tilt_row_bounds(
                jnp.asarray(rows["tilt"][::FINE]), k, T_F, (0, 1, 2), 9.81, 0.4
            ),
        }
        for name, values in rows.items():
            bound, true = np.asarray(bounds[name]), _between(values)
            assert np.all(bound >= true - 1e-12), name
            assert np.all(bound >= np.maximum(values[::FINE][:-1], values[::FINE][1:]) - 1e-12)


def test_a_converged_plan_keeps_out_of_the_disc_at_every_t():
    # the lane change around a disc whose plan, checked on the dense grid's samples
    # only, entered the disc by 6.5e-4 m between them
    obstacle = parity.Obstacle((40.0, 1.0), 2.5)
    traj = parity.solve_with_ovs_jax(obstacle=obstacle)
    assert int(traj.info.status) == SolverStatus.CONVERGED
    assert float(traj.info.max_violation) == 0.0
    _, flat = parity.ovs_jax_inputs(traj, np.linspace(0.0, parity.LANE_CHANGE.t_f, 40_001))
    assert parity.obstacle_violation(flat[:, 0], obstacle) == 0.0


def test_the_cars_steering_bound_stays_checked_on_the_grid():
    """The car's steering rows have no bound between the samples: its ControlBounds
    keeps the grid's check unless a speed range is set."""
    car = parity.lane_change_arguments()[1]["vehicle"]
    g = jnp.zeros((11, 2))
    cps = jnp.zeros((10, 2))
    assert ControlBounds(steering=0.5).interval_bounds(g, cps, 1.0, car) is None
    both = ControlBounds(speed=(0.0, 12.0), steering=0.5)
    assert both.interval_bounds(jnp.zeros((11, 4)), cps, 1.0, car).shape == (10, 4)
