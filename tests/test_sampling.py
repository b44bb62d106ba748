"""Tests of dobjax.sampling: reproducible batches of scenarios, their ranges and their shapes.

Every draw runs under the suite's ``jax_numpy_rank_promotion="raise"`` (tests/conftest.py).
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import SETUPS

from dobjax import paper, rollout
from dobjax.plant import ArmParams
from dobjax.sampling import Range, ScenarioDistribution, fixed, sample_scenarios
from tuning import config

N = 5


@pytest.fixture(scope="module")
def dist():
    """The default tuning distribution (uniform and log-uniform ranges, some fixed)."""
    return config.distribution(config.load())


def leaves(tree):
    return [np.asarray(v) for v in jax.tree.leaves(tree)]


def custom_distribution(**over):
    """Every range given explicitly: each kind (uniform, log-uniform, fixed) appears."""
    kw = dict(
        centre=paper.scenario(),
        params=ArmParams(
            M=Range(1.0, 2.0),
            alpha_m=Range(0.1, 10.0, True),
            alpha_s=Range(0.5, 1.5),
            alpha_f=fixed(0.45),
            k_m=Range(0.2, 0.8, True),
            k_s=Range(0.6, 0.9),
            k_f=Range(0.3, 0.6),
            g=fixed(9.81),
        ),
        amplitude_scale=Range(0.5, 1.5),
        frequency_scale=Range(0.5, 2.0, True),
        phase=Range(-1.0, 1.0),
        bias=Range(-3.0, 3.0),
        initial_offset=(Range(-0.1, 0.1), fixed(0.0), Range(-0.05, 0.0), fixed(0.25)),
    )
    kw.update(over)
    return ScenarioDistribution(**kw)


def test_sampling_under_rank_promotion_raise(dist):
    """Sampling does not rely on rank promotion: the (2, J) centre amplitudes and frequencies
    are broadcast explicitly against the (n, 2, J) draws."""
    assert jax.config.jax_numpy_rank_promotion == "raise"
    s = sample_scenarios(dist, jax.random.PRNGKey(0), 3)
    assert s.disturbance.amplitude.shape == (3, 2, 2)
    assert s.disturbance.frequency.shape == (3, 2, 2)


@pytest.mark.expensive
def test_same_key_same_draws(dist):
    key = jax.random.PRNGKey(7)
    a, b = sample_scenarios(dist, key, N), sample_scenarios(dist, key, N)
    for x, y in zip(leaves(a), leaves(b), strict=True):
        np.testing.assert_array_equal(x, y)
    # Under jit too, to rounding (XLA's fused exp/log of the log-uniform draws may differ from
    # the op-by-op ones in the last bit).
    c = jax.jit(lambda k: sample_scenarios(dist, k, N))(key)
    for x, y in zip(leaves(a), leaves(c), strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-15, atol=0)


def test_different_keys_differ(dist):
    a = sample_scenarios(dist, jax.random.PRNGKey(0), N)
    b = sample_scenarios(dist, jax.random.PRNGKey(1), N)
    for f in ("M", "alpha_m", "alpha_s", "alpha_f", "k_m", "k_s", "k_f"):
        assert np.all(getattr(a.params, f) != getattr(b.params, f)), f
    assert np.all(a.disturbance.amplitude != b.disturbance.amplitude)
    assert np.all(a.disturbance.frequency != b.disturbance.frequency)
    assert np.all(a.disturbance.phase != b.disturbance.phase)
    # Fixed ranges stay fixed whatever the key.
    np.testing.assert_array_equal(a.params.g, b.params.g)
    np.testing.assert_array_equal(a.disturbance.bias, b.disturbance.bias)


def test_leaves_are_independent(dist):
    """Ranges that are equal (alpha_m and k_m, alpha_s and k_s, ...) still get their own draws,
    and so does every entry of an array-valued leaf and every scenario of the batch."""
    s = sample_scenarios(dist, jax.random.PRNGKey(3), N)
    assert np.all(s.params.alpha_m != s.params.k_m)
    assert np.all(s.params.alpha_s != s.params.k_s)
    assert np.all(s.params.alpha_f != s.params.k_f)
    for leaf in (s.params.M, s.disturbance.phase, s.disturbance.amplitude):
        flat = np.asarray(leaf).reshape(-1)
        assert len(np.unique(flat)) == flat.size
    # The amplitude and frequency scales are not the same uniform numbers in another range.
    c = paper.scenario().disturbance
    ua = (np.asarray(s.disturbance.amplitude) / np.asarray(c.amplitude) - 0.75) / 0.5
    uf = (np.asarray(s.disturbance.frequency) / np.asarray(c.frequency) - 0.9) / 0.2
    assert np.max(np.abs(np.asarray(ua) - np.asarray(uf))) > 1e-3


@pytest.mark.parametrize("n", [1, 4])
def test_every_leaf_has_leading_axis_n(dist, n):
    s = sample_scenarios(dist, jax.random.PRNGKey(0), n)
    centre = paper.scenario()
    for leaf, ref in zip(jax.tree.leaves(s), jax.tree.leaves(centre), strict=True):
        assert leaf.shape == (n, *jnp.shape(ref)), (leaf.shape, jnp.shape(ref))
        assert leaf.dtype == jnp.float64
    # The reference is the centre's, repeated.
    for leaf, ref in zip(
        jax.tree.leaves(s.reference), jax.tree.leaves(centre.reference), strict=True
    ):
        np.testing.assert_array_equal(leaf, np.broadcast_to(ref, leaf.shape))


def test_draws_lie_in_their_ranges():
    d = custom_distribution()
    s = sample_scenarios(d, jax.random.PRNGKey(11), 2000)
    for f, r in zip(ArmParams._fields, d.params, strict=True):
        v = np.asarray(getattr(s.params, f))
        assert np.all(v >= r.low) and np.all(v <= r.high), f
        if r.low < r.high:
            # They fill the range: the extremes of 2000 draws are near both ends (in log space
            # for a log-uniform range).
            w, lo, hi = (np.log(v), np.log(r.low), np.log(r.high)) if r.log else (v, r.low, r.high)
            assert w.min() < lo + 0.01 * (hi - lo) and w.max() > hi - 0.01 * (hi - lo), f
    centre = d.centre.disturbance
    amp = np.asarray(s.disturbance.amplitude) / np.asarray(centre.amplitude)
    freq = np.asarray(s.disturbance.frequency) / np.asarray(centre.frequency)
    for v, r in ((amp, d.amplitude_scale), (freq, d.frequency_scale)):
        assert np.all(v >= r.low * (1 - 1e-15)) and np.all(v <= r.high * (1 + 1e-15))
    for v, r in ((s.disturbance.phase, d.phase), (s.disturbance.bias, d.bias)):
        v = np.asarray(v)
        assert np.all(v >= r.low) and np.all(v <= r.high)
    off = np.asarray(s.initial_offset)
    assert off.shape == (2000, 4)
    for i, r in enumerate(d.initial_offset):
        assert np.all(off[:, i] >= r.low) and np.all(off[:, i] <= r.high), i


def test_uniform_and_log_uniform_medians():
    """Over many draws the median of a log-uniform range is its geometric mean and that of a
    uniform range its midpoint (a range spanning a factor 100 separates the two clearly)."""
    d = custom_distribution()
    n = 4000
    s = sample_scenarios(d, jax.random.PRNGKey(5), n)
    # The sample median's relative standard error is ~ log(high/low) / (2 sqrt(n)): 3.6 % for
    # alpha_m (factor 100), 1.1 % for k_m (factor 4); tolerances are four of those.
    for f, rtol in (("alpha_m", 0.15), ("k_m", 0.045)):
        r = getattr(d.params, f)
        v = np.asarray(getattr(s.params, f))
        geo = math.sqrt(r.low * r.high)
        assert np.median(v) == pytest.approx(geo, rel=rtol), f
        assert abs(np.median(v) - 0.5 * (r.low + r.high)) > 3 * rtol * geo, f
        # log(v) is uniform: its mean is the midpoint of the log range.
        assert np.mean(np.log(v)) == pytest.approx(
            math.log(geo), abs=0.03 * math.log(r.high / r.low)
        )
    m = np.asarray(s.params.M)
    assert np.median(m) == pytest.approx(1.5, abs=0.03)
    assert np.mean(m) == pytest.approx(1.5, abs=0.02)
    fs = np.asarray(s.disturbance.frequency) / np.asarray(d.centre.disturbance.frequency)
    assert np.median(fs) == pytest.approx(1.0, rel=0.03)  # log-uniform on [0.5, 2]


def test_fixed_ranges_give_the_fixed_value():
    d = custom_distribution()
    s = sample_scenarios(d, jax.random.PRNGKey(2), 7)
    np.testing.assert_array_equal(s.params.g, np.full(7, 9.81))
    np.testing.assert_array_equal(s.params.alpha_f, np.full(7, 0.45))
    np.testing.assert_array_equal(np.asarray(s.initial_offset)[:, 1], np.zeros(7))
    np.testing.assert_array_equal(np.asarray(s.initial_offset)[:, 3], np.full(7, 0.25))
    # A fixed scale leaves the centre's amplitudes; a log-uniform range of zero width gives its
    # value (to rounding: exp(log(v))).
    d2 = custom_distribution(amplitude_scale=fixed(1.0), frequency_scale=Range(2.0, 2.0, True))
    s2 = sample_scenarios(d2, jax.random.PRNGKey(2), 3)
    c = d2.centre.disturbance
    np.testing.assert_array_equal(s2.disturbance.amplitude, np.broadcast_to(c.amplitude, (3, 2, 2)))
    np.testing.assert_allclose(
        s2.disturbance.frequency,
        np.broadcast_to(2.0 * np.asarray(c.frequency), (3, 2, 2)),
        rtol=1e-15,
    )


def test_default_distribution_fixed_leaves(dist):
    s = sample_scenarios(dist, jax.random.PRNGKey(0), N)
    np.testing.assert_array_equal(s.params.g, np.full(N, 9.81))
    np.testing.assert_array_equal(s.disturbance.bias, np.zeros((N, 2)))
    np.testing.assert_array_equal(s.initial_offset, np.zeros((N, 4)))


@pytest.mark.expensive
def test_vmapped_rollout_over_a_sampled_batch(dist):
    n, horizon, dt = 3, 0.2, 1e-3
    s = sample_scenarios(dist, jax.random.PRNGKey(4), n)
    setup = SETUPS["dob"]
    trajs = jax.jit(
        jax.vmap(lambda sc: rollout(setup.controller, setup.gains, sc, horizon=horizon, dt=dt))
    )(s)
    steps = round(horizon / dt)
    assert trajs.x.shape == (n, steps + 1, 4)
    assert trajs.u.shape == (n, steps + 1, 2)
    assert not np.any(np.asarray(trajs.diverged))
    assert np.all(np.isfinite(np.asarray(trajs.x)))
    # Different plants and disturbances give different closed loops.
    x = np.asarray(trajs.x)
    assert np.max(np.abs(x[0] - x[1])) > 1e-6 and np.max(np.abs(x[1] - x[2])) > 1e-6


# ----------------------------------------------------------------------------- per-index draws


@pytest.mark.expensive
def test_indexed_draws_do_not_depend_on_the_batch(dist):
    """Scenario i is the same wherever it sits in the batch and whatever else is drawn with it."""
    from dobjax.sampling import sample_scenarios_at

    key = jax.random.PRNGKey(11)
    # one batch (one compile): scenarios 0..4, then 7, 4, 3, 6, 5, 0 at other positions
    both = jax.jit(lambda i: sample_scenarios_at(dist, key, i))(
        jnp.array([0, 1, 2, 3, 4, 7, 4, 3, 6, 5, 0])
    )
    a = jax.tree.map(lambda v: v[:5], both)
    b = jax.tree.map(lambda v: v[5:], both)
    for x, y in zip(leaves(a), leaves(b), strict=True):
        np.testing.assert_array_equal(x[3], y[2])
        np.testing.assert_array_equal(x[4], y[1])
        np.testing.assert_array_equal(x[0], y[5])
    # distinct scenarios differ, and each draw lies in its range
    m = np.asarray(a.params.M)
    assert len(np.unique(m)) == 5 and np.all((m >= 1.3) & (m <= 1.7))
    np.testing.assert_array_equal(np.asarray(a.params.g), 9.81)


@pytest.mark.expensive
def test_noise_draws():
    from dobjax.sampling import NoiseDistribution, sample_noise_at

    noise = NoiseDistribution((Range(0.0, 0.1), fixed(0.0), Range(1e-3, 1e-1, True), fixed(0.25)))
    key = jax.random.PRNGKey(0)
    std, keys = sample_noise_at(noise, key, jnp.arange(6))
    std, keys = np.asarray(std), np.asarray(keys)
    assert std.shape == (6, 4) and keys.shape == (6, 2) and keys.dtype == np.uint32
    assert np.all((std[:, 0] >= 0) & (std[:, 0] <= 0.1)) and len(np.unique(std[:, 0])) == 6
    assert np.all(std[:, 1] == 0.0) and np.all(std[:, 3] == 0.25)
    assert np.all((std[:, 2] >= 1e-3) & (std[:, 2] <= 1e-1))
    assert len({tuple(k) for k in keys}) == 6
    s2, k2 = sample_noise_at(noise, key, jnp.array([5, 2]))
    np.testing.assert_array_equal(np.asarray(s2), std[[5, 2]])
    np.testing.assert_array_equal(np.asarray(k2), keys[[5, 2]])
