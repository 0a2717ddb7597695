import jax
import jax.numpy as jnp
import numpy as np
import pytest
from problems import GOAL, START, T_F, facade_features

import ovs_jax as ov
from ovs_jax.planning import optimize as opt
from ovs_jax.vehicles import quadrotor as qr


@pytest.fixture(scope="module")
def features():
    return facade_features(100)


@pytest.fixture(scope="module")
def plans(features, camera):
    pts, pix = features
    ovs = ov.optimize_trajectory(START, GOAL, pts, pix, camera, T_F)
    pbvs = ov.optimize_trajectory(START, GOAL, pts, pix, camera, T_F, weights=ov.Weights.pbvs())
    return ovs, pbvs


def _effort(traj, weights):
    u = traj.controls - weights.control_reference
    h = float(traj.t_f) / (traj.times.shape[0] - 1)
    return float(h * jnp.sum(u * u * weights.control))


def test_ovs_keeps_features_closer_than_pbvs(plans):
    ovs, pbvs = plans
    for t in (ovs, pbvs):
        assert int(t.info.status) == ov.SolverStatus.CONVERGED
        assert float(t.info.cost) <= float(t.info.initial_cost)
    assert float(ovs.image_error.mean()) < float(pbvs.image_error.mean())
    assert float(ovs.image_error.max()) < float(pbvs.image_error.max())
    assert _effort(pbvs, ov.Weights()) < _effort(ovs, ov.Weights())


@pytest.mark.parametrize("which", [0, 1])
def test_plans_meet_boundary_conditions_exactly(plans, which, quadrotor):
    t = plans[which]
    np.testing.assert_allclose(t.position[0], START.position, atol=1e-9)
    np.testing.assert_allclose(t.position[-1], GOAL.position, atol=1e-9)
    for arr in (t.velocity[0], t.velocity[-1], t.angular_velocity[0], t.angular_velocity[-1]):
        np.testing.assert_allclose(arr, 0.0, atol=1e-9)
    np.testing.assert_allclose(t.rotation[0], np.eye(3), atol=1e-9)
    np.testing.assert_allclose(t.rotation[-1], ov.geometry.yaw_rotation(GOAL.yaw), atol=1e-9)
    np.testing.assert_allclose(t.thrust[jnp.array([0, -1])], quadrotor.mass * 9.81, rtol=1e-9)


@pytest.mark.parametrize("which", [0, 1])
def test_planned_controls_reproduce_planned_states(plans, which, quadrotor):
    t = plans[which]
    dt = 0.002
    steps = int(round(T_F / dt))
    times = jnp.arange(steps) * dt
    stage = jnp.stack([times, times + dt / 2, times + dt], 1).reshape(-1)
    _, u = t.at(stage)
    u = u.reshape(steps, 3, 4)
    flown = jax.jit(lambda u: qr.integrate(START, u, dt, quadrotor))(u)
    idx = np.arange(0, steps + 1, 25)
    ref, _ = t.at(idx * dt)
    # Open-loop over 3 s at 500 Hz: RK4 error only (it shrinks ~16x per halving of dt).
    np.testing.assert_allclose(flown.position[idx], ref.position, atol=2e-5)
    np.testing.assert_allclose(flown.velocity[idx], ref.velocity, atol=2e-5)
    np.testing.assert_allclose(flown.rotation[idx], ref.rotation, atol=2e-5)
    np.testing.assert_allclose(flown.angular_velocity[idx], ref.angular_velocity, atol=2e-5)
    assert float(t.thrust.min()) >= 1.0  # the thrust bound keeps it away from free fall
    # ... and .at() agrees with the stored samples.
    np.testing.assert_allclose(t.at(t.times)[0].position, t.position, atol=1e-12)


def _small(pts, pix, camera, t_f, **kw):
    return ov.optimize_trajectory(
        START,
        GOAL,
        pts[:20],
        pix[:20],
        camera,
        t_f,
        num_control_points=12,
        num_segments=16,
        max_iterations=30,
        **kw,
    )


def test_batched_sweep_equals_loop_and_does_not_recompile(features, camera):
    pts, pix = features
    speeds = jnp.array([4.0, 3.4, 2.8])
    batch = _small(pts, pix, camera, speeds)
    assert batch.position.shape == (3, 17, 3)
    for i, tf in enumerate(np.asarray(speeds)):
        one = _small(pts, pix, camera, float(tf))
        np.testing.assert_allclose(batch.position[i], one.position, atol=1e-8)
        np.testing.assert_allclose(batch.thrust[i], one.thrust, atol=1e-8)
        np.testing.assert_allclose(batch.image_error[i], one.image_error, atol=1e-8)
    # A second batched call with new data of the same shapes reuses the compiled code.
    misses = opt.compiled_solve.cache_info().misses
    _small(pts + 0.1, pix, camera, speeds * 1.1)
    assert opt.compiled_solve.cache_info().misses == misses
    problem, config, axes = opt.prepare(
        opt.PlanRequest(START, GOAL, pts[:20] + 0.1, pix[:20], camera, speeds * 1.1),
        opt.SolveSettings(num_control_points=12, num_segments=16, max_iterations=30),
    )
    layout = opt.pack_problem(problem, axes)[0]
    assert opt.compiled_solve(axes, config, layout)._cache_size() == 1


