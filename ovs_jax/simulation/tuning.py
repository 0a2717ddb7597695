"""Closed-loop tuning of a method's parameters with a budget of trial evaluations.

A method's tunable parameters are log-multipliers ``θ (k,)`` of its defaults
(:data:`PARAMETER_NAMES`): ``p = p_default · exp(θ)``, θ = 0 the defaults. The
training objective is the mean closed-loop objective
(:func:`~ovs_jax.simulation.differentiable.closed_loop_objective`) over a batch of
B training trials (final times × seeds), one ``vmap``-ped, jitted call. Two tuners
spend the same number of trial evaluations (one trial's value, or its value and
gradient, counts one):

* :func:`tune_by_gradient` — Adam (optax) on θ with the batch's mean gradient
  (per trial; a failed trial contributes its constant penalty and no gradient);
* :func:`tune_by_search` — a derivative-free (1+1) evolution strategy on θ
  (Gaussian steps, the one-fifth success rule for the step size);
* :func:`tune_by_cma` — CMA-ES on θ (the ``cma`` package: Hansen's reference
  implementation), generation by generation.

Each returns the best θ it evaluated (by training objective) and its history. With
minibatches (:class:`Minibatches`: each evaluation on its own part of the pool) each
returns its final estimate instead, re-scored on the whole pool.
"""

from __future__ import annotations

import dataclasses
import time
from typing import NamedTuple

import cma
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, PartitionSpec

from ..servoing.ibvs import IBVSGains
from ..validation import check_int, check_positive
from .differentiable import ClosedLoopObjective, LoopParams, closed_loop_objective
from .types import MPCOptions

__all__ = [
    "BATCHINGS",
    "Minibatches",
    "PARAMETER_NAMES",
    "TUNED_METHODS",
    "TuningResult",
    "loop_params",
    "training_objective",
    "tune_by_cma",
    "tune_by_gradient",
    "tune_by_search",
]

TUNED_METHODS = ("ovs", "pbvs", "ibvs")
"""The methods a closed-loop tuning tunes (OVS and PBVS: the MPC with and without
the image term; IBVS)."""

PARAMETER_NAMES = {
    "ovs": ("control_torque", "control_thrust", "velocity", "angular_velocity", "image"),
    "pbvs": ("control_torque", "control_thrust", "velocity", "angular_velocity"),
    "ibvs": ("gain_ratio", "speed_ratio", "acceleration_ratio", "max_yaw_rate"),
}
"""Each method's tuned parameters, one log-multiplier each: the MPC's torque weights
``R_τ`` (the three together) and thrust weight ``R_T``, ``Q_v``, ``Q_ω`` (three each
together) and OVS's image weight H; the IBVS gain ratio and its speed, acceleration
and yaw-rate envelopes (:class:`~ovs_jax.servoing.IBVSGains`). (The horizon floor is
differentiable too, :class:`~ovs_jax.simulation.differentiable.LoopParams`, but it is
a static option of the sweeps' compiled loop, so it is not tuned here.)"""


def _check_method(method: str) -> str:
    if method not in TUNED_METHODS:
        raise ValueError(f"method must be one of {TUNED_METHODS}, got {method!r}")
    return method


def loop_params(method: str, theta, weights) -> LoopParams:
    """The :class:`~ovs_jax.simulation.differentiable.LoopParams` of ``method`` at
    log-multipliers ``theta (k,)`` (``k = len(PARAMETER_NAMES[method])``) of its
    defaults: ``weights`` (the vehicle's OVS weights, or PBVS's: image 0; ignored by
    IBVS, whose defaults are :class:`~ovs_jax.servoing.IBVSGains()`). The horizon floor
    stays the loop options'. Pure and differentiable in ``theta``."""
    names = PARAMETER_NAMES[_check_method(method)]
    theta = jnp.asarray(theta)
    if theta.shape != (len(names),):
        raise ValueError(f"theta must have shape ({len(names)},) for {method}, got {theta.shape}")
    scale = dict(zip(names, jnp.exp(theta), strict=True))
    if method == "ibvs":
        g = IBVSGains()
        return LoopParams(
            gains=dataclasses.replace(g, **{n: getattr(g, n) * scale[n] for n in names})
        )
    control = jnp.asarray(weights.control)
    control = control * jnp.stack([scale["control_torque"]] * 3 + [scale["control_thrust"]])
    changes = dict(
        control=control,
        velocity=jnp.asarray(weights.velocity) * scale["velocity"],
        angular_velocity=jnp.asarray(weights.angular_velocity) * scale["angular_velocity"],
    )
    if "image" in scale:
        changes["image"] = jnp.asarray(weights.image) * scale["image"]
    w = _with_leaves(weights, changes)
    return LoopParams(weights=w)


