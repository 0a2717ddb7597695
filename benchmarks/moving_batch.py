"""A batch of moving-target trials is one compiled call, and it equals the trials run
one at a time.

Runs B ideal moving-target trials (OVS with the scenario's tuned H, the platform at
2 m/s on the straight road, seeds 0..B-1) as one jitted, vmapped call, then each
trial alone (a batch of one: another compiled program), and prints the largest
difference of the recorded rows (positions, controls, image errors) and of the
meeting errors, and the time per trial of each way (after compilation; one process,
interleaved: the batch, then the singles, ``--rounds`` times, medians).

    python benchmarks/moving_batch.py [--trials 32] [--rounds 3]
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
from report import report

jax.config.update("jax_enable_x64", True)

from ovs_jax.experiments.scenarios import (  # noqa: E402
    MOVING_IMAGE_WEIGHT,
    moving_loop_options,
    with_image_weight,
)
from ovs_jax.simulation.ideal import stack_trees  # noqa: E402
from ovs_jax.simulation.ideal_loop import trials_fn  # noqa: E402
from ovs_jax.simulation.moving import (  # noqa: E402
    MovingScenario,
    TargetControllerSpec,
    meeting_errors,
    moving_scene,
)
from ovs_jax.simulation.sensing import SensorErrors  # noqa: E402
from ovs_jax.vehicles.defaults import default_vehicle  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=32)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--speed", type=float, default=2.0)
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    options = moving_loop_options()
    scenario = MovingScenario(speed=args.speed, follow_time=options.margin)
    fixed = moving_scene(scenario)
    b = args.trials
    spec = TargetControllerSpec("mpc", scenario.offset)
    fn = trials_fn(options.num_replans(scenario.meet_time), 1, spec, shared_start=False)
    w = with_image_weight(default_vehicle().default_weights(), MOVING_IMAGE_WEIGHT)
    dtype = jnp.result_type(float)

    def inputs(seeds):
        return (
            jnp.full(len(seeds), scenario.meet_time),
            stack_trees([w] * len(seeds)),
            jnp.stack([jax.random.PRNGKey(s) for s in seeds]),
            stack_trees([SensorErrors()] * len(seeds), dtype),
            fixed,
            options,
        )

    batch_args = inputs(list(range(b)))
    single_args = [inputs([s]) for s in range(b)]
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*batch_args))
    jax.block_until_ready(fn(*single_args[0]))
    compile_s = time.perf_counter() - t0
    batch_times, single_times = [], []
    for _ in range(args.rounds):
        t0 = time.perf_counter()
        batch = jax.block_until_ready(fn(*batch_args))
        batch_times.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        singles = [jax.block_until_ready(fn(*a)) for a in single_args]
        single_times.append(time.perf_counter() - t0)
    batch = jax.tree_util.tree_map(np.asarray, batch)
    singles = [jax.tree_util.tree_map(np.asarray, s) for s in singles]
    worst = 0.0
    for field in ("positions", "controls", "gt_error", "error"):
        got = getattr(batch.rows, field)
        want = np.concatenate([getattr(s.rows, field) for s in singles])
        diff = np.nanmax(np.abs(got - want))
        scale = max(np.nanmax(np.abs(want)), 1.0)
        worst = max(worst, diff / scale)
        print(f"  rows.{field}: max |batch - single| = {diff:.3g}")
    e_batch = meeting_errors(batch, scenario, options)
    e_single = [meeting_errors(s, scenario, options) for s in singles]
    for key in ("position", "velocity"):
        want = np.concatenate([e[key] for e in e_single])
        print(
            f"  meeting {key}: max |batch - single| = {np.nanmax(np.abs(e_batch[key] - want)):.3g}"
        )
    same_failures = bool(np.all(batch.failed == np.concatenate([s.failed for s in singles])))
    print(
        f"{b} trials, {scenario.speed} m/s: one call {np.median(batch_times):.2f} s "
        f"({np.median(batch_times) / b * 1e3:.0f} ms/trial), one at a time "
        f"{np.median(single_times):.2f} s ({np.median(single_times) / b * 1e3:.0f} ms/trial); "
        f"largest relative row difference {worst:.3g}; same failures: {same_failures}; "
        f"compile (both programs) {compile_s:.0f} s; one pinned core, {args.rounds} rounds"
    )


if __name__ == "__main__":
    with report("moving_batch"):
        main()
