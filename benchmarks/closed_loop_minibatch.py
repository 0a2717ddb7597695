"""The gradient of a minibatch of closed-loop trials in one call: the training
objective of ``ovs tune --closed-loop`` (``ovs_jax.simulation.tuning.training_objective``,
one jitted program) over B (seed, t_f) trials of the ideal default scenario, OVS
with the loop's own re-plans (k = 2 real-time iterations differentiated unrolled,
the cold plans by the implicit rule: ``MPCOptions()``'s default rule), the failure
margins in the objective, the seeds 100, 101, ... and the paper's seven t_f taken
in turn, every trial flown to the largest t_f (40 frames).

Four ways to run the batch, timed on this machine's two cores, interleaved call by
call, ``--rounds`` medians, with XLA's temporaries of each program:

* ``vmap``, one device: every trial in one vectorised program (the baseline);
* ``map``, one device: the trials one after the other (``lax.map``);
* ``map``, sharded over two devices: each device (one per core, XLA's
  ``--xla_force_host_platform_device_count=2``, set by this script) runs its half
  of the trials one after the other (``lax.map``), each frame checkpointed;
* the same without the checkpoints (each trial's whole tape, one trial at a time).

and the forward batch (``vmap``) as the reference. ::

    python benchmarks/closed_loop_minibatch.py [--trials 32] [--rounds 3] [--write]
"""

from __future__ import annotations

import argparse
import os

os.environ["XLA_FLAGS"] = (
    os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
).strip()  # before JAX starts: one CPU device per core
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
    contenders = {
        "forward, vmap, 1 device": dict(gradient=False),
        "value-and-grad, vmap, 1 device": dict(gradient=True),
        "value-and-grad, map, 1 device": dict(gradient=True, batching="map"),
        "value-and-grad, map, 2 devices": dict(gradient=True, batching="map", devices=2),
        "value-and-grad, map, 2 devices, no checkpoints": dict(
            gradient=True, batching="map", devices=2, checkpoint=False
        ),
    }
    programs, compile_s = {}, {}
    for name, how in contenders.items():
        fn = training_objective(
            "ovs", weights, options, fixed, SensorErrors(), num_frames=frames,
            objective=objective, **how,
        )  # fmt: skip
        t0 = time.perf_counter()
        programs[name] = fn.lower(theta, t_f, keys).compile()
        compile_s[name] = time.perf_counter() - t0
    print(
        f"{args.trials} ideal OVS trials (seeds 100..{99 + args.trials}, t_f the paper's seven "
        f"in turn), {frames} frames each, {fixed.points.shape[0]} landmarks, k = "
        f"{options.realtime_iterations} real-time re-plans unrolled, failure margins in the "
        f"objective; {os.cpu_count()} cores, {jax.device_count()} JAX CPU devices; median of "
        f"{args.rounds}, interleaved:"
    )
    times = {name: [] for name in programs}
    outs = {}
    for _ in range(args.rounds):
        for name, fn in programs.items():
            start = time.perf_counter()
            outs[name] = jax.block_until_ready(fn(theta, t_f, keys))
            times[name].append(time.perf_counter() - start)
    forward = statistics.median(times["forward, vmap, 1 device"])
    print("program | compile [s] | time [s] | per trial [s] | / forward | XLA temporaries [MiB]")
    for name, c in programs.items():
        med = statistics.median(times[name])
        mem = c.memory_analysis().temp_size_in_bytes / 2**20
        print(
            f"{name} | {compile_s[name]:.0f} | {med:.2f} | {med / args.trials:.3f} | "
            f"{med / forward:.1f} | {mem:.0f}"
        )
    base = outs["value-and-grad, vmap, 1 device"]
    for name in list(programs)[2:]:
        diff = float(np.max(np.abs(np.asarray(outs[name][2]) - np.asarray(base[2]))))
        scale = float(np.max(np.abs(np.asarray(base[2]))))
        print(f"{name}: gradients within {diff / scale:.1e} (relative) of the vmap baseline")
    value, parts, grad, nonfinite = base
    mean_grad = np.asarray(grad).mean(0)
    print(
        f"mean J {float(jnp.mean(value)):.2f}, failed {int(np.asarray(parts.failed).sum())}/"
        f"{args.trials}, non-finite gradients {int(np.asarray(nonfinite).sum())}, failure margin "
        f"term {float(jnp.mean(parts.margin)):.4f}; mean dJ/dθ "
        + ", ".join(f"{n} {g:+.3g}" for n, g in zip(PARAMETER_NAMES["ovs"], mean_grad, strict=True))
    )


if __name__ == "__main__":
    with report("closed_loop_minibatch"):
        main()
