"""Closed-loop tuning (ovs_jax.simulation.tuning, ovs_jax.experiments.closed_loop and
.parameters): the tuners on a known objective, the parameter maps, the files, the
configuration's errors. (The tuning of real trials is `ovs tune --closed-loop`;
its gradients are checked in test_differentiable.py.)"""

import json
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ovs_jax as ov
from ovs_jax.experiments.closed_loop import ClosedLoopTuning
from ovs_jax.experiments.parameters import load_parameters, save_parameters
from ovs_jax.experiments.sweep import SweepConfig, sweep_settings
from ovs_jax.experiments.tuning_report import held_out_table
from ovs_jax.simulation import tuning as tn


class _Parts(NamedTuple):
    failed: jnp.ndarray


TARGET = jnp.array([0.5, -0.3])


def _quadratic(gradient: bool):
    """A stand-in for a batch of B = 2 trials: J_b(θ) = ‖θ - c‖² + b, the trial b = 1
    'failed' (its gradient is zero, as the real objective's)."""

    def fn(theta, t_f, keys):
        d = theta - TARGET
        value = jnp.sum(d * d) + jnp.arange(2.0)
        parts = _Parts(jnp.array([False, True]))
        if not gradient:
            return value, parts
        return value, parts, jnp.stack([2 * d, jnp.zeros(2)]), jnp.array([False, False])

    return fn


def test_the_tuners_spend_the_budget_and_return_the_best_evaluated():
    t_f, keys = jnp.ones(2), jnp.zeros((2, 2), jnp.uint32)
    grad = tn.tune_by_gradient(_quadratic(True), 2, t_f, keys, budget=40, learning_rate=0.1)
    search = tn.tune_by_search(_quadratic(False), 2, t_f, keys, budget=40, step=0.3, seed=1)
    cmaes = tn.tune_by_cma(_quadratic(False), 2, t_f, keys, budget=40, step=0.3, seed=1)
    for res in (grad, search, cmaes):
        assert res.evaluations == 40 and len(res.history) == 20
        assert res.best == min(res.history) and res.history[0] == pytest.approx(0.34 + 0.5)
        assert res.start is None and res.initial == res.history[0]
        assert res.failures == [1] * 20
        i = int(np.argmin(res.history))
        np.testing.assert_array_equal(res.theta, res.thetas[i])
        assert res.best - 0.5 < 0.2 * 0.34  # each found the way down (0.5: the floor)
    again = tn.tune_by_cma(_quadratic(False), 2, t_f, keys, budget=40, step=0.3, seed=1)
    np.testing.assert_array_equal(again.thetas, cmaes.thetas)  # seeded: deterministic
    with pytest.raises(ValueError, match="budget"):
        tn.tune_by_gradient(_quadratic(True), 2, t_f, keys, budget=1)
    with pytest.raises(ValueError, match="population"):
        tn.tune_by_cma(_quadratic(False), 2, t_f, keys, budget=40, population=1)


def _offset_quadratic(gradient: bool):
    """A stand-in for a pool of trials whose J depends on the trial:
    J_b(θ) = ‖θ - c‖² + t_f[b] (none failed)."""

    def fn(theta, t_f, keys):
        d = theta - TARGET
        value = jnp.sum(d * d) + t_f
        parts = _Parts(jnp.zeros(t_f.shape, bool))
        if not gradient:
            return value, parts
        grad = jnp.broadcast_to(2 * d, (t_f.shape[0], 2))
        return value, parts, grad, jnp.zeros(t_f.shape, bool)

    return fn


