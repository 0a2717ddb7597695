"""Plans to a moving goal (ovs_jax.planning.moving_goal): the target's rigid motion,
the non-rest end boundary, and gradients with respect to the predicted motion."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from problems import SMALL_DIFFERENTIABLE, START, facade_features

import ovs_jax as ov
from ovs_jax.experiments.scenarios import with_image_weight
from ovs_jax.geometry.rotations import yaw_rotation
from ovs_jax.perception.target_filter import constant_turn_motion
from ovs_jax.planning import FieldOfView
from ovs_jax.planning.moving_goal import TargetMotion, goal_pose_derivatives, rigid_motion

GOAL = ov.HoverGoal(np.array([8.0, 2.0, 2.0]), 0.0)
T_F = 3.6


def motion(speed=2.0, yaw_rate=0.0):
    return TargetMotion(
        jnp.array([9.0, 2.0, 0.0]), jnp.asarray(0.3), jnp.asarray(speed), jnp.asarray(yaw_rate)
    )


def test_rigid_motion_is_the_constant_turn():
    """The reference point follows the filter's exact constant turn, an attached point
    turns with it, and the goal's derivatives are those of its path (central FD)."""
    m = motion(1.5, 0.4)
    for t in (0.0, 0.7, 2.5):
        rotation, offset = rigid_motion(m, t)
        mean = jnp.array([9.0, 2.0, 0.3, 1.5, 0.4])
        want = constant_turn_motion(mean, t)
        np.testing.assert_allclose(rotation @ m.center + offset, [*want[:2], 0.0], atol=1e-12)
        np.testing.assert_allclose(rotation, yaw_rotation(0.4 * t), atol=1e-15)
    d = goal_pose_derivatives(m, GOAL.position, GOAL.yaw, 1.3, 3)
    h = 1e-4
    fd = (
        goal_pose_derivatives(m, GOAL.position, GOAL.yaw, 1.3 + h, 0)[0]
        - goal_pose_derivatives(m, GOAL.position, GOAL.yaw, 1.3 - h, 0)[0]
    ) / (2 * h)
    np.testing.assert_allclose(d[1], fd, atol=1e-7)
    np.testing.assert_allclose(d[1, 3], 0.4)  # yaw rate
    straight = goal_pose_derivatives(motion(2.0), GOAL.position, GOAL.yaw, 1.0, 2)
    np.testing.assert_allclose(straight[1, :3], [2 * np.cos(0.3), 2 * np.sin(0.3), 0.0])
    np.testing.assert_allclose(straight[2], 0.0, atol=1e-12)


@pytest.fixture(scope="module")
def small_features():
    return facade_features(20)


def moving_plan(features, camera, speed, yaw_rate, **kwargs):
    """The small plan from START to GOAL over T_F with the goal on ``motion``."""
    pts, pix = features
    return ov.optimize_trajectory(
        START,
        GOAL,
        pts,
        pix,
        camera,
        T_F,
        target_motion=motion(speed, yaw_rate),
        **SMALL_DIFFERENTIABLE,
        **kwargs,
    )


@pytest.fixture(scope="module")
def plan_fn(small_features, camera):
    return jax.jit(lambda speed, yaw_rate: moving_plan(small_features, camera, speed, yaw_rate))


@pytest.mark.parametrize("yaw_rate", [0.0, 0.3])
def test_plan_meets_the_moving_goal(plan_fn, yaw_rate):
    """The plan ends where the motion carries the goal at t_f, with its velocity and yaw
    rate (the boundary conditions, exact), and its features ride with the target (on
    the straight road the plan's image error at the end is the goal pose's: zero)."""
    traj = plan_fn(jnp.asarray(2.0), jnp.asarray(yaw_rate))
    assert int(traj.info.status) == ov.SolverStatus.CONVERGED
    want = goal_pose_derivatives(motion(2.0, yaw_rate), GOAL.position, GOAL.yaw, T_F, 1)
    np.testing.assert_allclose(traj.position[-1], want[0, :3], atol=1e-8)
    np.testing.assert_allclose(traj.velocity[-1], want[1, :3], atol=1e-8)
    omega_world = traj.rotation[-1] @ traj.angular_velocity[-1]
    np.testing.assert_allclose(omega_world, [0.0, 0.0, yaw_rate], atol=1e-8)
    if yaw_rate == 0.0:  # level at the end: the goal image's pose exactly
        assert float(traj.image_error[-1]) < 1e-6
    else:  # banked into the turn (its centripetal acceleration): the view rolls a little
        assert float(traj.image_error[-1]) < 20.0
    # a target at rest gives the static plan
    rest = plan_fn(jnp.asarray(0.0), jnp.asarray(0.0))
    np.testing.assert_allclose(rest.position[-1], [8.0, 2.0, 2.0], atol=1e-9)


