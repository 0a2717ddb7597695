"""The package's jit with its XLA compile options (ovs_jax.compilation)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ovs_jax import compilation


def test_jit_compiles_with_the_options_and_matches_jax_jit():
    f = compilation.jit(lambda x, n: jnp.cumsum(x**2) * n, static_argnames=("n",))
    x = jnp.linspace(0.0, 1.0, 7)
    np.testing.assert_array_equal(f(x, n=3), jax.jit(lambda x: jnp.cumsum(x**2) * 3)(x))
    # the ahead-of-time path compiles with the same options
    run = compilation.compile_lowered(jax.jit(jnp.sin).lower(x))
    np.testing.assert_array_equal(run(x), jnp.sin(x))


def test_an_unknown_compile_option_falls_back_with_one_warning(monkeypatch):
    """A jaxlib that does not know an option: compiled without it, warned once."""
    monkeypatch.setattr(compilation, "COMPILER_OPTIONS", {"xla_cpu_no_such_option": True})
    monkeypatch.setattr(compilation, "_supported", [True])
    f = compilation.jit(lambda x: 2.0 * x)
    with pytest.warns(RuntimeWarning, match="does not know the compile options"):
        np.testing.assert_array_equal(f(jnp.ones(3)), 2.0 * np.ones(3))
    assert compilation._supported == [False]
    g = compilation.jit(lambda x: x + 1.0)  # later programs: straight to the fallback
    np.testing.assert_array_equal(g(jnp.ones(2)), 2.0 * np.ones(2))
    low = jax.jit(jnp.cos).lower(jnp.zeros(2))
    np.testing.assert_array_equal(compilation.compile_lowered(low)(jnp.zeros(2)), np.ones(2))


def test_inside_another_trace_the_plain_jit_is_inlined():
    """JAX refuses compile options on a nested jit; the wrapper traces the plain one."""
    f = compilation.jit(lambda x: jnp.sum(jnp.sin(x)))
    x = jnp.linspace(0.0, 1.0, 5)
    np.testing.assert_allclose(jax.jit(jax.grad(f))(x), jnp.cos(x), rtol=1e-14)
    np.testing.assert_allclose(jax.vmap(f)(x[:, None]), jnp.sin(x), rtol=1e-14)
    assert f._cache_size() == 0  # never compiled at the top level
    f(x)
    assert f._cache_size() == 1


def test_xla_defaults_compiles_a_second_program_without_the_options():
    f = compilation.jit(lambda x: jnp.tanh(x) * 3.0)
    x = jnp.linspace(-1.0, 1.0, 4)
    y = f(x)
    with compilation.xla_defaults():
        np.testing.assert_allclose(f(x), y, rtol=1e-15)
    assert f._plain._cache_size() == 1 and f._cache_size() == 1


def test_batched_like_keeps_values_and_follows_the_batch_of_its_reference():
    tree = (jnp.asarray(3, jnp.int32), jnp.asarray(True), jnp.arange(4.0), jnp.zeros((2, 2)))
    for ref in (jnp.asarray(7.0), jnp.asarray(jnp.nan), jnp.asarray(-jnp.inf)):
        out = compilation.batched_like(tree, ref)  # the reference's value never leaks
        for a, b in zip(out, tree, strict=True):
            assert a.dtype == b.dtype and a.shape == b.shape
            np.testing.assert_array_equal(a, b)
    # under vmap every leaf carries the reference's batch dimension
    out = jax.vmap(lambda r: compilation.batched_like(tree, r))(jnp.arange(5.0))
    assert [a.shape for a in out] == [(5,), (5,), (5, 4), (5, 2, 2)]

    def count_down(n):  # a while_loop started from a carry tied to its batched input
        init = compilation.batched_like((jnp.asarray(0, jnp.int32), jnp.zeros(())), n)
        return jax.lax.while_loop(lambda c: c[0] < n, lambda c: (c[0] + 1, c[1] + 0.5), init)

    steps, total = jax.jit(jax.vmap(count_down))(jnp.array([0, 3, 5], jnp.int32))
    np.testing.assert_array_equal(steps, [0, 3, 5])
    np.testing.assert_array_equal(total, [0.0, 1.5, 2.5])
