"""The quadrotor as a flat vehicle (ovs_jax.vehicles.quadrotor.vehicle): the protocol,
its parameters' checks, and the start derivatives that continue a plan."""

import jax.numpy as jnp
import numpy as np
import pytest

import ovs_jax as ov
from ovs_jax.planning import bezier as bz
from ovs_jax.vehicles import quadrotor as qr

DT = 0.002


def test_quadrotor_implements_the_flat_vehicle_protocol(quadrotor):
    assert isinstance(quadrotor, ov.vehicles.FlatVehicle)
    assert (quadrotor.flat_dim, quadrotor.boundary_order, quadrotor.flat_order) == (4, 3, 4)
    structure = quadrotor.cost_structure
    assert len(structure.diagonal_index) == len(structure.diagonal_rows)
    # The image term's entries and the nonlinear rows' entries lie in a flat sample.
    n = (quadrotor.flat_order + 1) * quadrotor.flat_dim
    for index in (quadrotor.pose_index, structure.dynamic_index, structure.diagonal_index):
        assert np.all((0 <= index) & (index < n))
    assert not set(structure.dynamic_index) & set(structure.diagonal_index)


def test_start_from_plan_reproduces_the_plan_boundary(quadrotor):
    """start_boundary(state at t, start_from_plan(flat at t)) gives back the plan's flat
    derivatives 0..3 at t: a re-plan starts exactly where the flown plan is."""
    rng = np.random.default_rng(2)
    k = rng.normal(size=(9, 4)) * np.array([1.0, 1.0, 0.3, 0.5])
    k[:, 2] += 2.0
    flat = jnp.moveaxis(bz.evaluate(jnp.asarray(k), jnp.array([0.7]), 2.0, 4), 0, 1)[0]
    state, _ = quadrotor.flat_to_state_and_controls(flat)
    start = quadrotor.start_from_plan(flat[:4])
    np.testing.assert_allclose(quadrotor.start_boundary(state, start), flat[:4], atol=1e-10)
    # The goal boundary unwraps the heading to within π of the start's.
    goal = quadrotor.goal_boundary(jnp.array([8.0, 2.0, 2.0]), 2 * np.pi + 0.1, flat[0])
    assert abs(float(goal.flat[0, 3]) - float(flat[0, 3])) <= np.pi
    np.testing.assert_allclose(goal.rotation, ov.geometry.yaw_rotation(goal.flat[0, 3]))


def test_bad_quadrotor_input(quadrotor):
    with pytest.raises(ValueError, match="mass"):
        ov.Quadrotor(mass=0.0)
    with pytest.raises(ValueError, match="inertia"):
        ov.Quadrotor(inertia=np.array([1e-3, -1e-3, 1e-3]))
    with pytest.raises(ValueError, match="inertia"):
        ov.Quadrotor(inertia=np.ones((2, 2)))
    with pytest.raises(ValueError, match="flat"):
        qr.flat_to_state_and_controls(np.zeros((5, 3)), quadrotor)
    with pytest.raises(ValueError, match="non-finite"):
        qr.flat_to_state_and_controls(np.full((5, 4), np.nan), quadrotor)
    with pytest.raises(ValueError, match="State.position"):
        ov.State(np.zeros(2), np.zeros(3), np.eye(3), np.zeros(3))
    s0 = ov.State.at_rest([0.0, 0.0, 1.0])
    with pytest.raises(ValueError, match="controls"):
        qr.integrate(s0, np.zeros((10, 3)), DT, quadrotor)
    with pytest.raises(ValueError, match="dt"):
        qr.integrate(s0, np.zeros((10, 4)), -DT, quadrotor)
    with pytest.raises(ValueError, match="key"):
        qr.integrate(s0, np.zeros((10, 4)), DT, quadrotor, force_noise_std=1.0)
    bad = s0.replace(rotation=2 * np.eye(3))
    with pytest.raises(ValueError, match="state0.rotation"):
        qr.integrate(bad, np.zeros((10, 4)), DT, quadrotor)


def test_body_pose_jacobian_matches_autodiff_of_the_body_pose(quadrotor):
    """The quadrotor's hand-placed pose Jacobian against the protocol's generic one
    (forward-mode autodiff of ``body_pose``), at a tilted, turning sample."""
    pose = jnp.array([1.0, -2.0, 3.0, 2.5, -1.0, 4.0, 0.7])
    mine = quadrotor.body_pose_jacobian(pose)
    generic = ov.vehicles.protocol.body_pose_jacobian(quadrotor, pose)
    for a, b in zip(mine, generic, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-14)
    assert float(jnp.abs(mine[1][:, 3:]).max()) > 0.05  # the attitude does depend on ÿ, γ