def test_minibatches_cover_the_pool_and_the_tuners_rescore_their_best_on_it():
    t_f = jnp.arange(4.0)
    keys = jnp.stack([jnp.array([0, i], jnp.uint32) for i in range(4)])
    batches = tn.Minibatches(t_f, keys, 2, seed=3)
    firsts = [np.asarray(batches.at(i)[0]) for i in range(6)]
    for epoch in range(3):  # each epoch: every trial once
        np.testing.assert_array_equal(np.sort(np.concatenate(firsts[2 * epoch : 2 * epoch + 2])),
                                      np.arange(4.0))  # fmt: skip
    again = tn.Minibatches(t_f, keys, 2, seed=3)
    np.testing.assert_array_equal(np.asarray(again.at(4)[1]), np.asarray(batches.at(4)[1]))
    full = tn.Minibatches(t_f, keys)
    assert full.full and full.at(7)[0] is t_f
    with pytest.raises(ValueError, match="minibatch"):
        tn.Minibatches(t_f, keys, 3)
    kw = dict(budget=40, minibatch=2, minibatch_seed=1)
    grad = tn.tune_by_gradient(_offset_quadratic(True), 2, t_f, keys, learning_rate=0.1,
                               score=_offset_quadratic(False), **kw)  # fmt: skip
    search = tn.tune_by_search(_offset_quadratic(False), 2, t_f, keys, step=0.3, seed=1, **kw)
    cmaes = tn.tune_by_cma(_offset_quadratic(False), 2, t_f, keys, step=0.3, seed=1, **kw)
    for res, spent, evaluated in ((grad, 40, 20), (search, 38, 19), (cmaes, 40, 20)):
        assert res.evaluations == spent + 8  # the pooled re-scores (θ = 0, the result)
        assert res.initial == res.start == pytest.approx(0.34 + 1.5)
        assert len(res.history) == evaluated
        d = np.asarray(res.theta) - np.asarray(TARGET)
        assert res.best == pytest.approx(float(d @ d) + 1.5)  # its J over the whole pool
        assert res.best - 1.5 < 0.2 * 0.34  # each found the way down
    # the (1+1)-ES re-scores its best on each step's minibatch: the history's pairs
    # (best, candidate) after θ = 0 on minibatch 0
    seq = tn.Minibatches(t_f, keys, 2, seed=1)
    firsts = [np.asarray(seq.at(i)[0]) for i in range(2)]
    assert search.history[0] == pytest.approx(0.34 + float(np.mean(firsts[0])))
    np.testing.assert_array_equal(search.thetas[1], np.zeros(2))
    assert search.history[1] == pytest.approx(0.34 + float(np.mean(firsts[1])))
    np.testing.assert_array_equal(search.theta, search.thetas[-2:][np.argmin(search.history[-2:])])


