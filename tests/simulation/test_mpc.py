"""One MPC re-plan and one flown interval (ovs_jax.simulation.mpc)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from problems import facade_features

import ovs_jax as ov
from ovs_jax.simulation import Replanner, mpc


def test_warm_started_replans_continue_the_flown_plan():
    """Noise-free re-plans of the prepared re-planner along the flown plan: each warm
    start costs no more than the plan it continues (regression: the yaw
    acceleration/jerk at the start and the previous plan's last sample must carry
    over; either bug made it cost 6x more), and its real-time iterations never raise
    the cost; the first re-plan equals the unprepared one."""
    sc = ov.Scenario.default()
    pts, pix = facade_features(100)
    opts = ov.MPCOptions(force_noise_std=0.0)
    state = jax.tree_util.tree_map(jnp.asarray, sc.start)
    goal = ov.HoverGoal(sc.goal.position, 0.0)
    replanner = Replanner(sc.vehicle, sc.camera, ov.Weights(), opts)
    features = replanner.features(pts, pix)
    plan = replanner.plan(state, goal, features, 3.0)
    lean = Replanner(sc.vehicle, sc.camera, ov.Weights(), opts, lean=True)
    for i in range(4):
        state = mpc.execute_plan(state, plan, 0.0, jax.random.PRNGKey(0), opts).state
        new = replanner.replan(state, goal, features, 3.0 - 0.1 * (i + 1), plan, 0.1)
        if i == 0:
            # The lean plan of the same re-plan, from host (NumPy, Python float)
            # inputs: the same curves and positions, the other samples left out.
            host = jax.tree_util.tree_map(np.asarray, (state, goal, features))
            slim = lean.replan(*host, 3.0 - 0.1, plan, np.asarray(0.1))
            np.testing.assert_allclose(slim.control_points, new.control_points, atol=1e-10)
            np.testing.assert_allclose(slim.position, new.position, atol=1e-10)
            assert slim.rotation is None and slim.controls is None
            assert int(slim.info.status) == int(new.info.status)
        assert float(new.info.initial_cost) < float(plan.info.cost), i
        assert int(new.info.status) != ov.SolverStatus.NONFINITE
        k = int(new.info.num_iterations)
        history = np.asarray(new.info.cost_history)[: k + 1]
        assert np.all(np.diff(history) <= 1e-9 * history[0]), i
        plan = new


def test_the_replanner_checks_its_constant_inputs_once():
    sc = ov.Scenario.default()
    opts, w = ov.MPCOptions(), ov.Weights()
    with pytest.raises(TypeError, match="FlatVehicle"):
        Replanner(object(), sc.camera, w, opts)
    with pytest.raises(TypeError, match="Camera"):
        Replanner(sc.vehicle, "camera", w, opts)
    with pytest.raises(TypeError, match="MPCOptions"):
        Replanner(sc.vehicle, sc.camera, w, {})
    with pytest.raises(ValueError, match="finite"):
        Replanner(sc.vehicle, sc.camera, w.replace(image=float("nan")), opts)
    with pytest.raises(ValueError, match="max_features"):
        Replanner(sc.vehicle, sc.camera, w, opts, max_features=0)
    with pytest.raises(TypeError, match="lean"):
        Replanner(sc.vehicle, sc.camera, w, opts, lean=1)
    replanner = Replanner(sc.vehicle, sc.camera, w, opts, max_features=4)
    feats = replanner.features(np.ones((3, 3)), np.ones((3, 2)))
    assert np.asarray(feats.mask).tolist() == [1.0, 1.0, 1.0, 0.0]
    with pytest.raises(ValueError, match="capacity of 4"):
        replanner.features(np.ones((5, 3)), np.ones((5, 2)))
    with pytest.raises(ValueError, match="realtime_iterations"):
        ov.MPCOptions(realtime_iterations=-1)


def test_a_diverged_state_counts_as_crashed():
    """A NaN state (a flight that diverged) stops the trial instead of flying on."""
    nan_state = ov.State.at_rest([0.0, 0.0, 2.0]).replace(position=jnp.full(3, jnp.nan))
    opts = ov.MPCOptions()
    _, _, crashed = ov.simulation.mpc.stop_flags(nan_state, jnp.zeros(3), 0.0, 3.0, opts)
    assert bool(crashed)