def test_warm_start_from_previous_plan_converges_fast(plans, features, camera):
    pts, pix = features
    ovs = plans[0]
    off = 0.1
    st, u = ovs.at(off)
    flat = ovs.flat_outputs(off)[0]
    s1 = jax.tree_util.tree_map(lambda a: a[0], st)
    tdot = 0.5 * jnp.dot(s1.rotation[:, 2], flat[3, :3])
    warm = ov.optimize_trajectory(
        s1,
        GOAL,
        pts,
        pix,
        camera,
        T_F - off,
        init=ovs,
        init_offset=off,
        start_derivatives=ov.vehicles.StartDerivatives(thrust=u[0, 3], thrust_rate=tdot),
        max_iterations=5,
    )
    # The cold start's cost, from the same problem's least-squares form (no solve to
    # compile: the structured solver starts a cold solve from exactly this cost).
    cold = ov.planning.least_squares.least_squares_problem(
        s1,
        GOAL,
        pts,
        pix,
        camera,
        T_F - off,
        start_derivatives=ov.vehicles.StartDerivatives(thrust=u[0, 3], thrust_rate=tdot),
    )
    cold_cost = ov.planning.least_squares.cost(cold.y0, cold.args)
    assert float(warm.info.initial_cost) < float(cold_cost)
    assert float(warm.info.cost) <= float(warm.info.initial_cost)
    np.testing.assert_allclose(warm.position[0], s1.position, atol=1e-9)


def test_bad_optimizer_input(features, camera):
    pts, pix = features
    with pytest.raises(ValueError, match="at least one feature"):
        ov.optimize_trajectory(START, GOAL, np.zeros((0, 3)), np.zeros((0, 2)), camera, T_F)
    with pytest.raises(ValueError, match="points_world"):
        ov.optimize_trajectory(START, GOAL, np.where(pts > 10, np.nan, pts), pix, camera, T_F)
    with pytest.raises(ValueError, match="goal.position equals"):
        ov.optimize_trajectory(START, ov.HoverGoal(START.position), pts, pix, camera, T_F)
    with pytest.raises(ValueError, match="t_f"):
        ov.optimize_trajectory(START, GOAL, pts, pix, camera, 0.0)
    with pytest.raises(ValueError, match="t_f"):
        ov.optimize_trajectory(START, GOAL, pts, pix, camera, -1.0)
    with pytest.raises(ValueError, match="goal_pixels"):
        ov.optimize_trajectory(START, GOAL, pts, pix[:, :1], camera, T_F)
    with pytest.raises(ValueError, match="num_control_points"):
        ov.optimize_trajectory(START, GOAL, pts, pix, camera, T_F, num_control_points=8)
    with pytest.raises(TypeError, match="start"):
        ov.optimize_trajectory(np.zeros(3), GOAL, pts, pix, camera, T_F)
    with pytest.raises(ValueError, match="Weights.image"):
        ov.Weights(image=-1.0)
    with pytest.raises(ValueError, match="Weights.control_reference must be finite"):
        ov.Weights(control_reference=np.array([0.0, np.nan, 0.0, 4.9]))


def test_pbvs_without_features_is_allowed(camera):
    t = ov.optimize_trajectory(
        START,
        GOAL,
        np.zeros((0, 3)),
        np.zeros((0, 2)),
        camera,
        T_F,
        weights=ov.Weights.pbvs(),
        num_control_points=12,
        num_segments=16,
    )
    assert int(t.info.status) == ov.SolverStatus.CONVERGED
    np.testing.assert_allclose(t.position[-1], GOAL.position, atol=1e-9)


def test_nonfinite_inside_jit_is_reported_not_returned_as_success(features, camera):
    pts, pix = features
    solve = jax.jit(
        lambda p: ov.optimize_trajectory(
            START, GOAL, p, pix[:20], camera, T_F, num_control_points=12, num_segments=16
        )
    )
    t = solve(jnp.asarray(pts[:20]).at[3, 0].set(jnp.nan))
    assert int(t.info.status) == ov.SolverStatus.NONFINITE
