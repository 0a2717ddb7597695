"""The streaming servo's tick on this machine: construction (the compiles), then the
time of each tick split into sensing (SIFT, ratio test, RANSAC PnP) and planning (the
warm re-plan of the rendered loop's options), against the re-plan period it must fit.

The frames are the first frames of a rendered OVS trial of the default scenario
(t_f = 4 s, seed 0), fed to ``ovs_jax.Servo`` with their states and times, one
pinned core, medians over the ticks. ::

    python benchmarks/servo_tick.py [--frames 20] [--detector sift|orb] [--write]
"""

from __future__ import annotations

import argparse
import math
import os
import time

import jax
import numpy as np
from report import report

jax.config.update("jax_enable_x64", True)

import ovs_jax as ov  # noqa: E402
from ovs_jax.geometry.rotations import yaw_rotation  # noqa: E402
from ovs_jax.world import Renderer, load_scene, packaged_scene_path  # noqa: E402
from ovs_jax.world.scene import DEFAULT_SCENE  # noqa: E402


class _Enough(Exception):
    pass


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--detector", default="sift", choices=("sift", "orb"))
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    scenario = ov.Scenario.default()
    renderer = Renderer(load_scene(packaged_scene_path(DEFAULT_SCENE)), scenario.camera)
    goal = renderer(np.asarray(scenario.goal.position), np.asarray(yaw_rotation(0.0)))
    landmarks = ov.perception.goal_landmarks(
        goal.bgr, goal.depth, scenario.camera, scenario.goal, max_landmarks=100
    )
    events = []

    def observe(event):
        events.append(event)
        if len(events) == args.frames:
            raise _Enough

    try:
        ov.simulation.run_rendered_trial(
            scenario, renderer, goal.bgr, landmarks, 4.0, ov.Weights(), 0,
            observer=observe, detector=args.detector,
        )  # fmt: skip
    except _Enough:
        pass
    views = [renderer(np.asarray(e.state.position), np.asarray(e.state.rotation)) for e in events]
    t0 = time.perf_counter()
    servo = ov.Servo(goal.bgr, scenario.camera, t_f=4.0, deadline=math.inf, detector=args.detector)
    build = time.perf_counter() - t0
    ticks = [
        servo.tick(v.bgr, v.depth, e.state, e.time) for v, e in zip(views, events, strict=True)
    ]
    period = servo.options.replan_period
    med = {k: float(np.median([t.timing[k] for t in ticks[1:]])) for k in ticks[0].timing}
    flown = sum(t.replanned for t in ticks)
    print(
        f"Servo ({args.detector}, rendered-loop options: re-plans to convergence): built and "
        f"compiled in {build:.1f} s; first tick {ticks[0].timing['total_s'] * 1e3:.0f} ms "
        f"(no compile)."
    )
    print(
        f"{len(ticks) - 1} later ticks, medians: sense {med['sense_s'] * 1e3:.0f} ms, plan "
        f"{med['plan_s'] * 1e3:.1f} ms, total {med['total_s'] * 1e3:.0f} ms = "
        f"{med['total_s'] / period:.2f}x the {period * 1e3:.0f} ms re-plan period; "
        f"{flown}/{len(ticks)} re-plans flown (no deadline); one pinned core."
    )


if __name__ == "__main__":
    with report("servo_tick"):
        main()