def _with_leaves(weights, changes):
    """``weights`` with the fields ``changes`` replaced by (possibly traced) values,
    rebuilt through its pytree (which skips the constructor's checks of concrete
    values)."""
    paths, treedef = jax.tree_util.tree_flatten_with_path(weights)
    leaves = [changes.get(getattr(path[0], "name", None), leaf) for path, leaf in paths]
    return jax.tree_util.tree_unflatten(treedef, leaves)


BATCHINGS = ("vmap", "map")
"""How :func:`training_objective` runs its trials: all at once (``vmap``: one program
over the batch, a ``lax.cond`` of one trial becoming a select of both branches over
all of them) or one after the other (``lax.map``: each trial's own branches; with
gradients about twice as fast per trial on one core)."""


def training_objective(
    method: str,
    weights,
    options: MPCOptions,
    fixed,
    errors,
    *,
    num_frames: int,
    objective: ClosedLoopObjective | None = None,
    gradient: bool,
    batching: str = "vmap",
    devices: int = 1,
    checkpoint: bool = True,
):
    """The jitted training objective of ``method``: ``(theta (k,), t_f (B,), keys (B, 2))
    -> (J (B,), parts, dJ/dθ (B, k), nonfinite (B,))`` with ``gradient``, else ``(J (B,),
    parts)``: one closed-loop trial per (t_f, key), each J and its gradient apart
    (their mean is the minibatch's). A failed trial has its constant J and a zero
    gradient — unless the objective has
    :class:`~ovs_jax.simulation.differentiable.FailureMargins`, whose surrogate gives
    it the gradient of its margins up to the failing frame; a trial whose gradient is
    not finite (and that counts) has a zero gradient too and is flagged in
    ``nonfinite`` (:func:`tune_by_gradient` counts them): never a NaN step.

    ``batching`` (:data:`BATCHINGS`): the trials under ``vmap`` or one after the other
    (``lax.map``); ``devices``: the batch split over that many JAX devices
    (``shard_map``; B a multiple of it; on the CPU, XLA's
    ``--xla_force_host_platform_device_count`` makes one device per core);
    ``checkpoint``: each frame under ``jax.checkpoint``
    (:func:`~ovs_jax.simulation.differentiable.closed_loop_objective`)."""
    mpc = "ibvs" if _check_method(method) == "ibvs" else "mpc"
    objective = ClosedLoopObjective() if objective is None else objective
    if batching not in BATCHINGS:
        raise ValueError(f"batching must be one of {BATCHINGS}, got {batching!r}")
    devices = check_int(devices, "devices", minimum=1)
    if devices > jax.device_count():
        raise ValueError(f"devices={devices} but JAX sees {jax.device_count()} device(s)")

    def one(theta, t_f, key):
        params = loop_params(method, theta, weights)
        return closed_loop_objective(
            params,
            t_f,
            key,
            errors,
            fixed,
            method=mpc,
            options=options,
            num_frames=num_frames,
            objective=objective,
            checkpoint=checkpoint,
        )

    surrogate = objective.margins is not None

    def with_gradient(theta, t_f, key):
        (value, parts), grad = jax.value_and_grad(one, has_aux=True)(theta, t_f, key)
        finite = jnp.all(jnp.isfinite(grad))
        dropped = ~finite if surrogate else parts.failed | ~finite
        counted = ~finite if surrogate else ~parts.failed & ~finite
        return value, parts, jnp.where(dropped, 0.0, grad), counted

    trial = with_gradient if gradient else one
    if batching == "vmap":
        batch = jax.vmap(trial, in_axes=(None, 0, 0))
    else:

        def batch(theta, t_f, keys):
            return jax.lax.map(lambda a: trial(theta, *a), (t_f, keys))

    if devices > 1:
        spec = PartitionSpec("trials")
        batch = jax.shard_map(
            batch,
            mesh=Mesh(np.array(jax.devices()[:devices]), ("trials",)),
            in_specs=(PartitionSpec(), spec, spec),
            out_specs=spec,
            check_vma=False,  # the solver's lax.cond branches mix shard and replicated values
        )

    def run(theta, t_f, keys):
        if t_f.shape[0] != keys.shape[0] or t_f.shape[0] % devices:
            raise ValueError(
                f"t_f ({t_f.shape[0]},) and keys ({keys.shape[0]}, 2) must be one batch, a "
                f"multiple of the {devices} devices"
            )
        return batch(theta, t_f, keys)

    return jax.jit(run)


