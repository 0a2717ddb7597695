"""The moving target's constant-turn Kalman filter (ovs_jax.perception.target_filter)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ovs_jax.perception.target_filter import (
    ConstantTurnFilter,
    TargetEstimate,
    constant_turn_motion,
    world_pose_of_target,
)

DT = 0.1  # [s] the re-plan period


def _truth(v, w, steps):
    """A target at speed v [m/s] and yaw rate w [rad/s] from the origin, heading +x."""
    states = [np.array([0.0, 0.0, 0.0, v, w])]
    for _ in range(steps):
        states.append(np.asarray(constant_turn_motion(jnp.asarray(states[-1]), DT)))
    return np.stack(states)


@pytest.fixture(scope="module")
def track():
    """A filter run over 100 noisy poses of a target turning at 0.2 rad/s, 1 m/s."""
    filt = ConstantTurnFilter()
    truth = _truth(1.0, 0.2, 100)
    rng = np.random.default_rng(0)
    noise = rng.normal(size=(len(truth), 3)) * [0.05, 0.05, 0.03]
    z = truth[:, :3] + noise

    @jax.jit
    def step(est, zk):
        return filt.update(filt.predict(est, DT), zk)

    est = filt.initial(z[0])
    out = [est]
    for zk in z[1:]:
        est = step(est, zk)
        out.append(est)
    return filt, truth, z, out


def test_the_motion_is_the_exact_turn_and_the_straight_line_at_zero_yaw_rate():
    m = jnp.array([1.0, 2.0, 0.3, 2.0, 0.5])
    r = 2.0 / 0.5  # radius of the turn
    centre = np.array([1.0, 2.0]) + r * np.array([-np.sin(0.3), np.cos(0.3)])
    out = np.asarray(constant_turn_motion(m, 0.7))
    assert np.linalg.norm(out[:2] - centre) == pytest.approx(r, rel=1e-12)
    assert out[2] == pytest.approx(0.3 + 0.5 * 0.7)
    straight = np.asarray(constant_turn_motion(m.at[4].set(0.0), 0.7))
    np.testing.assert_allclose(straight[:2], [1.0 + 1.4 * np.cos(0.3), 2.0 + 1.4 * np.sin(0.3)])
    jac = jax.jacfwd(constant_turn_motion)(m.at[4].set(0.0), 0.7)
    assert np.all(np.isfinite(np.asarray(jac)))  # no division by the yaw rate
    assert float(jac[0, 4]) == pytest.approx(-0.5 * 2.0 * 0.7**2 * np.sin(0.3))


def test_the_filter_recovers_speed_and_yaw_rate_of_a_turning_target(track):
    filt, truth, z, out = track
    final = out[-1]
    # over the last five seconds: errors within three of the filter's own standard
    # deviations at every step, and small (speed 1 m/s, yaw rate 0.2 rad/s)
    err = np.array([np.asarray(e.mean) - t for e, t in zip(out[50:], truth[50:], strict=True)])
    sd = np.array([np.sqrt(np.diag(np.asarray(e.cov))) for e in out[50:]])
    assert np.all(np.abs(err) <= 3.0 * sd)
    rms = np.sqrt(np.mean(err**2, axis=0))
    assert np.hypot(rms[0], rms[1]) < 0.04 and rms[3] < 0.06 and rms[4] < 0.05
    # the filtered positions beat the raw measurements over the last half
    means = np.array([np.asarray(e.mean) for e in out])
    filt_err = np.linalg.norm(means[:, :2] - truth[:, :2], axis=1)
    raw_err = np.linalg.norm(z[:, :2] - truth[:, :2], axis=1)
    assert np.mean(filt_err[50:]) < 0.8 * np.mean(raw_err[50:])
    for e in out:
        cov = np.asarray(e.cov)
        np.testing.assert_allclose(cov, cov.T, atol=1e-15)
        assert np.linalg.eigvalsh(cov).min() > 0.0
    # one second ahead: the predicted pose of the true turn, within a few centimetres
    position, yaw, velocity, yaw_rate = ConstantTurnFilter.predicted_motion(final, 1.0)
    ahead = np.asarray(constant_turn_motion(jnp.asarray(truth[-1]), 1.0))
    assert np.linalg.norm(np.asarray(position) - ahead[:2]) < 0.1
    np.testing.assert_allclose(
        np.asarray(velocity), [np.cos(ahead[2]), np.sin(ahead[2])], atol=0.08
    )


def test_a_frame_without_a_pose_only_predicts(track):
    filt, truth, z, out = track
    est = out[10]
    pred = filt.predict(est, DT)
    kept = filt.update(pred, z[11], valid=False)
    np.testing.assert_array_equal(kept.mean, pred.mean)
    assert np.trace(np.asarray(pred.cov)) > np.trace(np.asarray(est.cov))


def test_a_batch_of_targets_equals_one_at_a_time():
    filt = ConstantTurnFilter()
    rng = np.random.default_rng(1)
    z0 = rng.normal(size=(4, 3))
    z1 = z0 + 0.1
    batch = filt.update(filt.predict(filt.initial(z0), DT), z1, valid=jnp.array([1, 0, 1, 1], bool))
    for i in range(4):
        one = filt.update(filt.predict(filt.initial(z0[i]), DT), z1[i], valid=i != 1)
        np.testing.assert_allclose(batch.mean[i], one.mean, atol=1e-12)
        np.testing.assert_allclose(batch.cov[i], one.cov, atol=1e-12)


def test_the_world_pose_composes_the_vehicles_yaw():
    vehicle, target = jnp.array([1.0, 2.0, 3.0]), jnp.array([1.0, 0.0, -3.0])
    p = world_pose_of_target(vehicle, np.pi / 2, target, 0.1)
    np.testing.assert_allclose(np.asarray(p), [1.0, 3.0, np.pi / 2 + 0.1], atol=1e-12)


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda f: ConstantTurnFilter(position_std=-1.0), "position_std"),
        (lambda f: ConstantTurnFilter(yaw_std=float("nan")), "yaw_std"),
        (lambda f: f.initial(np.zeros(2)), "measurement must have shape"),
        (lambda f: f.initial(np.array([0.0, np.nan, 0.0])), "measurement contains non-finite"),
        (lambda f: f.predict(f.initial(np.zeros(3)), -0.1), "dt"),
        (lambda f: f.update(f.initial(np.zeros(3)), np.zeros(5)), "measurement must have shape"),
        (lambda f: f.predict((np.zeros(5), np.eye(5)), 0.1), "TargetEstimate"),
    ],
)
def test_bad_input_is_refused_with_the_field_named(call, message):
    with pytest.raises((ValueError, TypeError), match=message):
        call(ConstantTurnFilter())


def test_estimate_type_is_a_pytree():
    est = TargetEstimate(jnp.zeros(5), jnp.eye(5))
    assert len(jax.tree_util.tree_leaves(est)) == 2
