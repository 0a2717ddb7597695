"""The loopback flight: ``ovs_jax.Servo`` flown offboard over MAVLink (UDP on
localhost) against the project's SITL quadrotor (its tracking controller at 100 Hz),
the camera the default scene rendered at the reported pose, the default scenario's
goal (8, 2, 2) m, OVS at t_f = 4 s, no deadline; the SITL in a thread of this
process. Re-plans start from the flown plan's state (``replan_from="reference"``,
what ``ovs fly`` does) or from the estimate (``"state"``, the simulator's rule); a
goal pose whose goal jumps more than 1 m from the last one flown is not flown until
three in a row do (``goal_jump=1.0``, what ``ovs fly`` does) or every one is ("off").
Per flight: where the vehicle is at the end against the sweep's stop rule
(within 0.1 m of the goal, slower than 0.1 m/s), how high it went, the re-plans
flown, the longest gap between setpoints the vehicle received, failsafe events. ::

    python benchmarks/sitl_flight.py [--duration 7] [--write]
"""

from __future__ import annotations

import argparse
import math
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
    ("sift", "reference", 1.0),
    ("orb", "reference", 1.0),
    ("orb", "reference", None),
    ("orb", "state", 1.0),
)
"""(detector, where re-plans start, goal-jump gate [m] or None) of each set of flights."""


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=7.0)
    parser.add_argument("--repeats", type=int, default=3, help="flights per configuration")
    args = parser.parse_args()
    scenario, goal_view, camera = rendered_world()
    goal = np.asarray(scenario.goal.position)
    print(f"{args.duration:g} s offboard, OVS t_f = 4 s, goal {goal.tolist()} m:")
    print("detector | re-plans from | goal jump gate [m] | final distance [m] "
          "| final speed [m/s] | highest z [m] | lowest z [m] | ticks | re-plans flown "
          "| ticks without a goal pose | goal poses gated | longest setpoint gap [ms] "
          "| failsafe events")  # fmt: skip
    reached = {}
    for detector, replan_from, jump in CONFIGURATIONS:
        servo = ov.Servo(goal_view.bgr, scenario.camera, t_f=4.0, deadline=math.inf,
                         detector=detector, replan_from=replan_from, goal_jump=jump)  # fmt: skip
        for _ in range(args.repeats):
            servo.reset()
            port = _free_port()
            sitl = SitlQuadrotor(f"udpin:127.0.0.1:{port}").start()
            link = Offboard(f"udpout:127.0.0.1:{port}", timeout=10.0)
            try:
                log = fly_offboard(link, servo, camera, duration=args.duration)
            finally:
                sitl.stop()
                link.close()
            z = [float(np.asarray(s.position)[2]) for _, s in log.states]
            final = np.asarray(sitl.state.position)
            distance = float(np.linalg.norm(final - goal))
            speed = float(np.linalg.norm(np.asarray(sitl.state.velocity)))
            ok = distance < 0.1 and speed < 0.1 and sitl.max_setpoint_gap < 0.1
            gate = "off" if jump is None else f"{jump:g}"
            reached.setdefault((detector, replan_from, gate), []).append(ok)
            gated = sum(bool(t.reason and t.reason.startswith("implausible")) for t in log.ticks)
            events = "; ".join(f"{e.mode} at {e.t:.1f} s" for e in log.events) or "none"
            print(
                f"{detector} | {replan_from} | {gate} | {distance:.2f} | {speed:.2f} | "
                f"{max(z):.2f} | {min(z):.2f} | {len(log.ticks)} | "
                f"{sum(t.replanned for t in log.ticks)} | {sum(not t.pose.ok for t in log.ticks)} "
                f"| {gated} | {sitl.max_setpoint_gap * 1e3:.0f} | {events}"
            )
    counts = ", ".join(
        f"{d} from the {r}, gate {g}: {sum(v)} of {len(v)}" for (d, r, g), v in reached.items()
    )
    print(f"at the goal (within 0.1 m, slower than 0.1 m/s), no setpoint gap over 100 ms: {counts}")


if __name__ == "__main__":
    with report("sitl_flight"):
        main()
