"""The gradient of a minibatch of closed-loop trials in one call: the training
objective of ``ovs tune --closed-loop`` (``ovs_jax.simulation.tuning.training_objective``,
one ``vmap``-ped, jitted program) over B (seed, t_f) trials of the ideal default
scenario, OVS with the loop's own re-plans (k = 2 real-time iterations differentiated
unrolled, the cold plans by the implicit rule: ``MPCOptions()``'s default rule),
every frame under ``jax.checkpoint`` (reverse mode stores one loop state per frame
and trial), the seeds 100, 101, ... and the paper's seven t_f taken in turn, every
trial flown to the largest t_f (40 frames).

Timed on both cores (XLA's own threads), the forward batch and its value-and-grad
interleaved call by call, ``--rounds`` medians; XLA's temporaries of each program. ::

    python benchmarks/closed_loop_minibatch.py [--trials 32] [--rounds 3] [--write]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np
from report import report

jax.config.update("jax_enable_x64", True)

from ovs_jax.experiments.closed_loop import sweep_scene  # noqa: E402
from ovs_jax.experiments.scenarios import PAPER_FINAL_TIMES  # noqa: E402
from ovs_jax.simulation.differentiable import ClosedLoopObjective, FailureMargins  # noqa: E402
from ovs_jax.simulation.sensing import SensorErrors  # noqa: E402
from ovs_jax.simulation.tuning import PARAMETER_NAMES, training_objective  # noqa: E402
from ovs_jax.simulation.types import MPCOptions  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=32)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    scenario, fixed = sweep_scene()
    options = MPCOptions()
    t_f = jnp.asarray([PAPER_FINAL_TIMES[i % len(PAPER_FINAL_TIMES)] for i in range(args.trials)])
    keys = jnp.stack([jax.random.PRNGKey(100 + i) for i in range(args.trials)])
    frames = int(np.ceil(max(PAPER_FINAL_TIMES) / options.replan_period - 1e-9))
    objective = ClosedLoopObjective(margins=FailureMargins())
    weights = scenario.vehicle.default_weights()
    theta = jnp.zeros(len(PARAMETER_NAMES["ovs"]))
    programs = {}
    compile_s = {}
    for name, gradient in (("forward", False), ("value_and_grad", True)):
        fn = training_objective(
            "ovs", weights, options, fixed, SensorErrors(), num_frames=frames,
            objective=objective, gradient=gradient,
        )  # fmt: skip
        t0 = time.perf_counter()
        programs[name] = fn.lower(theta, t_f, keys).compile()
        compile_s[name] = time.perf_counter() - t0
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    print(
        f"{args.trials} ideal OVS trials (seeds 100..{99 + args.trials}, t_f the paper's seven "
        f"in turn), {frames} frames each, {fixed.points.shape[0]} landmarks, k = "
        f"{options.realtime_iterations} real-time re-plans unrolled, checkpointed frames, "
        f"failure margins in the objective; {cores} cores; compile: forward "
        f"{compile_s['forward']:.0f} s, value-and-grad {compile_s['value_and_grad']:.0f} s"
    )
    times = {name: [] for name in programs}
    for _ in range(args.rounds):
        for name, fn in programs.items():
            start = time.perf_counter()
            out = jax.block_until_ready(fn(theta, t_f, keys))
            times[name].append(time.perf_counter() - start)
    value, parts, grad, nonfinite = out
    med = {k: statistics.median(v) for k, v in times.items()}
    print(
        f"time (median of {args.rounds}): forward {med['forward']:.2f} s, value-and-grad "
        f"{med['value_and_grad']:.2f} s ({med['value_and_grad'] / args.trials:.3f} s a trial), "
        f"ratio {med['value_and_grad'] / med['forward']:.2f}"
    )
    for name, c in programs.items():
        mem = c.memory_analysis()
        print(f"memory {name}: XLA temporaries {mem.temp_size_in_bytes / 2**20:.1f} MiB")
    failed = np.asarray(parts.failed)
    mean_grad = np.asarray(grad).mean(0)
    print(
        f"mean J {float(jnp.mean(value)):.2f}, failed {int(failed.sum())}/{args.trials}, "
        f"non-finite gradients {int(np.asarray(nonfinite).sum())}, failure margin term "
        f"{float(jnp.mean(parts.margin)):.4f}; mean dJ/dθ "
        + ", ".join(f"{n} {g:+.3g}" for n, g in zip(PARAMETER_NAMES["ovs"], mean_grad, strict=True))
    )


if __name__ == "__main__":
    with report("closed_loop_minibatch"):
        main()
