"""The streaming servo's tick on this machine, SIFT and ORB interleaved frame by frame:
construction (the compiles), then each tick's time split into sensing (features,
ratio test, RANSAC PnP) and planning (the warm re-plan of the rendered loop's
options), against the re-plan period it must fit and against its floor measured in the
same run: OpenCV's ``detectAndCompute`` alone on the same frame with the same cap; and
the ORB matcher (exact Hamming two-nearest by a matrix product) against OpenCV's
brute-force ``knnMatch`` on the same descriptors.

The frames are the first frames of a rendered OVS trial of the default scenario
(t_f = 4 s, seed 0, 640x480), fed to one ``ovs_jax.Servo`` per detector (and ORB also
at a 500-feature cap) with their states and times; one pinned core; medians and p99
over the ticks after the first.

(b) Whole rendered trials (OVS, t_f = 3 s, seeds 1-5, each detector): the rendered
loop as it runs (each frame a tick of its servo, the compiled step flying the tick's
plan) against the same loop with the MPC acting inside the compiled step (the re-plan
and the flight in one program, as IBVS acts), interleaved trial by trial after one
trial each to compile: wall times, their ratio and how far the two flights' average
image errors lie apart. ::

    python benchmarks/servo_tick.py [--frames 40] [--max-features 1000] [--write]
"""

from __future__ import annotations

import argparse
import math
import os
import time

import cv2
import jax
import numpy as np
from report import report

jax.config.update("jax_enable_x64", True)

import ovs_jax as ov  # noqa: E402
from ovs_jax.geometry.rotations import yaw_rotation  # noqa: E402
from ovs_jax.perception.features import (  # noqa: E402
    hamming_two_nearest,
    make_detector,
    to_gray_uint8,
)
from ovs_jax.simulation import rendered  # noqa: E402
from ovs_jax.simulation.controllers import MPCController  # noqa: E402
from ovs_jax.simulation.measurement import FrontEnd  # noqa: E402
from ovs_jax.world import Renderer, load_scene, packaged_scene_path  # noqa: E402
from ovs_jax.world.scene import DEFAULT_SCENE  # noqa: E402

DETECTORS = ("sift", "orb")
ORB_SMALL_CAP = 500  # ORB is also timed at this feature cap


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


def _mpc_in_the_step(weights, options, num_replans):
    """The MPC as a controller of the loop's compiled step (decide and fly in one)."""
    return MPCController(weights, options)


def _trial(scenario, renderer, goal, landmarks, seed, detector, fused):
    """One rendered OVS trial (t_f 3 s): through its servo, or with the MPC in the step
    (``fused``). Returns ``(wall time [s], its TrialRecord)``."""
    options = ov.MPCOptions.for_fidelity("rendered")
    t0 = time.perf_counter()
    sensor = rendered.RenderedSensor.prepare(
        scenario, renderer, goal, landmarks, 3.0, ov.Weights(), seed, controller="mpc",
        options=options, front_end=FrontEnd(detector, 1000, None),
    )  # fmt: skip
    controller = _mpc_in_the_step if fused else "mpc"
    rows, loop = rendered.fly_rendered(sensor, controller, ov.Weights(), options, 3.0, seed, None)
    record = sensor.record(rows, loop, scenario, options, method="ovs", t_f=3.0)
    return time.perf_counter() - t0, record


