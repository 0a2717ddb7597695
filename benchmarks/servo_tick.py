"""The streaming servo's tick on this machine, SIFT and ORB interleaved frame by frame:
construction (the compiles), then each tick's time split into sensing (features,
ratio test, RANSAC PnP) and planning (the warm re-plan of the rendered loop's
options), against the re-plan period it must fit and against its floor measured in the
same run: OpenCV's ``detectAndCompute`` alone on the same frame with the same cap.

The frames are the first frames of a rendered OVS trial of the default scenario
(t_f = 4 s, seed 0, 640x480), fed to one ``ovs_jax.Servo`` per detector with their
states and times; one pinned core; medians and p99 over the ticks after the first. ::

    python benchmarks/servo_tick.py [--frames 40] [--max-features 1000] [--write]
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
from ovs_jax.perception.features import make_detector, to_gray_uint8  # noqa: E402
from ovs_jax.world import Renderer, load_scene, packaged_scene_path  # noqa: E402
from ovs_jax.world.scene import DEFAULT_SCENE  # noqa: E402

DETECTORS = ("sift", "orb")


class _Enough(Exception):
    pass


def _rendered_frames(scenario, renderer, goal, count):
    """The images, depths, states and times of the first ``count`` frames of a rendered
    OVS trial (t_f = 4 s, seed 0)."""
    landmarks = ov.perception.goal_landmarks(
        goal.bgr, goal.depth, scenario.camera, scenario.goal, max_landmarks=100
    )
    events = []

    def observe(event):
        events.append(event)
        if len(events) == count:
            raise _Enough

    try:
        ov.simulation.run_rendered_trial(
            scenario, renderer, goal.bgr, landmarks, 4.0, ov.Weights(), 0, observer=observe
        )
    except _Enough:
        pass
    views = [renderer(np.asarray(e.state.position), np.asarray(e.state.rotation)) for e in events]
    return [(v.bgr, v.depth, e.state, e.time) for v, e in zip(views, events, strict=True)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--max-features", type=int, default=1000)
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    scenario = ov.Scenario.default()
    renderer = Renderer(load_scene(packaged_scene_path(DEFAULT_SCENE)), scenario.camera)
    goal = renderer(np.asarray(scenario.goal.position), np.asarray(yaw_rotation(0.0)))
    frames = _rendered_frames(scenario, renderer, goal, args.frames)
    servos, build = {}, {}
    for name in DETECTORS:
        t0 = time.perf_counter()
        servos[name] = ov.Servo(
            goal.bgr, scenario.camera, t_f=4.0, deadline=math.inf, detector=name,
            max_features=args.max_features,
        )  # fmt: skip
        build[name] = time.perf_counter() - t0
    detectors = {name: make_detector(name, args.max_features)[0] for name in DETECTORS}
    ticks = {name: [] for name in DETECTORS}
    floor = {name: [] for name in DETECTORS}
    for bgr, depth, state, t in frames:  # interleaved: each frame, each detector
        gray = to_gray_uint8(bgr, "image")
        for name in DETECTORS:
            t0 = time.perf_counter()
            detectors[name].detectAndCompute(gray, None)
            floor[name].append(time.perf_counter() - t0)
            ticks[name].append(servos[name].tick(bgr, depth, state, t))
    period = servos["sift"].options.replan_period
    print(
        f"{len(frames)} frames {scenario.camera.width}x{scenario.camera.height}, "
        f"max_features {args.max_features}, rendered-loop options (re-plans to "
        f"convergence), no deadline, one pinned core; ms over the {len(frames) - 1} ticks "
        "after the first:"
    )
    print("detector | built [s] | first tick | sense p50 | plan p50 | tick p50 | tick p99 "
          "| OpenCV detect alone p50 | tick p99 / detect p50 | re-plans flown")  # fmt: skip
    for name in DETECTORS:
        later = ticks[name][1:]
        total = np.array([k.timing["total_s"] for k in later]) * 1e3
        sense = np.median([k.timing["sense_s"] for k in later]) * 1e3
        plan = np.median([k.timing["plan_s"] for k in later]) * 1e3
        det = np.median(floor[name][1:]) * 1e3
        p99 = np.percentile(total, 99)
        flown = sum(k.replanned for k in ticks[name])
        print(
            f"{name} | {build[name]:.1f} | {ticks[name][0].timing['total_s'] * 1e3:.0f} | "
            f"{sense:.1f} | {plan:.1f} | {np.median(total):.1f} | {p99:.1f} | {det:.1f} | "
            f"{p99 / det:.2f} | {flown}/{len(frames)}"
        )
    print(f"(re-plan period {period * 1e3:.0f} ms)")


if __name__ == "__main__":
    with report("servo_tick"):
        main()
