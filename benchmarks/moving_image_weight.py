"""Tune OVS's image weight H (and the horizon floor) for the moving-target scenario on
training seeds.

The paper's H = 0.01 was tuned for a goal at rest. Here every candidate H flies the
hardest cell of the moving-target sweep (the platform at 3 m/s on the straight road)
on training seeds (100, 101, ...: disjoint from the sweep's seeds 0..31), and the
script prints per H the failures, the meeting errors and the effort. The sweep's
tuned weight (``ovs_jax.experiments.scenarios.MOVING_IMAGE_WEIGHT``) is the
largest H without a failure. One compiled batch serves every H (the weights are data).

    python benchmarks/moving_image_weight.py [--speeds 1 2 3] [--seeds 16]
        [--weights 0.01 0.001 0] [--min-horizon 0.3] [--yaw-rate 0] [--noise 1]
        [--meeting hold|recede|shrink] [--follow-horizon 1.0]
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
from report import report

jax.config.update("jax_enable_x64", True)

from ovs_jax.experiments.scenarios import (  # noqa: E402
    MOVING_FOLLOW_TIME,
    MOVING_MIN_HORIZON,
    with_image_weight,
)
from ovs_jax.planning.constraints import vehicle_control_bounds  # noqa: E402
from ovs_jax.simulation.ideal import stack_trees  # noqa: E402
from ovs_jax.simulation.ideal_loop import trials_fn  # noqa: E402
from ovs_jax.simulation.moving import (  # noqa: E402
    MovingScenario,
    TargetControllerSpec,
    meeting_errors,
    moving_scene,
)
from ovs_jax.simulation.sensing import SensorErrors  # noqa: E402
from ovs_jax.simulation.types import MPCOptions  # noqa: E402
from ovs_jax.vehicles.defaults import default_vehicle  # noqa: E402

CANDIDATES = (0.01, 0.003, 0.001, 0.0003)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=8)
    parser.add_argument("--speeds", type=float, nargs="+", default=(3.0,))
    parser.add_argument("--min-horizon", type=float, default=MOVING_MIN_HORIZON)
    parser.add_argument("--weights", type=float, nargs="+", default=CANDIDATES)
    parser.add_argument("--yaw-rate", type=float, default=0.0)
    parser.add_argument(
        "--iterations", type=int, default=2, help="real-time iterations (0: converge)"
    )
    parser.add_argument("--first-seed", type=int, default=100)
    parser.add_argument("--noise", type=float, default=1.0, help="force noise σ [N]")
    parser.add_argument(
        "--control-bounds", action="store_true", help="plan within the thrust and tilt limits"
    )
    parser.add_argument(
        "--meeting",
        choices=("hold", "recede", "shrink"),
        default="hold",
        help="the rule in the last min_horizon before t_f (MovingTarget.meeting)",
    )
    parser.add_argument(
        "--follow-horizon",
        type=float,
        default=None,
        help="re-plan horizon after t_f [s] (MovingTarget.follow_horizon)",
    )
    args = parser.parse_args()
    options = MPCOptions(
        min_horizon=args.min_horizon,
        margin=MOVING_FOLLOW_TIME,
        realtime_iterations=args.iterations or None,
        force_noise_std=args.noise,
        constraints=(vehicle_control_bounds(default_vehicle()),) if args.control_bounds else (),
    )

    def scenario_at(speed):
        return MovingScenario(speed=speed, yaw_rate=args.yaw_rate, follow_time=options.margin)

    scenario = scenario_at(args.speeds[0])
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    keys = jnp.stack([jax.random.PRNGKey(s) for s in seeds])
    errors = stack_trees([SensorErrors()] * len(seeds), jnp.result_type(float))
    spec = TargetControllerSpec(
        "mpc", scenario.offset, meeting=args.meeting, follow_horizon=args.follow_horizon
    )
    fn = trials_fn(options.num_replans(scenario.meet_time), 1, spec, shared_start=False)
    t_f = jnp.full(len(seeds), scenario.meet_time)
    base = default_vehicle().default_weights()
    print(
        f"yaw rate {args.yaw_rate} rad/s, seeds {seeds[0]}..{seeds[-1]}, "
        f"force noise {args.noise} N, min_horizon {args.min_horizon} s, "
        f"real-time iterations {args.iterations or 'converge'}, "
        f"meeting rule {args.meeting}, follow horizon {args.follow_horizon}"
    )
    print(
        "| speed | H | failed | position at t_f (m) | velocity at t_f (m/s) | "
        "velocity ≤ 0.10 m/s | largest velocity error (m/s) | following rms (m) | fewest |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for speed, h in [(v, h) for v in args.speeds for h in args.weights]:
        scenario = scenario_at(speed)
        fixed = moving_scene(scenario)
        w = stack_trees([with_image_weight(base, h)] * len(seeds))
        t0 = time.perf_counter()
        trace = jax.tree_util.tree_map(np.asarray, fn(t_f, w, keys, errors, fixed, options))
        err = meeting_errors(trace, scenario, options)
        fewest = int(trace.rows.count[:, :].min()) if not trace.failed.any() else 0
        print(
            f"| {speed:g} | {h:g} | {int(trace.failed.sum())}/{len(seeds)} | "
            f"{np.nanmean(err['position']):.3f} | {np.nanmean(err['velocity']):.3f} | "
            f"{int(np.sum(err['velocity'] <= 0.10))}/{len(seeds)} | "
            f"{np.nanmax(err['velocity']):.3f} | {np.nanmean(err['follow_position']):.3f} | "
            f"{fewest} |  ({time.perf_counter() - t0:.1f} s)"
        )


if __name__ == "__main__":
    with report("moving_image_weight"):
        main()
