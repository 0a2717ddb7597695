"""The library also runs without x64 (float32, as on GPUs), without dtype warnings."""

import subprocess
import sys

SCRIPT = """
import numpy as np
import ovs_jax as ov
cam = ov.Camera.default()
rng = np.random.default_rng(0)
m = 30
pts = np.stack([np.full(m, 18.0), rng.uniform(-2, 6, m), rng.uniform(0.2, 5, m)], 1)
goal = ov.HoverGoal(np.array([8.0, 2.0, 2.0]), 0.0)
pix = ov.geometry.project_points(cam, pts, goal.position, ov.geometry.yaw_rotation(0.0)).pixels
t = ov.optimize_trajectory(ov.State.at_rest([0.0, 0, 2]), goal, pts, pix, cam, 3.0,
                           num_control_points=12, num_segments=16)
assert t.position.dtype == np.float32, t.position.dtype
assert int(t.info.status) == 0, int(t.info.status)
assert np.abs(np.asarray(t.position[-1]) - [8, 2, 2]).max() < 1e-4
assert np.all(np.isfinite(np.asarray(t.thrust)))
print("ok")
"""


def test_optimizer_runs_in_float32_without_warnings():
    proc = subprocess.run(
        [sys.executable, "-W", "error", "-c", SCRIPT],
        capture_output=True,
        text=True,
        timeout=300,
        env={"JAX_ENABLE_X64": "0", "PATH": "/usr/bin:/bin"},
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip().endswith("ok")