def test_the_tuners_record_when_each_evaluation_ended_and_their_curves_plot(tmp_path):
    from ovs_jax.experiments.tuning_report import write_tuning_curves

    t_f, keys = jnp.ones(2), jnp.zeros((2, 2), jnp.uint32)
    res = tn.tune_by_search(_quadratic(False), 2, t_f, keys, budget=12, step=0.3, seed=1)
    assert len(res.times) == len(res.history) == 6
    assert all(b >= a for a, b in zip(res.times, res.times[1:], strict=False))
    runs = {
        "search": {"history": res.history, "best": res.best,
                   "times_s": [t - res.times[0] for t in res.times]},
        "cma": {"history": [2.0, 1.5, 1.2], "best": 1.2},  # written before times were kept
    }  # fmt: skip
    write_tuning_curves(tmp_path / "curves.png", {"methods": {"ovs": {"tuners": runs}}})
    assert (tmp_path / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_loop_params_at_zero_are_the_defaults_and_scale_by_exp_theta():
    w = ov.Weights()
    p = tn.loop_params("ovs", jnp.zeros(5), w)
    for name in ("control", "velocity", "angular_velocity", "image"):
        np.testing.assert_allclose(getattr(p.weights, name), getattr(w, name))
    assert p.min_horizon is None  # the loop's own floor
    theta = jnp.array([np.log(2.0), 0, 0, 0, np.log(0.5)])
    p = tn.loop_params("ovs", theta, w)
    np.testing.assert_allclose(p.weights.control, [6e4, 6e4, 6e4, 0.8])
    np.testing.assert_allclose(p.weights.image, 0.005)
    g = tn.loop_params("ibvs", jnp.array([np.log(3.0), 0, 0, 0]), None).gains
    assert float(g.gain_ratio) == pytest.approx(3.0) and float(g.speed_ratio) == 2.1875
    with pytest.raises(ValueError, match="shape"):
        tn.loop_params("pbvs", jnp.zeros(5), w)
    with pytest.raises(ValueError, match="method"):
        tn.loop_params("lqr", jnp.zeros(2), w)


def test_parameters_file_round_trips_and_bad_files_are_refused(tmp_path):
    tuned = {
        "ovs": ov.Weights(image=0.02),
        "ibvs": ov.servoing.IBVSGains(gain_ratio=1.5),
    }
    path = save_parameters(tmp_path / "parameters.json", tuned, {"budget": 96})
    back = load_parameters(path)
    assert back["ibvs"] == tuned["ibvs"]
    np.testing.assert_allclose(back["ovs"].image, 0.02)
    np.testing.assert_allclose(back["ovs"].control, tuned["ovs"].control)
    with pytest.raises(FileNotFoundError, match="tuned-parameters"):
        load_parameters(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text(json.dumps({"version": 7}))
    with pytest.raises(ValueError, match="version-1"):
        load_parameters(tmp_path / "bad.json")
    doc = json.loads(path.read_text())
    doc["methods"]["ovs"]["weights"]["image"] = -1.0
    (tmp_path / "neg.json").write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="image"):
        load_parameters(tmp_path / "neg.json")
    # a sweep flies them, and its settings record them
    cfg = SweepConfig(fidelity="ideal", methods=("ovs", "ibvs"), tuned=str(path))
    assert sweep_settings(cfg)["tuned_parameters"]["ibvs"]["gains"]["gain_ratio"] == 1.5
    assert "tuned" not in sweep_settings(SweepConfig(fidelity="ideal"))
    with pytest.raises(ValueError, match="ideal"):
        SweepConfig(fidelity="rendered", methods=("ovs", "ibvs"), tuned=str(path))


def test_closed_loop_tuning_configuration_errors():
    with pytest.raises(ValueError, match="overlap"):
        ClosedLoopTuning(seeds=(3, 100))
    with pytest.raises(ValueError, match="multiple"):
        ClosedLoopTuning(budget=50, seeds=(100, 101, 102))
    with pytest.raises(ValueError, match="methods"):
        ClosedLoopTuning(methods=("lqr",))
    with pytest.raises(ValueError, match="tuners"):
        ClosedLoopTuning(tuners=("adam",))
    assert ClosedLoopTuning(tuners=("cma",)).tuners == ("cma",)
    assert ClosedLoopTuning().batch == 2
    # the arrival term needs trials that reach the largest t_f (4.0 s: 40 frames)
    assert ClosedLoopTuning().num_frames == 40
    with pytest.raises(ValueError, match="arrival"):
        ClosedLoopTuning(num_frames=30)
    no_goal = ov.simulation.differentiable.ClosedLoopObjective(goal=0.0)
    assert ClosedLoopTuning(num_frames=30, objective=no_goal).num_frames == 30
    with pytest.raises(ValueError, match="distinct"):
        ClosedLoopTuning(methods=("ovs", "ovs"))
    with pytest.raises(ValueError, match="gradient must be one of"):
        ClosedLoopTuning(gradient="exact")
    # the loop as flown (the held-out sweep's), unrolled; by default tight re-plans
    flown = ClosedLoopTuning(gradient="unrolled").options
    assert flown.realtime_iterations == 2 and flown.gradient == "unrolled"
    assert ClosedLoopTuning().options == ov.simulation.differentiable.tight_options()
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="clearance"):
            ClosedLoopTuning(clearance=bad)
    # minibatches: a divisor of the pool, the budget a multiple of it, recorded when set
    pool = dict(seeds=(100, 101, 102, 103), final_times=(4.0, 2.8))
    assert ClosedLoopTuning(minibatch=4, budget=12, **pool).minibatch == 4
    with pytest.raises(ValueError, match="must divide the 8 training trials"):
        ClosedLoopTuning(minibatch=3, budget=12, **pool)
    with pytest.raises(ValueError, match="multiple of the minibatch"):
        ClosedLoopTuning(minibatch=4, budget=10, **pool)
    from ovs_jax.experiments.closed_loop import tuning_settings

    assert "minibatch" not in tuning_settings(ClosedLoopTuning(**pool, budget=16))
    assert tuning_settings(ClosedLoopTuning(minibatch=4, budget=12, **pool))["minibatch"] == 4
    # a tuner's own budget: a tuner that runs, once, by the same multiple rule
    own = ClosedLoopTuning(tuners=("gradient", "search", "cma"), budget=16,
                           tuner_budgets={"cma": 64, "gradient": 4})  # fmt: skip
    assert own.tuner_budgets == (("gradient", 4), ("cma", 64))  # the tuners' order
    assert [own.budget_of(t) for t in own.tuners] == [4, 16, 64]
    assert tuning_settings(own)["tuner_budgets"] == {"gradient": 4, "cma": 64}
    assert "tuner_budgets" not in tuning_settings(ClosedLoopTuning())
    twice = (("search", 4), ("search", 8))
    odd = "search's budget .5. must be a multiple of the 2"
    for bad, match in (({"cma": 4}, "tuners that run"), (twice, "once"), ({"search": 5}, odd)):
        with pytest.raises(ValueError, match=match):
            ClosedLoopTuning(tuner_budgets=bad)
    with pytest.raises(ValueError, match="search's budget .6. must be a multiple of the minibatch"):
        ClosedLoopTuning(minibatch=4, budget=12, tuner_budgets={"search": 6}, **pool)


