"""Tests of dobjax.plant against the arm equations of Section 4.1.

The equations with their derivative dots restored: docs/conventions.md#arm-model.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import PARAM_NAMES, np_arm_accel, np_arm_scale

from dobjax import paper
from dobjax.plant import ArmParams, arm_dynamics, drift, input_gain, nominal_inverse


def random_params(rng):
    return ArmParams(
        M=rng.uniform(0.5, 3.0),
        alpha_m=rng.uniform(0.2, 2.0),
        alpha_s=rng.uniform(0.1, 2.0),
        alpha_f=rng.uniform(0.1, 2.0),
        k_m=rng.uniform(0.2, 2.0),
        k_s=rng.uniform(0.1, 2.0),
        k_f=rng.uniform(0.1, 2.0),
        g=rng.uniform(9.0, 10.0),
    )


def random_case(rng):
    p = random_params(rng)
    x = np.array(
        [
            rng.uniform(-2 * np.pi, 2 * np.pi),
            rng.uniform(-10.0, 10.0),
            rng.uniform(0.2, 2.5),
            rng.uniform(-3.0, 3.0),
        ]
    )
    u = rng.uniform(-50.0, 50.0, size=2)
    d = rng.uniform(-40.0, 40.0, size=2)
    return p, x, u, d


CASES = [random_case(np.random.RandomState(seed)) for seed in range(20)]


@pytest.mark.parametrize("case", range(len(CASES)))
def test_arm_dynamics_matches_paper_equations(case):
    p, x, u, d = CASES[case]
    xdot = np.asarray(arm_dynamics(p, jnp.asarray(x), jnp.asarray(u), jnp.asarray(d)))
    assert xdot.shape == (4,)
    ref = np_arm_accel(p, x, u, d)
    scale = np_arm_scale(p, x, u, d)
    assert xdot[0] == x[1] and xdot[2] == x[3]
    np.testing.assert_array_less(np.abs(xdot[[1, 3]] - ref), 1e-12 * scale)
    # The implicit form itself: M l^2/alpha_m (phi'' + a1 phi' + a2 phi + g/l sin phi + d1) = u1.
    phi, dphi, l, dl = x
    a1 = p.alpha_f / (p.M * l**2) + 2 * dl / l
    a2 = p.alpha_s / (p.M * l**2)
    lhs1 = p.M * l**2 / p.alpha_m * (xdot[1] + a1 * dphi + a2 * phi + p.g / l * np.sin(phi) + d[0])
    a3, a4 = p.k_f / p.M, p.k_s / p.M - dphi**2
    lhs2 = p.M / p.k_m * (xdot[3] + a3 * dl + a4 * l - p.g * np.cos(phi) + d[1])
    np.testing.assert_allclose([lhs1, lhs2], u, rtol=1e-11, atol=1e-11 * np.max(np.abs(u)))


def test_arm_dynamics_jit_and_vmap_over_cases():
    ps = ArmParams(*(jnp.asarray([getattr(c[0], n) for c in CASES]) for n in PARAM_NAMES))
    xs, us, ds = (jnp.asarray(np.stack([c[i] for c in CASES])) for i in (1, 2, 3))
    batched = np.asarray(jax.jit(jax.vmap(arm_dynamics))(ps, xs, us, ds))
    for i, (p, x, u, d) in enumerate(CASES):
        single = np.asarray(arm_dynamics(p, jnp.asarray(x), jnp.asarray(u), jnp.asarray(d)))
        np.testing.assert_allclose(batched[i], single, rtol=1e-14, atol=1e-14)


def test_default_gravity():
    p = paper.TRUE_PARAMS
    assert ArmParams(*p[:7]).g == 9.81
    # At rest, hanging straight down (phi = 0, l = 1), no input: l'' = -(k_s/M) l + g.
    x = jnp.array([0.0, 0.0, 1.0, 0.0])
    xdot = arm_dynamics(ArmParams(*p[:7]), x, jnp.zeros(2), jnp.zeros(2))
    np.testing.assert_allclose(xdot, [0.0, 0.0, 0.0, -p.k_s / p.M + 9.81], atol=1e-15)


@pytest.mark.parametrize("case", range(0, len(CASES), 4))
def test_nominal_inverse_is_exact(case):
    p, x, _, d = CASES[case]
    v = jnp.asarray(np.random.RandomState(100 + case).uniform(-30, 30, size=2))
    x = jnp.asarray(x)
    u = nominal_inverse(p, x, v)
    np.testing.assert_allclose(input_gain(p, x) * u + drift(p, x), v, rtol=1e-12, atol=1e-12)
    # Through the full dynamics: without disturbance the model accelerates exactly as v.
    xdot = arm_dynamics(p, x, u, jnp.zeros(2))
    np.testing.assert_allclose(xdot[jnp.array([1, 3])], v, rtol=1e-12, atol=1e-12)
    # And with a disturbance, by exactly -d (d enters as an acceleration).
    xdot_d = arm_dynamics(p, x, u, jnp.asarray(d))
    np.testing.assert_allclose(xdot_d[jnp.array([1, 3])], v - d, rtol=1e-12, atol=1e-11)
    # The inverse is the inverse: u -> acceleration -> u.
    u2 = nominal_inverse(p, x, input_gain(p, x) * u + drift(p, x))
    np.testing.assert_allclose(u2, u, rtol=1e-12, atol=1e-12)


def test_input_gain_and_drift_split_the_dynamics():
    p, x, _u, _d = CASES[3]
    x = jnp.asarray(x)
    b = np.asarray(input_gain(p, x))
    np.testing.assert_allclose(b, [p.alpha_m / (p.M * x[2] ** 2), p.k_m / p.M], rtol=1e-15)
    f = np.asarray(drift(p, x))
    np.testing.assert_allclose(f, np_arm_accel(p, np.asarray(x), [0, 0], [0, 0]), rtol=1e-13)


@pytest.mark.expensive
def test_vmap_over_batch_of_params_equals_loop():
    rng = np.random.RandomState(7)
    plist = [random_params(rng) for _ in range(5)]
    batch = ArmParams(*(jnp.asarray([getattr(p, n) for p in plist]) for n in PARAM_NAMES))
    x = jnp.array([3.0, 0.5, 1.1, -0.2])
    u = jnp.array([4.0, -3.0])
    d = jnp.array([1.0, 2.0])
    v = jnp.array([-2.0, 5.0])

    out = jax.vmap(lambda p: arm_dynamics(p, x, u, d))(batch)
    inv = jax.vmap(lambda p: nominal_inverse(p, x, v))(batch)
    for i, p in enumerate(plist):
        np.testing.assert_allclose(out[i], arm_dynamics(p, x, u, d), rtol=1e-15, atol=1e-15)
        np.testing.assert_allclose(inv[i], nominal_inverse(p, x, v), rtol=1e-15, atol=1e-15)
        np.testing.assert_allclose(
            out[i, [1, 3]], np_arm_accel(p, np.asarray(x), u, d), rtol=1e-12, atol=1e-12
        )

    # Batched params with a scalar (unbatched) g through in_axes.
    batch_g = batch._replace(g=9.81)
    axes = ArmParams(*([0] * 7), g=None)
    out_g = jax.vmap(lambda p: arm_dynamics(p, x, u, d), in_axes=(axes,))(batch_g)
    for i, p in enumerate(plist):
        np.testing.assert_allclose(out_g[i], arm_dynamics(p._replace(g=9.81), x, u, d), rtol=1e-15)
