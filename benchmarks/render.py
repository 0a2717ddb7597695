"""Renderer speed on the default scene, 640×480, this machine's CPU.

Prints milliseconds per frame after compilation (float64, as validated, and
float32, as a simulation would run it) and frames per second for a batch of 8
poses rendered in one vmapped call.

Run:  python benchmarks/render.py
"""

from __future__ import annotations

import statistics
import time

import jax
from report import report

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import ovs_jax as ov  # noqa: E402


def timed(fn, repeats=10):
    jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main():
    scene = ov.load_scene()
    cam = ov.Camera.default()
    print(f"devices: {jax.devices()}; {len(scene.names)} quads, 640x480")
    rng = np.random.default_rng(0)
    poses = np.stack([np.linspace(0, 8, 8), np.linspace(0, 2, 8), 2 + rng.uniform(0, 1, 8)], 1)
    rots = np.stack(
        [np.asarray(ov.geometry.rotation_from_rpy(0.0, p, 0.0)) for p in rng.uniform(-0.3, 0.3, 8)]
    )
    for dtype in (jnp.float64, jnp.float32):
        arrays = ov.world.scene_arrays(scene, dtype)
        single = lambda a=arrays: ov.world.render.render(a, cam, poses[3], rots[3])  # noqa: E731
        t0 = time.perf_counter()
        jax.block_until_ready(single())
        compile_s = time.perf_counter() - t0
        ms = timed(single) * 1e3
        batch_fn = jax.jit(jax.vmap(lambda p, r, a=arrays: ov.world.render.render(a, cam, p, r)))
        pb, rb = poses.astype(dtype), rots.astype(dtype)
        tb = timed(lambda f=batch_fn, pb=pb, rb=rb: f(pb, rb), 5)
        print(
            f"{jnp.dtype(dtype).name}: first call {compile_s:.2f} s; {ms:.1f} ms/frame "
            f"({1e3 / ms:.1f} fps); batch of 8 under vmap: {tb * 1e3:.0f} ms = "
            f"{8 / tb:.1f} fps; target <= 20 ms/frame: {'met' if ms <= 20 else 'NOT met'}"
        )


if __name__ == "__main__":
    with report("render"):
        main()