def test_each_tuner_spends_its_own_budget(monkeypatch):
    """tune_method hands each tuner its budget (``tuner_budgets``, else ``budget``)
    and records its evaluations and wall time (the tuners themselves stubbed: what
    they do with a budget is tested above)."""
    from ovs_jax.experiments import closed_loop as cl

    spent = {}

    def fake(name):
        def tuner(fn, k, t_f, keys, *, budget, minibatch, **kwargs):
            spent[name] = (budget, minibatch, len(t_f))
            theta = np.full(k, 0.1 if name == "cma" else 0.2)
            return tn.TuningResult(theta, 10.0 - len(name), [20.0, 10.0 - len(name)], [0, 0],
                                   np.zeros((2, k)), budget, times=(0.0, 1.0))  # fmt: skip

        return tuner

    monkeypatch.setattr(cl, "training_objective", lambda *a, **k: None)
    for name in ("gradient", "search", "cma"):
        monkeypatch.setattr(cl, f"tune_by_{name}", fake(name))
    config = ClosedLoopTuning(methods=("pbvs",), tuners=("gradient", "search", "cma"),
                              seeds=(100, 101), budget=8,
                              tuner_budgets={"gradient": 4})  # fmt: skip
    method, _, summary = cl.tune_method(config, "pbvs")
    assert spent == {"gradient": (4, None, 4), "search": (8, None, 4), "cma": (8, None, 4)}
    runs = summary["tuners"]
    assert {t: r["evaluations"] for t, r in runs.items()} == {"gradient": 4, "search": 8, "cma": 8}
    assert summary["chosen"] == "gradient" and all(r["wall_s"] >= 0 for r in runs.values())


def test_pbvs_fov_and_the_clearance_apply_to_training_and_held_out_plans():
    """PBVS-FOV tunes PBVS's parameters with its field of view in every training plan;
    a clearance is in every plan of every method, training and held-out, and recorded."""
    from ovs_jax.experiments.closed_loop import tuning_settings
    from ovs_jax.experiments.experiment import FOV_CONSTRAINT
    from ovs_jax.planning.constraints import MinAltitude

    plain = ClosedLoopTuning(methods=("pbvs", "pbvs-fov"))
    assert plain.plan_options("pbvs") == plain.options
    assert plain.plan_options("pbvs-fov").constraints == (FOV_CONSTRAINT,)
    assert plain.held_out_config().options == SweepConfig(fidelity="ideal").options
    floor = ClosedLoopTuning(methods=("ovs", "pbvs-fov", "ibvs"), clearance=0.5)
    assert floor.plan_options("ovs").constraints == (MinAltitude(0.5),)
    assert floor.plan_options("pbvs-fov").constraints == (MinAltitude(0.5), FOV_CONSTRAINT)
    assert floor.held_out_config().options.constraints == (MinAltitude(0.5),)
    assert floor.held_out_config().methods == ("ovs", "pbvs-fov", "ibvs")
    assert tuning_settings(floor)["clearance"] == 0.5
    assert tuning_settings(plain)["clearance"] is None


