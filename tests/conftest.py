"""Shared test set-up: float64 everywhere, fixed seeds, shared fixtures (the shared
problems are in ``problems.py``).

Compilations are cached on disk for the session (JAX's persistent compilation
cache in a fresh temporary folder, passed on to subprocesses and the notebook's
kernel through ``JAX_COMPILATION_CACHE_DIR``), so that a function compiled by one
test process is not compiled again by another.
"""

import os
import tempfile

import jax

os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", tempfile.mkdtemp(prefix="ovs_jax_xla_cache_"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update(
    "jax_persistent_cache_min_compile_time_secs",
    float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]),
)
jax.config.update("jax_enable_x64", True)

import pytest  # noqa: E402

import ovs_jax as ov  # noqa: E402


@pytest.fixture(scope="session")
def camera():
    return ov.Camera.default()


@pytest.fixture(scope="session")
def quadrotor():
    return ov.Quadrotor()


SLOW_FILES_FIRST = (
    "simulation/test_differentiable.py",
    "planning/test_constraints.py",
    "test_committed_results.py",
    "planning/test_moving_goal.py",
    "vehicles/test_car.py",
    "simulation/test_moving.py",
    "experiments/test_sweep.py",
    "experiments/test_studies.py",
    "planning/test_optimize.py",
    "simulation/test_tuning.py",
    "robot/test_bags.py",
    "test_docs.py",
    "planning/test_research.py",
    "robot/test_servo.py",
    "planning/test_implicit.py",
    "planning/test_solver.py",
    "simulation/test_mpc.py",
    "planning/test_optimize_guards.py",
    "simulation/test_moving_rendered.py",
    "planning/test_cost.py",
    "simulation/test_ideal.py",
    "planning/test_least_squares.py",
)
"""Test files whose compilations take minutes, in decreasing order: they are handed to
the two test workers first (``--dist loadfile --no-loadscope-reorder`` takes files in
collection order; xdist's default would order them by their number of tests), so
that the short files fill the end of the run instead of one long file running alone.
The studies come right after the sweep (their ideal loop is the sweep's program: on
the other worker, or from the persistent cache)."""


def pytest_collection_modifyitems(session, config, items):
    tests = os.path.dirname(os.path.abspath(__file__))
    rank = {name: i for i, name in enumerate(SLOW_FILES_FIRST)}

    def slowness(item):
        rel = os.path.relpath(str(item.path), tests).replace(os.sep, "/")
        return rank.get(rel, len(rank))

    items.sort(key=slowness)  # stable: the order within a file is kept
