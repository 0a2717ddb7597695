"""One MPC re-plan and one flown interval (ovs_jax.simulation.mpc)."""

import jax
import jax.numpy as jnp
import numpy as np
from problems import facade_features

import ovs_jax as ov
from ovs_jax.planning import Features
from ovs_jax.simulation import mpc


def test_warm_started_replans_continue_the_flown_plan():
    """Noise-free re-plans along the flown plan: each warm start costs no more than the
    plan it continues (regression: the yaw acceleration/jerk at the start and the
    previous plan's last sample must carry over; either bug made it cost 6x more)."""
    sc = ov.Scenario.default()
    pts, pix = facade_features(100)
    opts = ov.MPCOptions(force_noise_std=0.0)
    state = jax.tree_util.tree_map(jnp.asarray, sc.start)
    goal, features = ov.HoverGoal(sc.goal.position, 0.0), Features(pts, pix, np.ones(100))

    def inputs(state, horizon, previous, age):
        return mpc.ReplanInputs(
            state, goal, features, sc.camera, horizon, ov.Weights(), sc.vehicle, previous, age
        )

    plan = mpc.replan_on_host(inputs(state, 3.0, None, 0.0), opts)
    for i in range(4):
        state = mpc.execute_plan(state, plan, 0.0, jax.random.PRNGKey(0), opts).state
        new = mpc.replan_on_host(inputs(state, 3.0 - 0.1 * (i + 1), plan, 0.1), opts)
        assert float(new.info.initial_cost) < float(plan.info.cost), i
        assert int(new.info.status) != ov.SolverStatus.NONFINITE
        plan = new


def test_a_diverged_state_counts_as_crashed():
    """A NaN state (a flight that diverged) stops the trial instead of flying on."""
    nan_state = ov.State.at_rest([0.0, 0.0, 2.0]).replace(position=jnp.full(3, jnp.nan))
    opts = ov.MPCOptions()
    _, _, crashed = ov.simulation.mpc.stop_flags(nan_state, jnp.zeros(3), 0.0, 3.0, opts)
    assert bool(crashed)
