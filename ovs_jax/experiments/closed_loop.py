"""``ovs tune --closed-loop``: tune OVS, PBVS and IBVS on closed-loop trials with one
budget, then compare them on held-out seeds (an edge module: file I/O, progress).

For each method, the tuners of :mod:`ovs_jax.simulation.tuning` (by default Adam on
the closed-loop gradient and a derivative-free (1+1) evolution strategy; CMA-ES on
request) spend the same number of training-trial evaluations on the same objective
(:class:`~ovs_jax.simulation.differentiable.ClosedLoopObjective`) over training
seeds disjoint from the held-out ones; the method's tuned parameters are those of
the tuner with the lower training objective. They are written to
``parameters.json`` (:mod:`.parameters`), and the ideal speed sweep runs on the
held-out seeds with the defaults (``default/``) and with them (``tuned/``);
``table.md`` puts each method's tuned row beside its default row.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ..planning.constraints import MinAltitude
from ..runtime import prepare_worker
from ..servoing.ibvs import IBVSGains
from ..simulation.differentiable import ClosedLoopObjective, tight_options
from ..simulation.ideal import ideal_scene
from ..simulation.sensing import SensorErrors
from ..simulation.tuning import (
    BATCHINGS,
    PARAMETER_NAMES,
    TUNED_METHODS,
    loop_params,
    training_objective,
    tune_by_cma,
    tune_by_gradient,
    tune_by_search,
)
from ..simulation.types import MPCOptions, check_trial_inputs
from ..validation import check_int, check_positive
from ..vehicles.quadrotor.weights import Weights
from .dispatch import run_tasks
from .experiment import FOV_METHOD, method_options
from .folders import claim_result_folder
from .parameters import parameters_from_dict, parameters_to_dict, save_parameters
from .scenarios import PAPER_FINAL_TIMES, with_image_weight
from .sweep import SweepConfig, run_sweep, sweep_inputs
from .tuning_report import held_out_table, write_tuning_curves

__all__ = [
    "CLOSED_LOOP_METHODS",
    "DEFAULT_TUNERS",
    "TRAINING_GRADIENTS",
    "TUNERS",
    "ClosedLoopTuning",
    "run_closed_loop_tuning",
    "sweep_scene",
    "tune_method",
    "tuning_settings",
]

CLOSED_LOOP_METHODS = (*TUNED_METHODS[:2], FOV_METHOD, *TUNED_METHODS[2:])
"""The methods a closed-loop tuning can tune: OVS, PBVS, PBVS with the hard
field-of-view constraint (:data:`~ovs_jax.experiments.experiment.FOV_CONSTRAINT` in
every plan, training and held-out alike; PBVS's parameters) and IBVS."""

TUNERS = ("gradient", "search", "cma")
"""Adam on the closed-loop gradient; the derivative-free (1+1) evolution strategy;
CMA-ES (the ``cma`` package)."""
DEFAULT_TUNERS = ("gradient", "search")
"""The tuners a :class:`ClosedLoopTuning` runs unless told."""
TRAINING_GRADIENTS = ("implicit", "unrolled")
"""The loops a training can fly (:attr:`ClosedLoopTuning.gradient`): tight re-plans
under the implicit rule, or the loop as flown, unrolled."""


@dataclasses.dataclass(frozen=True)
class ClosedLoopTuning:
    """What :func:`run_closed_loop_tuning` runs.

    Attributes:
      methods: subset of :data:`CLOSED_LOOP_METHODS` (default ``("ovs", "pbvs",
        "ibvs")``).
      final_times: training t_f [s] (the paper's slowest and fastest by default).
      seeds: training seeds (disjoint from the held-out seeds ``0 .. held_out_seeds-1``).
      tuners: which of :data:`TUNERS` run (default :data:`DEFAULT_TUNERS`).
      budget: trial evaluations per method and tuner (a value, or a value and its
        gradient, counts one); a multiple of ``len(final_times) · len(seeds)``, or of
        ``minibatch`` with one.
      tuner_budgets: ``{tuner: evaluations}`` (or its pairs) for tuners whose budget
        is not ``budget`` (each a tuner that runs, the same multiple rule), kept as
        pairs in the tuners' order: a gradient costs several values, so tuners
        compared at equal wall time get their own budgets (:meth:`budget_of`;
        recorded only when set).
      minibatch: None (default): every evaluation of θ runs every training trial
        (final times × seeds); a size dividing that pool: each runs a minibatch of it
        (:class:`~ovs_jax.simulation.tuning.Minibatches`, the same sequence for every
        tuner), and each tuner's final estimate is re-scored on the whole pool.
      num_frames: frames of a training trial (at the re-plan rate); None: enough to
        reach the largest t_f, ``⌈max t_f / Δt⌉``, which the objective's arrival term
        (``objective.goal > 0``) requires.
      learning_rate: Adam's step on the log-multipliers.
      search_step: the evolution strategies' first step σ (the (1+1)-ES and CMA-ES).
      objective: the :class:`~ovs_jax.simulation.differentiable.ClosedLoopObjective`.
      held_out_seeds: seeds of the held-out sweeps (0: no held-out sweep).
      options: the training trials' loop options; None (default) by ``gradient``.
      gradient: with ``options`` None, which loop the training flies and how its
        gradient is taken (:data:`TRAINING_GRADIENTS`): ``"implicit"``, tight
        re-plans (:func:`~ovs_jax.simulation.differentiable.tight_options`:
        converged and polished, so that the implicit rule is the derivative of the
        objective evaluated); ``"unrolled"``, the loop as the held-out sweeps fly it
        (the ideal fidelity's 2 real-time iterations per re-plan), differentiated
        through the iterations that ran.
      workers: processes, each pinned to its own CPU: the methods are tuned in
        parallel, and the held-out sweeps use them too (1: this process).
      clearance: a hard ground clearance [m] in every plan, training and held-out
        (:class:`~ovs_jax.planning.MinAltitude` among the options' constraints; None:
        the paper's unconstrained plans).
      batching: how a training batch runs (:data:`~ovs_jax.simulation.tuning.BATCHINGS`:
        ``"vmap"``, all at once, or ``"map"``, one after the other: with gradients
        about twice as fast per trial; :func:`~ovs_jax.simulation.tuning.training_objective`).
    """

    methods: tuple[str, ...] = TUNED_METHODS
    tuners: tuple[str, ...] = DEFAULT_TUNERS
    final_times: tuple[float, ...] = (4.0, 2.8)
    seeds: tuple[int, ...] = (100,)
    budget: int = 16
    num_frames: int | None = None
    learning_rate: float = 0.3
    search_step: float = 0.5
    objective: ClosedLoopObjective = ClosedLoopObjective()
    held_out_seeds: int = 32
    options: MPCOptions | None = None
    workers: int = 1
    batching: str = "vmap"
    clearance: float | None = None
    gradient: str = "implicit"
    minibatch: int | None = None
    tuner_budgets: tuple[tuple[str, int], ...] = ()

    def __post_init__(self):
        if self.gradient not in TRAINING_GRADIENTS:
            raise ValueError(f"gradient must be one of {TRAINING_GRADIENTS}, got {self.gradient!r}")
        if self.options is None:
            options = (
                tight_options()
                if self.gradient == "implicit"
                else MPCOptions.for_fidelity("ideal", gradient="unrolled")
            )
            object.__setattr__(self, "options", options)
        bad = [m for m in self.methods if m not in CLOSED_LOOP_METHODS]
        if bad or not self.methods or len(set(self.methods)) != len(self.methods):
            raise ValueError(
                f"methods must be distinct names of {CLOSED_LOOP_METHODS}, got {self.methods}"
            )
        object.__setattr__(self, "methods", tuple(self.methods))
        bad = [t for t in self.tuners if t not in TUNERS]
        if bad or not self.tuners or len(set(self.tuners)) != len(self.tuners):
            raise ValueError(f"tuners must be distinct names of {TUNERS}, got {self.tuners}")
        object.__setattr__(self, "tuners", tuple(self.tuners))
        if self.clearance is not None:
            check_positive(self.clearance, "ClosedLoopTuning.clearance")
            object.__setattr__(self, "clearance", float(self.clearance))
            self.held_out_config()  # a clearance the start violates is refused here
        if self.batching not in BATCHINGS:
            raise ValueError(f"batching must be one of {BATCHINGS}, got {self.batching!r}")
        object.__setattr__(self, "final_times", tuple(float(t) for t in self.final_times))
        object.__setattr__(self, "seeds", tuple(int(s) for s in self.seeds))
        if not self.final_times or not self.seeds:
            raise ValueError("final_times and seeds must not be empty")
        held = check_int(self.held_out_seeds, "held_out_seeds", minimum=0)
        if any(0 <= s < held for s in self.seeds):
            raise ValueError(
                f"training seeds {self.seeds} overlap the held-out seeds 0..{held - 1}"
            )
        batch = self.batch
        items = self.tuner_budgets
        items = list(items.items() if isinstance(items, dict) else items)
        own = dict(items)
        if len(own) != len(items) or any(t not in self.tuners for t in own):
            raise ValueError(
                f"tuner_budgets must name each of the tuners that run ({list(self.tuners)}) "
                f"at most once, got {[t for t, _ in items]}"
            )
        pairs = tuple((t, own[t]) for t in self.tuners if t in own)
        object.__setattr__(self, "tuner_budgets", pairs)
        unit, what = batch, f"the {batch} training trials (final_times × seeds)"
        if self.minibatch is not None:
            unit = check_int(self.minibatch, "minibatch", minimum=1)
            if unit > batch or batch % unit:
                raise ValueError(f"minibatch ({unit}) must divide {what}")
            what = f"the minibatch ({unit})"
        for name, value in (
            ("budget", self.budget),
            *((f"{t}'s budget", n) for t, n in own.items()),
        ):
            if check_int(value, name, minimum=1) % unit:
                raise ValueError(f"{name} ({value}) must be a multiple of {what}")
        period = self.options.replan_period
        reach = int(np.ceil(max(self.final_times) / period - 1e-9))
        if self.num_frames is None:
            object.__setattr__(self, "num_frames", reach)
        frames = check_int(self.num_frames, "num_frames", minimum=1)
        if self.objective.goal > 0 and frames < reach:
            raise ValueError(
                f"num_frames ({frames}) must reach the largest t_f ({max(self.final_times)} s:"
                f" {reach} frames at {period} s) for the objective's arrival term (goal > 0)"
            )

    def budget_of(self, tuner: str) -> int:
        """Trial evaluations ``tuner`` spends per method: its ``tuner_budgets``
        entry, else ``budget``."""
        return dict(self.tuner_budgets).get(tuner, self.budget)

    @property
    def batch(self) -> int:
        """Training trials per evaluation of θ."""
        return len(self.final_times) * len(self.seeds)

    def constraints(self, method: str) -> tuple:
        """The constraints every plan of ``method`` keeps beyond ``options``': the
        clearance (if set), then for :data:`FOV_METHOD` its field of view."""
        base = () if self.clearance is None else (MinAltitude(self.clearance),)
        return method_options(MPCOptions(constraints=base), method).constraints

    def held_out_config(self, tuned=None) -> SweepConfig:
        """The held-out ideal sweep (the paper's seven t_f, seeds
        ``0 .. held_out_seeds-1``, every plan under the clearance, if set), flying the
        defaults or the parameters file ``tuned``."""
        clearance = self.constraints("ovs")  # the sweep adds FOV_METHOD's own
        return SweepConfig(
            fidelity="ideal",
            **({"options": MPCOptions.for_fidelity("ideal", constraints=clearance)}
               if clearance else {}),
            methods=self.methods,
            seeds=max(self.held_out_seeds, 1),
            final_times=PAPER_FINAL_TIMES,
            tuned=tuned,
            workers=self.workers,
        )  # fmt: skip

    def plan_options(self, method: str) -> MPCOptions:
        """The training trials' loop options of ``method``: ``options`` with
        :meth:`constraints` added."""
        extra = self.constraints(method)
        if not extra:
            return self.options
        return self.options.replace(constraints=(*self.options.constraints, *extra))


def _tuned_as(method: str) -> str:
    """The :mod:`ovs_jax.simulation.tuning` method whose parameters ``method`` tunes
    (PBVS's for :data:`FOV_METHOD`, whose constraint is in its options)."""
    return "pbvs" if method == FOV_METHOD else method


def _base(method: str, scenario) -> object:
    """What ``method`` flies by default: the vehicle's weights (OVS), with H = 0
    (PBVS, PBVS-FOV), or the IBVS gains."""
    weights = scenario.vehicle.default_weights()
    method = _tuned_as(method)
    if method == "pbvs":
        return with_image_weight(weights, 0.0)
    return IBVSGains() if method == "ibvs" else weights


def _concrete(method: str, theta, base):
    """The host :class:`~ovs_jax.Weights` or :class:`~ovs_jax.servoing.IBVSGains` at θ."""
    method = _tuned_as(method)
    params = loop_params(method, jnp.asarray(theta), base)
    if method == "ibvs":
        g = params.gains
        return IBVSGains(**{f.name: float(getattr(g, f.name)) for f in dataclasses.fields(g)})
    w = params.weights
    return Weights(**{f.name: np.asarray(getattr(w, f.name)) for f in dataclasses.fields(w)})


def sweep_scene():
    """``(Scenario, IdealScene)`` of the quadrotor's ideal sweep: the default scenario
    and the goal image's landmarks in its scene, as one ideal trial measures them."""
    scenario, landmarks = sweep_inputs(SweepConfig(fidelity="ideal"))
    pts, gpix = check_trial_inputs(scenario, landmarks, [])
    return scenario, ideal_scene(scenario, pts, gpix)


def tune_method(config: ClosedLoopTuning, method: str) -> tuple[str, dict, dict]:
    """Tune one method of ``config`` with its tuners (in whatever process: a picklable
    task of :func:`run_closed_loop_tuning`). Returns ``(method, its tuned parameters
    as in parameters.json, its summary: each tuner's histories, the chosen one)``."""
    scenario, fixed = sweep_scene()
    t_f = jnp.asarray([t for t in config.final_times for _ in config.seeds])
    keys = jnp.stack([jax.random.PRNGKey(s) for _ in config.final_times for s in config.seeds])
    base = _base(method, scenario)
    names = PARAMETER_NAMES[_tuned_as(method)]
    runs = {}

    def objective(gradient: bool):
        return training_objective(
            _tuned_as(method),
            base,
            config.plan_options(method),
            fixed,
            SensorErrors(),
            num_frames=config.num_frames,
            objective=config.objective,
            gradient=gradient,
            batching=config.batching,
        )

    default_objective = None  # θ = 0's (each tuner starts there): the first tuner's
    for tuner in config.tuners:
        batches = dict(budget=config.budget_of(tuner), minibatch=config.minibatch)
        start = time.perf_counter()
        fn = objective(tuner == "gradient")
        if tuner == "gradient":
            # with minibatches the final θ is re-scored by a value-only call
            score = None if config.minibatch is None else objective(False)
            res = tune_by_gradient(
                fn, len(names), t_f, keys, learning_rate=config.learning_rate, score=score,
                **batches,
            )  # fmt: skip
        else:
            search = tune_by_cma if tuner == "cma" else tune_by_search
            res = search(fn, len(names), t_f, keys, step=config.search_step, **batches)
        runs[tuner] = {
            "best": res.best,
            "theta": res.theta.tolist(),
            "history": res.history,
            "failures": res.failures,
            "nonfinite_gradients": res.nonfinite,
            "evaluations": res.evaluations,
            "wall_s": time.perf_counter() - start,
            # per evaluation, seconds since this tuner began (its compile included)
            "times_s": [t - start for t in res.times],
            **({} if res.start is None else {"start": res.start}),
        }
        if default_objective is None:
            default_objective = res.initial
        print(
            f"{method} {tuner}: training J {res.initial:.2f} -> best {res.best:.2f} "
            f"({res.evaluations} trial evaluations, {runs[tuner]['wall_s']:.0f} s)",
            file=sys.stderr,
            flush=True,
        )
    chosen = min(config.tuners, key=lambda t: runs[t]["best"])
    tuned = _concrete(method, runs[chosen]["theta"], base)
    summary = {
        "parameters": list(names),
        "chosen": chosen,
        "default_objective": default_objective,  # with minibatches: over the whole pool
        "tuners": runs,
    }
    return method, parameters_to_dict({method: tuned})[method], summary


def tuning_settings(config: ClosedLoopTuning) -> dict:
    """What every method's tuning depends on besides the method (a resumed
    ``parameters.json`` must have been written with the same)."""
    return dict(
        vehicle="quadrotor",
        objective=dataclasses.asdict(config.objective),
        budget=config.budget,
        tuners=list(config.tuners),
        training_final_times=list(config.final_times),
        training_seeds=list(config.seeds),
        num_frames=config.num_frames,
        learning_rate=config.learning_rate,
        search_step=config.search_step,
        batching=config.batching,
        clearance=config.clearance,
        options=config.options.to_dict(),
        held_out_seeds=config.held_out_seeds,
        # only when set: a tuning without minibatches reads as one written before them
        **({} if config.minibatch is None else {"minibatch": config.minibatch}),
        **({"tuner_budgets": dict(config.tuner_budgets)} if config.tuner_budgets else {}),
    )


def _resumed(config: ClosedLoopTuning, path: Path) -> tuple[dict, dict]:
    """The methods of ``config`` already tuned in ``path`` (values, summaries)."""
    doc = json.loads(path.read_text())
    summary = doc.get("tuning", {})
    expected = json.loads(json.dumps(tuning_settings(config)))
    if {k: summary.get(k) for k in expected} != expected:
        raise ValueError(f"{path} was tuned with other settings: cannot resume it")
    done = [m for m in config.methods if m in doc.get("methods", {})]
    return {m: doc["methods"][m] for m in done}, {m: summary["methods"][m] for m in done}


def run_closed_loop_tuning(
    config: ClosedLoopTuning,
    out_dir,
    *,
    progress: bool = True,
    resume: bool = False,
    overwrite: bool = False,
) -> dict:
    """Tune every method of ``config`` with its tuners (:func:`tune_method`; the
    methods on ``config.workers`` processes), write ``parameters.json``, then
    (``held_out_seeds`` > 0) the held-out ideal sweeps ``default/`` and ``tuned/``
    and ``table.md`` into ``out_dir``. With ``resume``, the methods an existing
    ``parameters.json`` of the same settings holds are kept and the others tuned
    (each method's tuning depends only on the method and the settings). Returns the
    tuning summary (what ``parameters.json`` holds under ``"tuning"``).

    The output folder is claimed before any work
    (:func:`~ovs_jax.experiments.folders.claim_result_folder`): it must be writable,
    and a folder holding a result set is written into only with ``overwrite`` (which
    replaces it) or ``resume`` (same settings).

    Raises:
      RuntimeError: a method's tuning raised (its traceback in the message).
      ValueError: ``out_dir`` holds a result set and neither ``resume`` nor
        ``overwrite``; ``resume`` of a ``parameters.json`` of other settings.
      OSError: ``out_dir`` cannot be written.
    """
    settings = json.loads(json.dumps(tuning_settings(config), allow_nan=False))
    claim = claim_result_folder(
        out_dir,
        "tuning",
        settings,
        resume=resume and (Path(out_dir) / "parameters.json").exists(),
        overwrite=overwrite,
        result_file="parameters.json",
    )
    out = claim.out
    tuned, summary = {}, {"methods": {}}
    if claim.resumed:
        tuned, summary["methods"] = _resumed(config, out / "parameters.json")
    todo = [m for m in config.methods if m not in tuned]
    outcomes = run_tasks(
        functools.partial(tune_method, config),
        todo,
        workers=max(1, min(config.workers, len(todo))),
        setup=prepare_worker,
    )
    for outcome in outcomes:
        if outcome.error is not None:
            raise RuntimeError(f"tuning {outcome.task} failed:\n{outcome.error}")
        method, values, entry = outcome.value
        tuned[method] = values
        summary["methods"][method] = entry
    summary["methods"] = {m: summary["methods"][m] for m in config.methods}
    summary.update(tuning_settings(config))
    values = parameters_from_dict({m: tuned[m] for m in config.methods})
    path = save_parameters(out / "parameters.json", values, summary, settings)
    write_tuning_curves(out / "curves.png", summary)
    if config.held_out_seeds:
        sweeps = {}
        for name, file in (("default", None), ("tuned", str(path))):
            cfg = config.held_out_config(file)
            sweeps[name] = run_sweep(cfg, out / name, overwrite=True, progress=progress)
        (out / "table.md").write_text(held_out_table(sweeps["default"], sweeps["tuned"], summary))
    return summary