class TuningResult(NamedTuple):
    """A tuning's outcome: the best ``theta (k,)`` evaluated and its training
    objective ``best`` (with minibatches: the tuner's final estimate and its mean J
    over the whole pool, :func:`_pooled`); per evaluated θ (in order) ``history``
    (mean J), ``failures`` (failed training trials) and ``thetas (E, k)``;
    ``evaluations``: trial evaluations spent; ``nonfinite``: trials (that did not
    fail) whose gradient was not finite and was left out (the gradient tuner; 0 for
    the search); ``start``: with minibatches, the J of θ = 0 over the whole pool;
    ``times``: per evaluation, when it ended (``time.perf_counter()`` seconds)."""

    theta: np.ndarray
    best: float
    history: list
    failures: list
    thetas: np.ndarray
    evaluations: int
    nonfinite: int = 0
    start: float | None = None
    times: tuple = ()

    @property
    def initial(self) -> float:
        """The training objective at θ = 0 (the defaults): ``start`` with minibatches
        (on the whole pool), else the first evaluation's."""
        return self.history[0] if self.start is None else self.start


def _steps(budget: int, batch: int) -> int:
    budget = check_int(budget, "budget", minimum=1)
    if budget < batch:
        raise ValueError(f"budget ({budget}) must cover one batch of {batch} training trials")
    return budget // batch


