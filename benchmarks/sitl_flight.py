"""The loopback flight: ``ovs_jax.Servo`` flown offboard over MAVLink (UDP on
localhost) against the project's SITL quadrotor (its tracking controller at 100 Hz),
the camera the default scene rendered at the reported pose, the default scenario's
goal (8, 2, 2) m, OVS at t_f = 4 s, no deadline; the SITL in a process of its own
(as ``ovs sitl &`` beside ``ovs fly``: an autopilot does not share the companion
computer's interpreter), the servo, the camera and the setpoint stream in this one.
Re-plans start from the flown plan's state (``replan_from="reference"``, what ``ovs
fly`` does) or from the estimate (``"state"``, the simulator's rule); a goal pose
whose goal jumps more than 1 m from the last one flown is not flown until three in a
row do (``goal_jump=1.0``, what ``ovs fly`` does); a re-plan starts at its frame
(latency 0, the simulator's rule) or when it is ready (``latency="measured"``, what
``ovs fly`` does: the median of the last ticks' durations after the frame, the first
plan when it is ready); every ok re-plan is flown (the simulator's rule) or only
converged ones (``converged_only=True``, what ``ovs fly`` does); every plan keeps
z(t) >= 0.5 m (``ovs fly --clearance 0.5``) or has no floor (``ovs fly``'s default).
Per flight: where the vehicle is at the end against the sweep's stop rule
(within 0.1 m of the goal, slower than 0.1 m/s), how high it went, the re-plans
flown, the longest gap between setpoints the vehicle received (and between their
send stamps: a gap received but not sent is the SITL process's own stall), failsafe
events. ::

    python benchmarks/sitl_flight.py [--duration 7] [--write]
"""

from __future__ import annotations

import argparse
import math
import multiprocessing as mp
import socket

import jax
import numpy as np
from report import report

jax.config.update("jax_enable_x64", True)

import ovs_jax as ov  # noqa: E402
from ovs_jax.robot.flights import rendered_world  # noqa: E402
from ovs_jax.robot.mavlink import Offboard, fly_offboard  # noqa: E402
from ovs_jax.robot.sitl import SitlQuadrotor  # noqa: E402

CONFIGURATIONS = (
    ("sift", "reference", "measured", True, None),
    ("orb", "reference", "measured", True, None),
    ("sift", "reference", "measured", True, 0.5),
    ("sift", "reference", 0.0, True, None),
    ("sift", "reference", "measured", False, None),
)
"""(detector, where re-plans start, latency, converged re-plans only, ground clearance
[m] or None) of each set of flights: ``ovs fly``'s defaults with either detector, with
a hard 0.5 m ground clearance in every plan (``ovs fly --clearance 0.5``, the sweeps'
clearance), then each of its two timing and convergence rules undone."""


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _sitl_process(url: str, ready, stop, results) -> None:
    """The SITL vehicle in a child process: listen on ``url``, say ``ready``, fly until
    ``stop``, then put its final state and setpoint statistics on ``results``."""
    jax.config.update("jax_enable_x64", True)
    sitl = SitlQuadrotor(url).start()
    ready.set()
    stop.wait()
    sitl.stop()
    results.put(
        {
            "position": np.asarray(sitl.state.position).tolist(),
            "velocity": np.asarray(sitl.state.velocity).tolist(),
            "max_setpoint_gap": sitl.max_setpoint_gap,
            "max_sent_gap": sitl.max_sent_gap,
            "setpoints": sitl.setpoints,
        }
    )


def fly_against_sitl(servo, camera, duration: float) -> tuple:
    """One offboard flight of ``servo`` against a SITL quadrotor in its own process:
    ``(the FlightLog, the SITL's final state and setpoint statistics)``."""
    ctx = mp.get_context("spawn")
    ready, stop, results = ctx.Event(), ctx.Event(), ctx.Queue()
    port = _free_port()
    child = ctx.Process(
        target=_sitl_process, args=(f"udpin:127.0.0.1:{port}", ready, stop, results), daemon=True
    )
    child.start()
    try:
        if not ready.wait(120.0):
            raise TimeoutError("the SITL process did not start within 120 s")
        link = Offboard(f"udpout:127.0.0.1:{port}", timeout=10.0)
        try:
            log = fly_offboard(link, servo, camera, duration=duration)
        finally:
            link.close()
        stop.set()
        vehicle = results.get(timeout=30.0)
    finally:
        stop.set()
        child.join(timeout=10.0)
        if child.is_alive():
            child.kill()
    return log, vehicle


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=7.0)
    parser.add_argument("--repeats", type=int, default=3, help="flights per configuration")
    args = parser.parse_args()
    scenario, goal_view, camera = rendered_world()
    goal = np.asarray(scenario.goal.position)
    print(f"{args.duration:g} s offboard, OVS t_f = 4 s, goal {goal.tolist()} m:")
    print("detector | re-plans from | latency | converged only | clearance [m] "
          "| final distance [m] "
          "| final speed [m/s] | highest z [m] | lowest z [m] | ticks | re-plans flown "
          "| ticks without a goal pose | goal poses gated | longest setpoint gap [ms] "
          "| longest gap as sent [ms] | failsafe events")  # fmt: skip
    reached = {}
    for detector, replan_from, latency, converged, clearance in CONFIGURATIONS:
        floor = () if clearance is None else (ov.planning.MinAltitude(clearance),)
        servo = ov.Servo(
            goal_view.bgr,
            scenario.camera,
            t_f=4.0,
            deadline=math.inf,
            detector=detector,
            replan_from=replan_from,
            goal_jump=1.0,
            latency=latency,
            converged_only=converged,
            options=ov.MPCOptions.for_fidelity("rendered", constraints=floor),
        )
        for _ in range(args.repeats):
            servo.reset()
            log, vehicle = fly_against_sitl(servo, camera, args.duration)
            z = [float(np.asarray(s.position)[2]) for _, s in log.states]
            distance = float(np.linalg.norm(np.asarray(vehicle["position"]) - goal))
            speed = float(np.linalg.norm(vehicle["velocity"]))
            gap = vehicle["max_setpoint_gap"]
            ok = distance < 0.1 and speed < 0.1 and gap < 0.1
            lead = latency if latency == "measured" else f"{latency:g} s"
            only = "yes" if converged else "no"
            cl = "none" if clearance is None else f"{clearance:g}"
            reached.setdefault((detector, replan_from, lead, only, cl), []).append(ok)
            gated = sum(bool(t.reason and t.reason.startswith("implausible")) for t in log.ticks)
            events = "; ".join(f"{e.mode} at {e.t:.1f} s" for e in log.events) or "none"
            print(
                f"{detector} | {replan_from} | {lead} | {only} | {cl} | {distance:.3f} | "
                f"{speed:.3f} | "
                f"{max(z):.2f} | {min(z):.2f} | {len(log.ticks)} | "
                f"{sum(t.replanned for t in log.ticks)} | {sum(not t.pose.ok for t in log.ticks)} "
                f"| {gated} | {gap * 1e3:.0f} | {vehicle['max_sent_gap'] * 1e3:.0f} | {events}"
            )
    counts = ", ".join(
        f"{d} from the {r}, latency {lt}, converged only {c}, clearance {cl}: {sum(v)} of {len(v)}"
        for (d, r, lt, c, cl), v in reached.items()
    )
    print(f"at the goal (within 0.1 m, slower than 0.1 m/s), no setpoint gap over 100 ms: {counts}")


if __name__ == "__main__":
    with report("sitl_flight"):
        main()
