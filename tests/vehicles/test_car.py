"""The kinematic car (ovs_jax.vehicles.car): flat maps against its dynamics, the
rest-to-rest boundary conditions, plans with and without the image term, the errors
for what a forward-driving car cannot do, and parity with python-control's flatsys."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ovs_jax as ov
from ovs_jax.experiments import parity
from ovs_jax.geometry.camera import project_points
from ovs_jax.geometry.rotations import yaw_rotation
from ovs_jax.vehicles.car import flatness as fl

CAR = ov.Car()
H = float(CAR.camera_height)
START = ov.State.at_rest([0.0, 0.0, H], 0.0)
GOAL = ov.HoverGoal(np.array([8.0, 2.0, H]), 0.0)
SMALL = dict(num_control_points=12, num_segments=16)


@pytest.fixture(scope="module")
def features(camera):
    rng = np.random.default_rng(0)
    pts = np.stack([np.full(20, 18.0), rng.uniform(-4, 8, 20), rng.uniform(0.0, 3.0, 20)], 1)
    pix = np.asarray(project_points(camera, pts, GOAL.position, yaw_rotation(0.0)).pixels)
    return pts, pix


def _curve(t):
    """A smooth forward path and its derivatives 0..3: ``(T, 4, 2)``."""
    x = [t + 0.2 * jnp.sin(t), 1 + 0.2 * jnp.cos(t), -0.2 * jnp.sin(t), -0.2 * jnp.cos(t)]
    y = [0.5 * jnp.sin(0.6 * t)]
    for k in range(1, 4):
        y.append(0.5 * 0.6**k * jnp.sin(0.6 * t + k * jnp.pi / 2))
    return jnp.stack([jnp.stack(x, -1), jnp.stack(y, -1)], -1)


def test_flat_controls_drive_the_bicycle_model_along_the_flat_path():
    """Integrating ẋ = v cos θ, ẏ = v sin θ, θ̇ = v tan φ / L with the controls of the
    flat map (RK4, 2 ms) follows the flat path to 1e-6 m over 4 s."""
    dt, n = 0.002, 2000
    t = dt * jnp.arange(2 * n + 1) / 2
    flat = _curve(t)
    state, u = CAR.flat_to_state_and_controls(flat)
    stages = jnp.stack([u[0:-1:2], u[1::2], u[2::2]], 1)
    x0 = jax.tree_util.tree_map(lambda a: a[0], state)

    @jax.jit
    def fly(x0, stages):
        return jax.lax.scan(lambda x, uk: (CAR.step(x, uk, dt), x.position), x0, stages)

    final, _ = fly(x0, stages)
    np.testing.assert_allclose(final.position[:2], flat[-1, 0], atol=1e-6)
    np.testing.assert_allclose(final.position[2], H)
    heading = fl.heading_from_rotation(final.rotation)
    assert float(heading) == pytest.approx(float(jnp.arctan2(flat[-1, 1, 1], flat[-1, 1, 0])))


def test_rest_boundary_fixes_heading_and_keeps_gradients_finite():
    """At rest the heading comes from p⃛ (leaving and arriving), the speed and steering
    are zero, and the gradients of the maps there are finite."""
    for heading in (0.3, -2.5):
        start = fl.rest_boundary(jnp.zeros(2), heading, 1.0, 0.3, 0.3, 3)
        goal = fl.rest_boundary(jnp.ones(2), heading, -1.0, 0.3, 0.3, 3)
        for rows in (start, goal):
            v, th, kappa, phi, rate = fl.flat_components(rows, CAR.wheelbase)
            assert (float(v), float(phi), float(rate)) == (0.0, 0.0, 0.0)
            assert float(th) == pytest.approx(heading)
        grads = jax.grad(lambda f: jnp.sum(jnp.stack(fl.flat_components(f, 0.5))))(start)
        assert np.all(np.isfinite(np.asarray(grads)))
    rows = CAR.start_boundary(ov.State.at_rest([1.0, 2.0, H], 0.7), CAR.default_start())
    np.testing.assert_allclose(rows, fl.rest_boundary(jnp.array([1.0, 2.0]), 0.7, 1.0, 0.3, 0.3, 3))


@pytest.fixture(scope="module")
def plans(features, camera):
    """OVS and PBVS plans of the car scenario, batched over the two weights."""
    pts, pix = features
    return {
        name: ov.optimize_trajectory(
            START, GOAL, pts, pix, camera, 4.0, vehicle=CAR, weights=w, **SMALL
        )
        for name, w in (("ovs", CAR.default_weights()), ("pbvs", ov.CarWeights.pbvs()))
    }


def test_car_plans_meet_the_rest_boundaries_within_the_steering_limit(plans):
    for name, plan in plans.items():
        assert int(plan.info.status) == ov.SolverStatus.CONVERGED, name
        np.testing.assert_allclose(plan.position[0], START.position, atol=1e-9)
        np.testing.assert_allclose(plan.position[-1], GOAL.position, atol=1e-9)
        speed, steering = np.asarray(plan.controls).T
        assert speed[0] == speed[-1] == 0.0
        assert np.all(speed[1:-1] > 0)  # forward all the way, no cusp
        assert np.abs(steering).max() < float(CAR.max_steering)
        np.testing.assert_allclose(plan.rotation[-1], np.asarray(yaw_rotation(0.0)), atol=1e-9)
    ovs, pbvs = (np.mean(np.asarray(plans[m].image_error)) for m in ("ovs", "pbvs"))
    assert ovs < pbvs  # the image term lowers the image error along the way


def test_what_a_forward_car_cannot_do_is_refused_or_flagged(features, camera):
    pts, pix = features
    behind = ov.HoverGoal(np.array([-4.0, 1.0, H]), 0.0)
    with pytest.raises(ValueError, match="reversing"):
        ov.optimize_trajectory(START, behind, pts, pix, camera, 4.0, vehicle=CAR, **SMALL)
    facing_back = ov.HoverGoal(np.array([8.0, 2.0, H]), np.pi)
    with pytest.raises(ValueError, match="reversing"):
        ov.optimize_trajectory(START, facing_back, pts, pix, camera, 4.0, vehicle=CAR, **SMALL)
    # A sideways step of 1.5 m over 1 m ahead needs turns tighter than the steering limit.
    step = ov.HoverGoal(np.array([1.0, 1.5, H]), 0.0)
    plan = ov.optimize_trajectory(
        START, step, pts, pix, camera, 4.0, vehicle=CAR, weights=ov.CarWeights.pbvs(), **SMALL
    )
    assert int(plan.info.status) == ov.SolverStatus.CONTROL_LIMITS
    for bad in (dict(max_steering=2.0), dict(wheelbase=0.0), dict(launch_jerk=-1.0)):
        with pytest.raises(ValueError, match="Car"):
            ov.Car(**bad)
    with pytest.raises(ValueError, match="arrival_speed"):
        ov.Car(boundary_order=2)


class _OneControlCar(ov.Car):
    """A vehicle whose flat map returns controls of the wrong shape."""

    def flat_to_state_and_controls(self, flat):
        state, controls = super().flat_to_state_and_controls(flat)
        return state, controls[..., :1]


def test_a_vehicle_whose_maps_return_wrong_shapes_is_named(features, camera):
    pts, pix = features
    with pytest.raises(ValueError, match=r"_OneControlCar.flat_to_state_and_controls .*\(2,\)"):
        ov.optimize_trajectory(START, GOAL, pts, pix, camera, 4.0, vehicle=_OneControlCar())


def test_gradients_flow_through_a_car_solve(features, camera):
    """d(mean plan speed²)/d(goal x) by implicit differentiation, against central
    differences of solves with the default settings (the compiled solve of the
    ``plans`` fixture)."""
    pts, pix = features

    def loss(goal_x):
        goal = ov.HoverGoal(jnp.stack([goal_x, 2.0, H]), 0.0)
        plan = ov.optimize_trajectory(
            START, goal, pts, pix, camera, 4.0, vehicle=CAR, weights=ov.CarWeights.pbvs(), **SMALL
        )
        return jnp.mean(plan.controls[:, 0] ** 2)

    grad = float(jax.grad(loss)(jnp.asarray(8.0)))
    fd = (loss(jnp.asarray(8.0 + 1e-3)) - loss(jnp.asarray(8.0 - 1e-3))) / 2e-3
    assert grad == pytest.approx(float(fd), rel=1e-3)
    assert grad > 0  # farther, faster


def test_lane_change_matches_python_control():
    """python-control's kinematic-car lane change (smaller basis and fewer time points
    than the benchmark, the same on both sides): the boundary conditions met to 1e-8
    and the input cost within 1 % of python-control's optimum, or lower."""
    pytest.importorskip("control")
    problem = parity.LaneChange(num_control_points=10, num_segments=16)
    times = np.linspace(0.0, problem.t_f, 801)
    ours = parity.solve_with_ovs_jax(problem)
    assert int(ours.info.status) == ov.SolverStatus.CONVERGED
    u_ours, flat = parity.ovs_jax_inputs(ours, times)
    assert parity.boundary_errors(flat[0], flat[-1], problem) < 1e-8
    theirs = parity.solve_with_python_control(problem)
    u_theirs = theirs.eval(times)[1].T
    cost_ours = parity.input_cost(u_ours, times, problem)
    cost_theirs = parity.input_cost(u_theirs, times, problem)
    assert cost_ours <= 1.01 * cost_theirs


def test_car_sweep_writes_the_sweep_files(tmp_path):
    """``--vehicle car`` (plan once and track, ideal: the cheapest closed loop): the
    street scene, the car's own final times and effort fields, the same files."""
    config = ov.SweepConfig(
        vehicle="car", fidelity="ideal", mode="track", final_times=(5.0,), methods=("ovs",)
    )
    assert ov.SweepConfig(vehicle="car").final_times == ov.experiments.sweep.CAR_FINAL_TIMES
    (row,) = ov.run_sweep(config, tmp_path, progress=False)
    for name in ("results.json", "table.md", "image_error.png", "trajectories.png"):
        assert (tmp_path / name).stat().st_size > 0
    assert not row["failed"] and row["final_position_error"] < 0.05
    assert row["rms_speed"] > 0 and 0 < row["rms_steering"] < float(CAR.max_steering)
    assert "Final position error" in (tmp_path / "table.md").read_text()
    with pytest.raises(ValueError, match="vehicle"):
        ov.SweepConfig(vehicle="boat")
