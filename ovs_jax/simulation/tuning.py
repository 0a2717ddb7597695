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

Each returns the best θ it evaluated (by training objective) and its history.
"""

from __future__ import annotations

import dataclasses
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
    objective ``best``; per evaluated θ (in order) ``history`` (mean J), ``failures``
    (failed training trials) and ``thetas (E, k)``; ``evaluations``: trial evaluations
    spent; ``nonfinite``: trials (that did not fail) whose gradient was not finite and
    was left out (the gradient tuner; 0 for the search)."""

    theta: np.ndarray
    best: float
    history: list
    failures: list
    thetas: np.ndarray
    evaluations: int
    nonfinite: int = 0


def _steps(budget: int, batch: int) -> int:
    budget = check_int(budget, "budget", minimum=1)
    if budget < batch:
        raise ValueError(f"budget ({budget}) must cover one batch of {batch} training trials")
    return budget // batch


def tune_by_gradient(fn, k: int, t_f, keys, *, budget: int, learning_rate: float = 0.2):
    """Adam on θ from 0: ``budget // B`` steps, each one value-and-gradient call of
    ``fn`` (:func:`training_objective` with ``gradient=True``) on the B training
    trials ``(t_f (B,), keys (B, 2))``; the mean over trials of J and of dJ/dθ.
    Returns a :class:`TuningResult`."""
    check_positive(learning_rate, "learning_rate")
    steps = _steps(budget, len(t_f))
    opt = optax.adam(learning_rate)
    theta = jnp.zeros(k)
    state = opt.init(theta)
    log = _Evaluations()
    nonfinite = 0
    for _ in range(steps):
        value, parts, grad, bad = fn(theta, t_f, keys)
        log.add(theta, value, parts)
        nonfinite += int(jnp.sum(bad))
        updates, state = opt.update(jnp.mean(grad, 0), state)
        theta = optax.apply_updates(theta, updates)
    return log.result(steps * len(t_f), nonfinite)


def tune_by_search(fn, k: int, t_f, keys, *, budget: int, step: float = 0.5, seed: int = 0):
    """A (1+1) evolution strategy on θ from 0: ``budget // B`` evaluations of ``fn``
    (:func:`training_objective` with ``gradient=False``) on the B training trials, the
    first at θ = 0; each later candidate ``θ_best + σ z``, ``z ~ N(0, I)``
    (``numpy.random.default_rng(seed)``), replaces the best when its mean J is lower;
    ``σ`` (from ``step``) grows by ``e^{1/3}`` on a success and shrinks by
    ``e^{-1/12}`` otherwise (the one-fifth rule). Returns a :class:`TuningResult`."""
    check_positive(step, "step")
    steps = _steps(budget, len(t_f))
    rng = np.random.default_rng(seed)
    best_theta, best, sigma = np.zeros(k), np.inf, float(step)
    log = _Evaluations()
    for i in range(steps):
        theta = best_theta if i == 0 else best_theta + sigma * rng.standard_normal(k)
        mean = log.add(theta, *fn(jnp.asarray(theta), t_f, keys))
        if i > 0:
            sigma *= np.exp(1.0 / 3.0) if mean < best else np.exp(-1.0 / 12.0)
        if mean < best:
            best_theta, best = theta, mean
    return log.result(steps * len(t_f))


def tune_by_cma(
    fn, k: int, t_f, keys, *, budget: int, step: float = 0.5, seed: int = 0,
    population: int | None = None,
) -> TuningResult:  # fmt: skip
    """CMA-ES on θ (``cma.CMAEvolutionStrategy``, mean 0, σ₀ = ``step``): ``budget // B``
    evaluations of ``fn`` (:func:`training_objective` with ``gradient=False``) on the B
    training trials, the first at θ = 0 (as :func:`tune_by_search`'s), then whole
    generations of ``population`` candidates (default CMA's ``4 + ⌊3 ln k⌋``), each
    told its mean J; a last generation the budget cannot fill is evaluated but not
    told. The strategy's own randomness from ``seed`` (CMA's ``seed`` option, ``seed +
    1``: its 0 would mean "from the clock"). Returns a :class:`TuningResult`."""
    check_positive(step, "step")
    steps = _steps(budget, len(t_f))
    opts = {"seed": int(seed) + 1, "verbose": -9}
    if population is not None:
        opts["popsize"] = check_int(population, "population", minimum=2)
    es = cma.CMAEvolutionStrategy(np.zeros(k), float(step), opts)
    log = _Evaluations()

    def evaluate(theta):
        return log.add(theta, *fn(jnp.asarray(theta), t_f, keys))

    evaluate(np.zeros(k))
    while len(log.history) < steps:
        candidates = es.ask()
        room = steps - len(log.history)
        values = [evaluate(c) for c in candidates[:room]]
        if len(values) == len(candidates):
            es.tell(candidates, values)
    return log.result(steps * len(t_f))


class _Evaluations:
    """A tuner's record: per evaluation of θ the batch's mean J, its failed trials and
    θ; :meth:`result` picks the best evaluated."""

    def __init__(self):
        self.history, self.failures, self.thetas = [], [], []

    def add(self, theta, value, parts) -> float:
        """Record one evaluation (``fn``'s outputs ``value (B,)``, ``parts``); its mean J."""
        self.history.append(float(jnp.mean(value)))
        self.failures.append(int(jnp.sum(parts.failed)))
        self.thetas.append(np.asarray(theta, float))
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
        )