def test_held_out_table_puts_each_tuned_row_beside_its_default():
    def rows(err):
        return [
            {
                "method": "ovs",
                "s_nom": 2.0,
                "seed": s,
                "failed": s == 0,
                "avg_gt_pixel_error": err + s,
                "rms_torque": 0.01,
            }
            for s in range(3)
        ]

    summary = {
        "training_seeds": [100],
        "training_final_times": [3.0],
        "budget": 12,
        "methods": {
            "ovs": {
                "chosen": "gradient",
                "default_objective": 50.0,
                "tuners": {
                    "gradient": {"best": 40.0, "evaluations": 12},
                    "search": {"best": 45.0, "evaluations": 12},
                },
            }
        },
    }
    table = held_out_table(rows(10.0), rows(5.0), summary)
    assert "| ovs | default | 67 |" in table and "| ovs | tuned | 67 |" in table
    assert "| ovs | default | 11.5 ± 0.5 |" in table and "| ovs | tuned | 6.5 ± 0.5 |" in table
    assert "50.00 → 40.00" in table and "gradient 12 / search 12 |" in table
    assert "12 trial evaluations per method and tuner." in table
    # tuners with budgets of their own (equal wall time): each budget and wall time
    runs = summary["methods"]["ovs"]["tuners"]
    runs["gradient"].update(evaluations=4, wall_s=61.2)
    runs["search"]["wall_s"] = 58.7
    summary.update(tuner_budgets={"gradient": 4}, tuners=["gradient", "search"], minibatch=2,
                   training_seeds=list(range(100, 132)))  # fmt: skip
    table = held_out_table(rows(10.0), rows(5.0), summary)
    assert "training: seeds 100–131 (32 seeds), t_f [3.0] s, trial evaluations per method: " \
        "gradient 4, search 12, 2 training trials each." in table  # fmt: skip
    assert "| gradient 4 (61 s) / search 12 (59 s) |" in table


def test_training_objective_runs_its_trials_by_vmap_or_one_after_the_other():
    """The batch as one vectorised program or as a ``lax.map``: the same trials (a
    small scene, 2 frames); a batch that is not one, or more devices than JAX has,
    is refused."""
    from ovs_jax.experiments.problems import facade_features
    from ovs_jax.simulation.ideal import ideal_scene
    from ovs_jax.simulation.types import check_trial_inputs

    sc = ov.Scenario.default()
    pts, gpix = check_trial_inputs(sc, ov.perception.Landmarks(*facade_features(20)), [])
    fixed = ideal_scene(sc, pts, gpix)
    options = ov.MPCOptions(num_control_points=12, num_segments=16, max_features=20)
    t_f = jnp.asarray([3.0, 2.8])
    keys = jnp.stack([jax.random.PRNGKey(100), jax.random.PRNGKey(101)])
    values = {}
    for batching in tn.BATCHINGS:
        fn = tn.training_objective("ovs", ov.Weights(), options, fixed, ov.SensorErrors(),
                                   num_frames=2, gradient=False, batching=batching)  # fmt: skip
        values[batching] = fn(jnp.zeros(5), t_f, keys)[0]
    np.testing.assert_allclose(values["map"], values["vmap"], rtol=1e-9)
    assert values["vmap"][0] != values["vmap"][1]
    with pytest.raises(ValueError, match="one batch"):
        fn(jnp.zeros(5), t_f, keys[:1])
    with pytest.raises(ValueError, match="batching"):
        tn.training_objective("ovs", ov.Weights(), options, fixed, ov.SensorErrors(),
                              num_frames=2, gradient=False, batching="pmap")  # fmt: skip
    with pytest.raises(ValueError, match="devices"):
        tn.training_objective("ovs", ov.Weights(), options, fixed, ov.SensorErrors(),
                              num_frames=2, gradient=False, devices=64)  # fmt: skip
