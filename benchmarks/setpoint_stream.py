"""The setpoint stream beside a busy servo: the gaps between setpoints of a thread
that streams at 50 Hz while the main thread renders the default scene and ticks the
servo (ORB, re-plans to convergence) as fast as it can, one pinned core. Two ways to
make each setpoint, interleaved run by run in one process:

- ``jax``: the exact setpoint (``Servo.setpoint``: a compiled call) and the frame
  conversions of JAX arrays, as the stream did before it went JAX-free;
- ``numpy``: what ``fly_offboard`` streams (``Failsafe.target`` serving:
  ``Servo.flat_setpoint``, the plan's host copy evaluated in NumPy;
  ``setpoint_to_ned`` and ``state_from_ned`` on NumPy arrays; no JAX call).

::

    python benchmarks/setpoint_stream.py [--seconds 25] [--runs 2] [--write]
"""

from __future__ import annotations

import argparse
import math
import os
import threading
import time

import jax
import jax.numpy as jnp
import numpy as np
from report import report

jax.config.update("jax_enable_x64", True)

import ovs_jax as ov  # noqa: E402
from ovs_jax.robot import frames  # noqa: E402
from ovs_jax.robot.flights import rendered_world  # noqa: E402
from ovs_jax.robot.mavlink import setpoint_to_ned, state_from_ned  # noqa: E402

PERIOD = 0.02  # [s]: 50 Hz, ovs fly's setpoint rate


def _jax_conversions(flat, q) -> None:
    """The conversions of one setpoint and one state on JAX arrays (eager calls)."""
    flat, q, v = jnp.asarray(flat), jnp.asarray(q), jnp.zeros(3)
    for row in flat[:3]:
        np.asarray(frames.enu_to_ned(row[:3]))
    float(frames.yaw_to_ned(flat[0, 3]))
    np.asarray(frames.attitude_from_ned_frd(frames.rotation_from_quaternion(q)))
    for a in (v, v, v):
        np.asarray(frames.ned_to_enu(a))


def stream_gaps(servo, camera, start, mode: str, seconds: float) -> tuple[np.ndarray, int]:
    """Stream setpoints in ``mode`` for ``seconds`` while the main thread ticks the
    servo on rendered frames: ``(the gaps between setpoints [s], ticks)``."""
    servo.reset()
    image, depth = camera(start)
    servo.tick(image, depth, start, 0.0)
    q = np.array([0.7, 0.1, 0.1, 0.7])
    gaps, stop, t0 = [], threading.Event(), time.perf_counter()

    def stream():
        last = time.perf_counter()
        while not stop.is_set():
            t = time.perf_counter() - t0
            if mode == "jax":
                _jax_conversions(servo.setpoint(t).flat, q)
            else:
                state_from_ned([1.0, 2, 3], [0.0, 0, 0], q, [0.0, 0, 0])
                setpoint_to_ned(servo.flat_setpoint(t))  # Failsafe.target's, serving
            stop.wait(PERIOD)
            now = time.perf_counter()
            gaps.append(now - last)
            last = now

    thread = threading.Thread(target=stream, daemon=True)
    thread.start()
    ticks = 0
    while time.perf_counter() - t0 < seconds:
        image, depth = camera(start)
        servo.tick(image, depth, start, 0.1 * (ticks + 1))
        ticks += 1
    stop.set()
    thread.join()
    return np.asarray(gaps), ticks


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=25.0, help="per run")
    parser.add_argument("--runs", type=int, default=2, help="runs per mode, interleaved")
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):  # one core: the stream and the servo share it
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    scenario, goal_view, camera = rendered_world()
    servo = ov.Servo(goal_view.bgr, scenario.camera, t_f=4.0, deadline=math.inf, detector="orb")
    results = {"jax": [], "numpy": []}
    for _ in range(args.runs):
        for mode in results:
            results[mode].append(stream_gaps(servo, camera, scenario.start, mode, args.seconds))
    print(f"setpoints every {PERIOD * 1e3:.0f} ms beside servo ticks on rendered frames (ORB), "
          f"one pinned core, {args.runs} x {args.seconds:g} s per mode, interleaved:")  # fmt: skip
    print("stream | setpoints | ticks | gap p50 [ms] | gap p99 [ms] | longest gap [ms] "
          "| gaps over 100 ms")  # fmt: skip
    for mode, runs in results.items():
        gaps = np.concatenate([g for g, _ in runs])
        print(
            f"{mode} | {gaps.size} | {sum(k for _, k in runs)} | "
            f"{np.median(gaps) * 1e3:.1f} | {np.percentile(gaps, 99) * 1e3:.1f} | "
            f"{gaps.max() * 1e3:.0f} | {int((gaps > 0.1).sum())}"
        )


if __name__ == "__main__":
    with report("setpoint_stream"):
        main()