def whole_trials(scenario, renderer, goal_view) -> None:
    """(b) of the module doc."""
    landmarks = ov.perception.goal_landmarks(
        goal_view.bgr, goal_view.depth, scenario.camera, scenario.goal, max_landmarks=100
    )
    print(
        "\n(b) rendered OVS trials, t_f = 3 s, seeds 1-5: the loop through its servo "
        "against the MPC inside the compiled step, interleaved, after one trial each"
    )
    print("detector | servo loop [s] | MPC in the step [s] | ratio | simulated [s] "
          "| avg px apart (max over seeds)")  # fmt: skip
    for detector in DETECTORS:
        goal = ov.perception.describe_image(goal_view.bgr, detector=detector, max_features=1000)
        for fused in (False, True):  # compile both
            _trial(scenario, renderer, goal, landmarks, 0, detector, fused)
        walls, apart, sims = {False: [], True: []}, [], []
        for seed in (1, 2, 3, 4, 5):
            records = {}
            for fused in (False, True) if seed % 2 else (True, False):
                wall, records[fused] = _trial(scenario, renderer, goal, landmarks, seed,
                                              detector, fused)  # fmt: skip
                walls[fused].append(wall)
            a, b = (records[f].metrics()["avg_pixel_error"] for f in (False, True))
            apart.append(abs(a - b))
            sims.append(records[False].times[-1])
        servo, fused = np.median(walls[False]), np.median(walls[True])
        print(f"{detector} | {servo:.2f} | {fused:.2f} | {servo / fused:.3f} | "
              f"{np.median(sims):.1f} | {max(apart):.2g}")  # fmt: skip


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
    contenders = [(name, args.max_features) for name in DETECTORS]
    if args.max_features != ORB_SMALL_CAP:
        contenders.append(("orb", ORB_SMALL_CAP))
    servos, build = {}, {}
    for c in contenders:
        t0 = time.perf_counter()
        servos[c] = ov.Servo(
            goal.bgr, scenario.camera, t_f=4.0, deadline=math.inf, detector=c[0],
            max_features=c[1],
        )  # fmt: skip
        build[c] = time.perf_counter() - t0
    detectors = {c: make_detector(*c)[0] for c in contenders}
    ticks = {c: [] for c in contenders}
    floor = {c: [] for c in contenders}
    orb, goal_orb = contenders[1], servos[contenders[1]].goal_features.descriptors
    matchers = {"OpenCV BFMatcher knnMatch": [], "hamming_two_nearest": []}
    for bgr, depth, state, t in frames:  # interleaved: each frame, each contender
        gray = to_gray_uint8(bgr, "image")
        _, desc = detectors[orb].detectAndCompute(gray, None)
        t0 = time.perf_counter()
        cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(desc, goal_orb, k=2)
        t1 = time.perf_counter()
        hamming_two_nearest(desc, goal_orb)
        matchers["OpenCV BFMatcher knnMatch"].append(t1 - t0)
        matchers["hamming_two_nearest"].append(time.perf_counter() - t1)
        for c in contenders:
            t0 = time.perf_counter()
            detectors[c].detectAndCompute(gray, None)
            floor[c].append(time.perf_counter() - t0)
            ticks[c].append(servos[c].tick(bgr, depth, state, t))
    period = servos[contenders[0]].options.replan_period
    print(
        f"{len(frames)} frames {scenario.camera.width}x{scenario.camera.height}, "
        "rendered-loop options (re-plans to convergence), no deadline, one pinned core; "
        f"ms over the {len(frames) - 1} ticks after the first:"
    )
    print("detector | max_features | built [s] | first tick | sense p50 | plan p50 "
          "| tick p50 | tick p99 | OpenCV detect alone p50 | tick p99 / detect p50 "
          "| re-plans flown")  # fmt: skip
    for c in contenders:
        later = ticks[c][1:]
        total = np.array([k.timing["total_s"] for k in later]) * 1e3
        sense = np.median([k.timing["sense_s"] for k in later]) * 1e3
        plan = np.median([k.timing["plan_s"] for k in later]) * 1e3
        det = np.median(floor[c][1:]) * 1e3
        p99 = np.percentile(total, 99)
        flown = sum(k.replanned for k in ticks[c])
        print(
            f"{c[0]} | {c[1]} | {build[c]:.1f} | {ticks[c][0].timing['total_s'] * 1e3:.0f} | "
            f"{sense:.1f} | {plan:.1f} | {np.median(total):.1f} | {p99:.1f} | {det:.1f} | "
            f"{p99 / det:.2f} | {flown}/{len(frames)}"
        )
    print(f"(re-plan period {period * 1e3:.0f} ms)")
    print(f"ORB two-nearest matching at {orb[1]} features, ms p50:", ", ".join(
        f"{k} {np.median(v) * 1e3:.2f}" for k, v in matchers.items()))  # fmt: skip
    whole_trials(scenario, renderer, goal)


if __name__ == "__main__":
    with report("servo_tick"):
        main()
