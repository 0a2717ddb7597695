"""4-DoF PnP (this package) vs OpenCV's 6-DoF ``solvePnPRansac`` on synthetic data.

Correspondences: goal-camera pixels uniformly over the 640×480 image, depths
3–7 m, a known upright goal pose, the current body tilted (roll 0.05, pitch
-0.08 rad, known from the IMU); a fraction replaced by uniform random outliers;
Gaussian pixel noise. Both methods get the same points and a 10 px threshold;
OpenCV estimates a full 6-DoF pose (its rotation is compared by its yaw and
tilt). Prints position error, yaw error, success rate (position error < 5 cm,
yaw error < 0.5°) and median time per solve, for N ∈ {100, 300, 1000},
outliers ∈ {0, 30, 50} %, noise ∈ {0.5, 2} px.

Errors are medians over trials; the yaw error is the wrapped angle difference.
By default the process is pinned to one core (``--cores 1``, see
``ovs_jax.limit_cpu_cores``): XLA's 2-thread CPU runtime is slower on programs
this small. ``--cores 0`` uses every core. OpenCV runs under the same setting.

Run:  python benchmarks/pnp.py [--trials 100] [--cores 1]
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

import jax
from report import report

jax.config.update("jax_enable_x64", True)
import cv2  # noqa: E402
import numpy as np  # noqa: E402

import ovs_jax as ov  # noqa: E402
from ovs_jax.runtime import pin_for_benchmark  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests" / "perception"))
from test_pnp import synthetic  # noqa: E402


def opencv_pose(cam, p_cur, pix, roll, pitch):
    """6-DoF RANSAC PnP with OpenCV, converted to the goal pose in G."""
    r_bc = np.asarray(cam.body_to_camera)
    r_gc = np.asarray(ov.perception.pnp.gravity_from_body(roll, pitch)) @ r_bc
    p_g = p_cur @ r_gc.T  # same points, in G
    ok, rvec, tvec, inl = cv2.solvePnPRansac(
        p_g.astype(np.float64),
        pix.astype(np.float64),
        np.asarray(cam.K),
        None,
        iterationsCount=200,
        reprojectionError=10.0,
        flags=cv2.SOLVEPNP_EPNP,
    )
    if not ok:
        return None, None
    r_cg, _ = cv2.Rodrigues(rvec)  # X_cam = R X_G + t  (goal camera)
    r_g_cam = r_cg.T
    pos = -r_g_cam @ tvec.ravel()
    r_g_body = r_g_cam @ r_bc.T
    yaw = math.atan2(r_g_body[1, 0], r_g_body[0, 0])
    return pos, yaw


def yaw_error_deg(a, b):
    """|a - b| wrapped to [0°, 180°]."""
    return abs(math.degrees(math.remainder(a - b, 2 * math.pi)))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=100)
    parser.add_argument("--cores", type=int, default=1, help="pin to this many cores (0: all)")
    args = parser.parse_args()
    print(pin_for_benchmark(args.cores))
    print(f"{'N':>5} {'out%':>5} {'noise':>5} | {'ovs_jax 4-DoF':^34} | {'OpenCV 6-DoF':^34}")
    print(
        f"{'':>17} | {'pos cm':>8} {'yaw °':>7} {'succ':>5} {'ms':>7} | "
        f"{'pos cm':>8} {'yaw °':>7} {'succ':>5} {'ms':>7}"
    )
    for n in (100, 300, 1000):
        for out in (0.0, 0.3, 0.5):
            for noise in (0.5, 2.0):
                rows = {"ours": [], "cv": []}
                for trial in range(args.trials):
                    cam, p, pix, t, yaw, roll, pitch = synthetic(n, out, noise, seed=trial)
                    jax.block_until_ready(
                        ov.perception.solve_pnp_4dof(
                            p, pix, cam, roll=roll, pitch=pitch, seed=trial
                        )
                    )
                    t0 = time.perf_counter()
                    res = jax.block_until_ready(
                        ov.perception.solve_pnp_4dof(
                            p, pix, cam, roll=roll, pitch=pitch, seed=trial
                        )
                    )
                    dt = time.perf_counter() - t0
                    pe = float(np.linalg.norm(np.asarray(res.position) - t))
                    ye = yaw_error_deg(float(res.yaw), yaw)
                    rows["ours"].append((pe, ye, dt))
                    t0 = time.perf_counter()
                    pos, yw = opencv_pose(cam, p, pix, roll, pitch)
                    dt = time.perf_counter() - t0
                    if pos is None:
                        rows["cv"].append((math.inf, math.inf, dt))
                    else:
                        rows["cv"].append(
                            (float(np.linalg.norm(pos - t)), yaw_error_deg(yw, yaw), dt)
                        )
                line = f"{n:5d} {out * 100:5.0f} {noise:5.1f} |"
                for key in ("ours", "cv"):
                    pe, ye, dt = zip(*rows[key], strict=True)
                    succ = np.mean([(a < 0.05) and (b < 0.5) for a, b in zip(pe, ye, strict=True)])
                    line += (
                        f" {statistics.median(pe) * 100:8.2f} {statistics.median(ye):7.3f}"
                        f" {succ:5.2f} {statistics.median(dt) * 1e3:7.2f} |"
                    )
                print(line, flush=True)
    print("\nerrors are medians over trials; target: <= 1 ms per solve at N = 300, 30 % outliers")


if __name__ == "__main__":
    with report("pnp"):
        main()
