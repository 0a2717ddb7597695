"""ENU↔NED and FLU↔FRD conversions (ovs_jax.robot.frames): known values, round trips,
and the attitude, heading and quaternion forms agreeing with each other."""

import jax
import numpy as np
import pytest

from ovs_jax.geometry.rotations import rotation_from_rpy, yaw_rotation
from ovs_jax.robot import frames

RNG = np.random.default_rng(0)


def _rotations(n):
    rpy = RNG.uniform(-np.pi, np.pi, (n, 3)) * np.array([0.5, 0.5, 1.0])
    return np.asarray(rotation_from_rpy(rpy[:, 0], rpy[:, 1], rpy[:, 2]))


def test_known_values():
    np.testing.assert_array_equal(frames.enu_to_ned([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])
    np.testing.assert_array_equal(frames.flu_to_frd([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0])
    # facing north in ENU (heading π/2) is NED yaw 0; facing east is NED yaw π/2
    assert float(frames.yaw_to_ned(np.pi / 2)) == pytest.approx(0.0)
    assert float(frames.yaw_to_ned(0.0)) == pytest.approx(np.pi / 2)
    # level and heading north: body x is north, body y (left) is west, z up
    r = frames.attitude_to_ned_frd(np.asarray(yaw_rotation(np.pi / 2)))
    np.testing.assert_allclose(r, np.eye(3), atol=1e-15)


def test_round_trips_and_batches():
    v = RNG.normal(size=(5, 3))
    np.testing.assert_array_equal(frames.ned_to_enu(frames.enu_to_ned(v)), v)
    np.testing.assert_array_equal(frames.frd_to_flu(frames.flu_to_frd(v)), v)
    r = _rotations(6)
    back = frames.attitude_from_ned_frd(frames.attitude_to_ned_frd(r))
    np.testing.assert_allclose(back, r, atol=1e-15)
    yaw = RNG.uniform(-np.pi, np.pi, 7)
    np.testing.assert_allclose(
        np.cos(frames.yaw_from_ned(frames.yaw_to_ned(yaw)) - yaw), 1.0, atol=1e-12
    )


def test_attitude_heading_and_vectors_agree():
    """A body vector mapped to the world then to NED equals the same vector mapped to
    FRD then by the NED attitude; the NED attitude of a level heading is its NED yaw."""
    r = _rotations(8)
    b = RNG.normal(size=(8, 3))
    world_ned = frames.enu_to_ned(np.einsum("nij,nj->ni", r, b))
    via_frd = np.einsum("nij,nj->ni", frames.attitude_to_ned_frd(r), frames.flu_to_frd(b))
    np.testing.assert_allclose(world_ned, via_frd, atol=1e-12)
    psi = RNG.uniform(-np.pi, np.pi, 8)
    ned = np.asarray(frames.attitude_to_ned_frd(np.asarray(yaw_rotation(psi))))
    np.testing.assert_allclose(
        np.arctan2(ned[:, 1, 0], ned[:, 0, 0]), frames.yaw_to_ned(psi), atol=1e-12
    )
    assert np.allclose(np.linalg.det(ned), 1.0)


def test_quaternions_round_trip_every_branch_and_jit():
    r = np.concatenate([_rotations(50), np.diag([1.0, -1.0, -1.0])[None]])  # π about x
    q = frames.quaternion_from_rotation(r)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-12)
    assert np.all(np.asarray(q)[:, 0] >= 0)
    np.testing.assert_allclose(frames.rotation_from_quaternion(q), r, atol=1e-12)
    jitted = jax.jit(frames.quaternion_from_rotation)(r)
    np.testing.assert_allclose(jitted, q, atol=1e-15)
    # the identity, and a quarter turn about z
    np.testing.assert_allclose(frames.quaternion_from_rotation(np.eye(3)), [1, 0, 0, 0])
    quarter = frames.quaternion_from_rotation(np.asarray(yaw_rotation(np.pi / 2)))
    np.testing.assert_allclose(quarter, [np.sqrt(0.5), 0, 0, np.sqrt(0.5)], atol=1e-12)


def test_bad_input_is_one_line():
    with pytest.raises(ValueError, match="v"):
        frames.enu_to_ned([1.0, 2.0])
    with pytest.raises(ValueError, match="rotation"):
        frames.attitude_to_ned_frd(np.eye(4))
    with pytest.raises(ValueError, match="zero quaternion"):
        frames.rotation_from_quaternion([0.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="quaternion"):
        frames.rotation_from_quaternion([1.0, float("nan"), 0.0, 0.0])
