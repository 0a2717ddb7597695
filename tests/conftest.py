"""Shared test set-up: float64 everywhere, fixed seeds, shared problems."""

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
import pytest  # noqa: E402

import ovs_jax as ov  # noqa: E402


@pytest.fixture(scope="session")
def camera():
    return ov.Camera.default()


@pytest.fixture(scope="session")
def params():
    return ov.QuadrotorParams()


def facade_features(num=100, seed=0, x=18.0):
    """Points on a facade plane x = const ahead of the goal, and their goal pixels."""
    rng = np.random.default_rng(seed)
    pts = np.stack([np.full(num, x), rng.uniform(-2.0, 6.0, num), rng.uniform(0.2, 5.0, num)], 1)
    cam = ov.Camera.default()
    pix = np.asarray(
        ov.project_points(cam, pts, np.array([8.0, 2.0, 2.0]), ov.yaw_rotation(0.0)).pixels
    )
    return pts, pix
