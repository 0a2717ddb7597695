import os
import subprocess
import sys

import pytest

import ovs_jax as ov


def test_limit_cpu_cores_pins_a_fresh_process():
    """In a subprocess (pinning is process-wide): the process then runs on one CPU."""
    code = (
        "import os, ovs_jax as ov; cpus = ov.limit_cpu_cores(1); "
        "assert sorted(os.sched_getaffinity(0)) == cpus and len(cpus) == 1, cpus; print(cpus)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().startswith("[")


def test_limit_cpu_cores_rejects_bad_counts():
    available = len(os.sched_getaffinity(0))
    with pytest.raises(ValueError, match="num_cores"):
        ov.limit_cpu_cores(0)
    with pytest.raises(ValueError, match="available"):
        ov.limit_cpu_cores(available + 1)
    assert len(os.sched_getaffinity(0)) == available  # nothing changed


def test_limit_cpu_cores_warns_after_jax_started():
    code = (
        "import warnings, jax.numpy as jnp, ovs_jax as ov; jnp.ones(2).block_until_ready()\n"
        "with warnings.catch_warnings(record=True) as w:\n"
        "    warnings.simplefilter('always'); ov.limit_cpu_cores(1)\n"
        "assert any(issubclass(x.category, RuntimeWarning) for x in w), w"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False
    )
    assert out.returncode == 0, out.stderr


def test_frozen_gc_freezes_the_objects_alive_for_its_blocks():
    """``frozen_gc``: the objects alive when the first block opens are frozen (a full
    collection skips them) until the last open block ends; blocks nest."""
    import gc

    from ovs_jax.runtime import frozen_gc

    assert gc.get_freeze_count() == 0
    with frozen_gc():
        outer = gc.get_freeze_count()
        assert outer > 0
        with frozen_gc():
            assert gc.get_freeze_count() == outer  # nested: nothing moved again
        assert gc.get_freeze_count() == outer  # the outer block still holds them
    assert gc.get_freeze_count() == 0
