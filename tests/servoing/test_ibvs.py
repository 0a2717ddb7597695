"""The IBVS baseline's law (ovs_jax.servoing.ibvs): the interaction matrix against a
finite difference of the projection, convergence of a kinematic camera, saturation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ovs_jax as ov
from ovs_jax.geometry.camera import project_points
from ovs_jax.geometry.rotations import rotation_from_rpy, yaw_rotation
from ovs_jax.servoing import (
    IBVSGains,
    IBVSLimits,
    ibvs_command,
    interaction_matrix,
    normalized_goal_features,
    virtual_features,
)

RNG = np.random.default_rng(7)
POINTS = np.column_stack(
    [RNG.uniform(10.0, 13.0, 30), RNG.uniform(-1.5, 2.5, 30), RNG.uniform(1.0, 3.0, 30)]
)
ROLL, PITCH = 0.15, -0.2  # the body's tilt, which the virtual camera removes


def _features(camera, position, yaw, roll=ROLL, pitch=PITCH):
    r = rotation_from_rpy(roll, pitch, yaw)
    proj = project_points(camera, jnp.asarray(POINTS), jnp.asarray(position), r)
    return virtual_features(camera, proj.pixels, proj.depth, r)


def test_interaction_matrix_matches_a_finite_difference_of_the_projection(camera):
    """ṡ = L (v_G, r) for a body translating with v_G in its gravity-aligned frame and
    yawing at r, whatever its roll and pitch (mount pitched 10° to test R_BC too)."""
    cam = camera.replace(pitch=np.radians(10.0))
    p0, yaw0 = np.array([0.3, -0.2, 2.0]), 0.4
    v_g, rate = np.array([0.7, -0.3, 0.2]), 0.5
    s, z = _features(cam, p0, yaw0)
    lmat = interaction_matrix(s, z, cam.body_to_camera)
    predicted = lmat @ jnp.concatenate([v_g, jnp.array([rate])])

    def at(h):  # the features after h seconds of the motion (roll and pitch held)
        return _features(cam, p0 + _integrated_shift(yaw0, rate, h, v_g), yaw0 + rate * h)[0]

    h = 1e-5
    fd = (at(h) - at(-h)) / (2 * h)
    np.testing.assert_allclose(predicted, fd, rtol=1e-6, atol=1e-8)


def _integrated_shift(yaw0, rate, h, v_g):
    """∫₀ʰ Rz(ψ₀ + r t) v_G dt by Simpson's rule on a fine grid (exact to ~h⁵)."""
    t = np.linspace(0.0, h, 9)
    vals = np.stack([np.asarray(yaw_rotation(yaw0 + rate * ti)) @ v_g for ti in t])
    w = np.array([1, 4, 2, 4, 2, 4, 2, 4, 1]) * (t[1] - t[0]) / 3.0
    return w @ vals


@pytest.fixture(scope="module")
def kinematic_run(camera):
    """A kinematic camera body (p, ψ integrated from the command, tilted as it goes)
    servoed from an offset start to the goal view."""
    goal_p, goal_yaw = np.array([7.0, 1.0, 2.0]), 0.1
    goal_proj = project_points(
        camera, jnp.asarray(POINTS), jnp.asarray(goal_p), yaw_rotation(goal_yaw)
    )
    s_goal = normalized_goal_features(camera, goal_proj.pixels)
    limits = IBVSLimits(*(jnp.asarray(x) for x in (1.5, 2.0, 5.0, 1.0, 5.0)))
    gains = IBVSGains()
    mask = jnp.ones(len(POINTS), bool)

    @jax.jit
    def run(p, yaw):
        def step(carry, i):
            p, yaw = carry
            tilt = 0.1 * jnp.sin(0.3 * i)  # roll/pitch the virtual camera must ignore
            r = rotation_from_rpy(tilt, -tilt, yaw)
            proj = project_points(camera, jnp.asarray(POINTS), p, r)
            s, z = virtual_features(camera, proj.pixels, proj.depth, r)
            v_g, rate = ibvs_command(s, z, s_goal, mask, camera.body_to_camera, limits, gains)
            dt = 0.02
            return (p + dt * yaw_rotation(yaw) @ v_g, yaw + dt * rate), jnp.linalg.norm(v_g)

        return jax.lax.scan(step, (p, yaw), jnp.arange(600))

    (p, yaw), speeds = run(jnp.array([5.5, 1.6, 2.3]), jnp.asarray(-0.15))
    return p, yaw, speeds, goal_p, goal_yaw, limits


def test_a_kinematic_camera_converges_to_the_goal_view(kinematic_run):
    p, yaw, speeds, goal_p, goal_yaw, limits = kinematic_run
    np.testing.assert_allclose(p, goal_p, atol=1e-3)
    assert abs(float(yaw) - goal_yaw) < 1e-3
    assert float(speeds.max()) <= float(limits.max_speed) + 1e-9  # saturated, never above


def test_no_features_give_no_command(camera):
    s = jnp.zeros((4, 2))
    limits = IBVSGains().limits(3.0, 8.0, 0.1)
    v, r = ibvs_command(
        s, jnp.ones(4), s + 0.1, jnp.zeros(4, bool), camera.body_to_camera, limits, IBVSGains()
    )
    assert np.all(np.asarray(v) == 0) and float(r) == 0.0


def test_limits_match_the_septic_profile_of_the_same_final_time():
    lim = IBVSGains().limits(4.0, 8.0, 0.1)
    assert float(lim.max_speed) == pytest.approx(2.1875 * 8.0 / 4.0)
    assert float(lim.max_acceleration) == pytest.approx(7.513188 * 8.0 / 16.0)
    assert float(lim.gain) == pytest.approx(np.log(80.0) / 4.0)
    with pytest.raises(ValueError, match="speed_ratio"):
        IBVSGains(speed_ratio=0.0)


def test_ibvs_is_refused_for_the_car():
    sc = ov.Scenario.car()
    lm = ov.perception.Landmarks(np.ones((3, 3)), np.ones((3, 2)))
    with pytest.raises(ValueError, match="quadrotor"):
        ov.simulation.run_ideal_trials(sc, lm, [3.0], None, [0], controller="ibvs")