class Minibatches:
    """The training trials of each evaluation of θ, from the pool ``t_f (P,)``,
    ``keys (P, 2)``: the whole pool every time (``size`` None or P, as without
    minibatches), or minibatches of ``size`` drawn without replacement epoch by epoch
    (each epoch a permutation of the pool from ``numpy.random.default_rng(seed)``,
    cut into P / size minibatches), so that every trial is used equally often.
    Evaluation (or step, or generation) i runs minibatch i (:meth:`at`): the same
    sequence for every tuner given the same seed. ``size`` must divide P (so the
    pool is re-scored in calls of the same shape: :meth:`score`)."""

    def __init__(self, t_f, keys, size: int | None = None, seed: int = 0):
        self.t_f, self.keys = t_f, keys
        self.pool = int(t_f.shape[0])
        self.size = self.pool if size is None else check_int(size, "minibatch", minimum=1)
        if self.size > self.pool or self.pool % self.size:
            raise ValueError(f"minibatch ({self.size}) must divide the {self.pool} training trials")
        self.full = self.size == self.pool
        self._rng = np.random.default_rng(int(seed))
        self._order: list = []

    def at(self, i: int):
        """``(t_f (size,), keys (size, 2))`` of minibatch ``i``."""
        if self.full:
            return self.t_f, self.keys
        while len(self._order) <= i:
            perm = self._rng.permutation(self.pool)
            self._order.extend(np.split(perm, self.pool // self.size))
        idx = jnp.asarray(self._order[i])
        return self.t_f[idx], self.keys[idx]

    def score(self, fn, theta) -> float:
        """θ's mean J over the whole pool, in calls of ``size`` trials of ``fn`` (its
        first output the trials' J)."""
        values = []
        for j in range(self.pool // self.size):
            part = slice(j * self.size, (j + 1) * self.size)
            values.append(np.asarray(fn(jnp.asarray(theta), self.t_f[part], self.keys[part])[0]))
        return float(np.mean(np.concatenate(values)))


def tune_by_gradient(
    fn, k: int, t_f, keys, *, budget: int, learning_rate: float = 0.2,
    minibatch: int | None = None, minibatch_seed: int = 0, score=None,
) -> TuningResult:  # fmt: skip
    """Adam on θ from 0: ``budget // B`` steps, each one value-and-gradient call of
    ``fn`` (:func:`training_objective` with ``gradient=True``) on the B training
    trials ``(t_f (B,), keys (B, 2))`` — or, with ``minibatch``, on minibatch i of
    that pool (:class:`Minibatches`) —; the mean over trials of J and of dJ/dθ.
    Returns a :class:`TuningResult` (with minibatches, see :func:`_pooled`)."""
    check_positive(learning_rate, "learning_rate")
    batches = Minibatches(t_f, keys, minibatch, minibatch_seed)
    steps = _steps(budget, batches.size)
    opt = optax.adam(learning_rate)
    theta = jnp.zeros(k)
    state = opt.init(theta)
    log = _Evaluations()
    nonfinite = 0
    for i in range(steps):
        value, parts, grad, bad = fn(theta, *batches.at(i))
        log.add(theta, value, parts)
        nonfinite += int(jnp.sum(bad))
        updates, state = opt.update(jnp.mean(grad, 0), state)
        theta = optax.apply_updates(theta, updates)
    score = fn if score is None else score
    return _pooled(log, batches, steps * batches.size, score, theta, nonfinite)


def tune_by_search(
    fn, k: int, t_f, keys, *, budget: int, step: float = 0.5, seed: int = 0,
    minibatch: int | None = None, minibatch_seed: int = 0,
) -> TuningResult:  # fmt: skip
    """A (1+1) evolution strategy on θ from 0: evaluations of ``fn``
    (:func:`training_objective` with ``gradient=False``) on the B training trials, the
    first at θ = 0; each later candidate ``θ_best + σ z``, ``z ~ N(0, I)``
    (``numpy.random.default_rng(seed)``), replaces the best when its mean J is lower;
    ``σ`` (from ``step``) grows by ``e^{1/3}`` on a success and shrinks by
    ``e^{-1/12}`` otherwise (the one-fifth rule). Without minibatches ``budget // B``
    evaluations; with ``minibatch`` (:class:`Minibatches`) step i compares the
    candidate with the best re-scored on the same minibatch i (two evaluations a
    step). Returns a :class:`TuningResult` (with minibatches, see :func:`_pooled`)."""
    check_positive(step, "step")
    batches = Minibatches(t_f, keys, minibatch, minibatch_seed)
    _steps(budget, batches.size)
    per_step = batches.size if batches.full else 2 * batches.size
    rng = np.random.default_rng(seed)
    best_theta, sigma = np.zeros(k), float(step)
    log = _Evaluations()
    best = log.add(best_theta, *fn(jnp.asarray(best_theta), *batches.at(0)))
    spent, i = batches.size, 0
    while spent + per_step <= budget:
        i += 1
        batch = batches.at(i)
        theta = best_theta + sigma * rng.standard_normal(k)
        if not batches.full:  # the best on this minibatch too: a fair comparison
            best = log.add(best_theta, *fn(jnp.asarray(best_theta), *batch))
        mean = log.add(theta, *fn(jnp.asarray(theta), *batch))
        spent += per_step
        sigma *= np.exp(1.0 / 3.0) if mean < best else np.exp(-1.0 / 12.0)
        if mean < best:
            best_theta, best = theta, mean
    return _pooled(log, batches, spent, fn, best_theta)


def tune_by_cma(
    fn, k: int, t_f, keys, *, budget: int, step: float = 0.5, seed: int = 0,
    population: int | None = None, minibatch: int | None = None, minibatch_seed: int = 0,
) -> TuningResult:  # fmt: skip
    """CMA-ES on θ (``cma.CMAEvolutionStrategy``, mean 0, σ₀ = ``step``): ``budget // B``
    evaluations of ``fn`` (:func:`training_objective` with ``gradient=False``) on the B
    training trials, the first at θ = 0 (as :func:`tune_by_search`'s), then whole
    generations of ``population`` candidates (default CMA's ``4 + ⌊3 ln k⌋``), each
    told its mean J; a last generation the budget cannot fill is evaluated but not
    told. The strategy's own randomness from ``seed`` (CMA's ``seed`` option, ``seed +
    1``: its 0 would mean "from the clock"). With ``minibatch``
    (:class:`Minibatches`) θ = 0 runs minibatch 0 and generation g minibatch g, every
    candidate of a generation on the same one. Returns a :class:`TuningResult` (with
    minibatches, see :func:`_pooled`)."""
    check_positive(step, "step")
    batches = Minibatches(t_f, keys, minibatch, minibatch_seed)
    steps = _steps(budget, batches.size)
    opts = {"seed": int(seed) + 1, "verbose": -9}
    if population is not None:
        opts["popsize"] = check_int(population, "population", minimum=2)
    es = cma.CMAEvolutionStrategy(np.zeros(k), float(step), opts)
    log = _Evaluations()

    def evaluate(theta, batch):
        return log.add(theta, *fn(jnp.asarray(theta), *batch))

    evaluate(np.zeros(k), batches.at(0))
    generation = 0
    while len(log.history) < steps:
        generation += 1
        batch = batches.at(generation)
        candidates = es.ask()
        room = steps - len(log.history)
        values = [evaluate(c, batch) for c in candidates[:room]]
        if len(values) == len(candidates):
            es.tell(candidates, values)
    return _pooled(log, batches, steps * batches.size, fn, es.result.xfavorite)


def _pooled(log, batches: Minibatches, evaluations: int, score, final, nonfinite: int = 0):
    """The tuner's :class:`TuningResult`: without minibatches the best θ evaluated
    and its J. With them each J was on its own minibatch, and the lowest of them is
    a lucky minibatch as often as a good θ, so the result is the tuner's own final
    estimate ``final`` (Adam's last iterate, the (1+1)-ES's incumbent, CMA-ES's
    mean) re-scored on the whole pool (``score``: a call like ``fn``'s, its J first;
    :meth:`Minibatches.score`), and so is θ = 0 (``start``), both counted in
    ``evaluations``: ``best`` and ``start`` are pooled J, comparable between tuners."""
    result = log.result(evaluations, nonfinite)
    if batches.full:
        return result
    final = np.asarray(final, float)
    return result._replace(
        theta=final,
        best=batches.score(score, final),
        start=batches.score(score, np.zeros_like(final)),
        evaluations=evaluations + 2 * batches.pool,
    )


class _Evaluations:
    """A tuner's record: per evaluation of θ the batch's mean J, its failed trials and
    θ; :meth:`result` picks the best evaluated."""

    def __init__(self):
        self.history, self.failures, self.thetas, self.times = [], [], [], []

    def add(self, theta, value, parts) -> float:
        """Record one evaluation (``fn``'s outputs ``value (B,)``, ``parts``): its mean J,
        failures, θ and when it ended; returns its mean J."""
        self.history.append(float(jnp.mean(value)))
        self.failures.append(int(jnp.sum(parts.failed)))
        self.thetas.append(np.asarray(theta, float))
        self.times.append(time.perf_counter())
        return self.history[-1]

    def result(self, evaluations: int, nonfinite: int = 0) -> TuningResult:
        i = int(np.argmin(self.history))
        return TuningResult(
            self.thetas[i],
            self.history[i],
            self.history,
            self.failures,
            np.stack(self.thetas),
            evaluations,
            nonfinite,
            times=tuple(self.times),
        )
