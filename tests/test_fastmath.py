"""Tests of dobjax.fastmath: sincos against numpy, its derivatives, and sum_last."""

import jax
import jax.numpy as jnp
import numpy as np

from dobjax.fastmath import sincos, sum_last


def test_sincos_matches_numpy_to_an_ulp():
    x = np.concatenate([np.linspace(-50.0, 50.0, 200_001), [0.0, -0.0, 1e-300, 1e5, -1e5 + 0.3]])
    s, c = jax.jit(sincos)(jnp.asarray(x))
    assert np.max(np.abs(np.asarray(s) - np.sin(x))) <= 4.5e-16
    assert np.max(np.abs(np.asarray(c) - np.cos(x))) <= 4.5e-16
    # quadrant boundaries, where the reduction switches polynomial and sign
    k = np.arange(-40, 41)
    xb = np.concatenate([k * np.pi / 2, k * np.pi / 2 + 1e-9, k * np.pi / 2 - 1e-9])
    s, c = sincos(jnp.asarray(xb))
    assert np.max(np.abs(np.asarray(s) - np.sin(xb))) <= 4.5e-16
    assert np.max(np.abs(np.asarray(c) - np.cos(xb))) <= 4.5e-16


def test_sincos_derivatives_are_exact():
    x = jnp.linspace(-7.0, 7.0, 101)
    ds = jax.vmap(jax.grad(lambda v: sincos(v)[0]))(x)
    dc = jax.vmap(jax.grad(lambda v: sincos(v)[1]))(x)
    np.testing.assert_allclose(ds, np.cos(np.asarray(x)), rtol=0, atol=5e-16)
    np.testing.assert_allclose(dc, -np.sin(np.asarray(x)), rtol=0, atol=5e-16)
    h = jax.jacfwd(lambda v: sincos(v)[0])(jnp.asarray(0.4))
    assert abs(float(h) - np.cos(0.4)) < 5e-16


def test_sincos_float32_uses_jnp():
    x = jnp.linspace(-3.0, 3.0, 11, dtype=jnp.float32)
    s, c = sincos(x)
    assert s.dtype == jnp.float32 and c.dtype == jnp.float32
    np.testing.assert_allclose(s, jnp.sin(x), rtol=0, atol=0)


def test_sum_last_equals_a_sequential_sum():
    a = jnp.asarray(np.random.default_rng(0).normal(size=(3, 4, 5)))
    expect = (((a[..., 0] + a[..., 1]) + a[..., 2]) + a[..., 3]) + a[..., 4]
    np.testing.assert_array_equal(sum_last(a), expect)
    np.testing.assert_allclose(sum_last(a), jnp.sum(a, axis=-1), rtol=1e-15)