def test_gradient_wrt_predicted_velocity_matches_fd(small_features, camera):
    """``jax.grad`` of the plan's image error with respect to the target's predicted
    speed and yaw rate, through the solve (implicit rule), against central
    differences of polished solves: within 1e-4 relative."""

    def loss(speed, yaw_rate):
        t = moving_plan(small_features, camera, speed, yaw_rate, polish_iterations=2)
        return 1e-4 * jnp.mean(t.image_error**2) + jnp.mean(t.thrust**2)

    vg = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))
    x0 = (2.0, 0.1)
    _, grads = vg(*map(jnp.asarray, x0))
    for i, step in enumerate((1e-4, 1e-4)):
        up, down = list(x0), list(x0)
        up[i] += step
        down[i] -= step
        fd = (float(vg(*map(jnp.asarray, up))[0]) - float(vg(*map(jnp.asarray, down))[0])) / (
            2 * step
        )
        assert float(grads[i]) == pytest.approx(fd, rel=1e-4), i
    assert float(grads[0]) > 0  # a faster target costs more thrust to meet


def test_bad_target_motion(small_features, camera):
    pts, pix = small_features
    args = (START, GOAL, pts, pix, camera, T_F)
    bad = TargetMotion(jnp.zeros(3), 0.0, jnp.nan, 0.0)
    with pytest.raises(ValueError, match="target_motion.speed"):
        ov.optimize_trajectory(*args, target_motion=bad, **SMALL_DIFFERENTIABLE)
    with pytest.raises(TypeError, match="TargetMotion"):
        ov.optimize_trajectory(*args, target_motion=(1.0, 2.0), **SMALL_DIFFERENTIABLE)


def test_field_of_view_rides_with_the_target(small_features, camera):
    """FieldOfView on a moving target's plan reads the features where the motion
    carries them at each sample and grid time: the plan keeps 10 of them 10 px inside
    the image on a fine grid (recomputed here with the features moved), where the
    unconstrained plan loses them by over 100 px; read where they were at the start,
    the same plan would violate it."""
    from ovs_jax.planning import bezier as bz
    from ovs_jax.planning.augmented import constraint_sample
    from ovs_jax.planning.problem import Features
    from ovs_jax.vehicles.defaults import default_vehicle

    pts, pix = small_features
    vehicle = default_vehicle()
    weights = with_image_weight(vehicle.default_weights(), 0.0)
    fov = FieldOfView(10.0, min_features=10)
    m = motion(1.0, 0.3)
    free = moving_plan(small_features, camera, 1.0, 0.3, weights=weights)
    plan = moving_plan(small_features, camera, 1.0, 0.3, weights=weights, constraints=(fov,))
    assert int(plan.info.status) == 0 and float(plan.info.max_violation) <= 1e-6
    view = type("View", (), {})()  # what constraint_sample reads of a problem
    view.vehicle, view.camera = vehicle, camera
    view.features = Features(jnp.asarray(pts), jnp.asarray(pix), jnp.ones(len(pts)))
    times = np.linspace(0.0, T_F, 145)[1:]

    def kth_slack(traj, moved):
        flats = bz.evaluate(traj.control_points, jnp.asarray(times), T_F, vehicle.flat_order)
        flats = jnp.moveaxis(flats, 0, 1)

        def slacks(flat, t):  # (M,) at one grid time
            return fov.slacks(constraint_sample(view, flat, rigid_motion(m, t) if moved else None))

        s = np.sort(np.asarray(jax.jit(jax.vmap(slacks))(flats, jnp.asarray(times))), axis=1)
        return float(s[:, ::-1][:, 9].min())  # the 10th largest slack, worst over the grid

    assert kth_slack(free, True) < -100.0
    assert kth_slack(plan, True) >= -1e-3
    assert kth_slack(plan, False) < -10.0
