"""The certificate of a chance goal (tuning.certificate) and the goals that state one.

The Clopper-Pearson bound against scipy's beta quantile; the most violations that still
certify, and the fewest scenarios that can certify at all; the config's refusals (alpha, the
certificate's seed and size, two goals of one metric and stat, a bound beyond the metric's
range); a chance goal's CVaR on a batch against its definition in numpy.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import beta

from tuning import certificate, config, goals
from tuning.config import ConfigError

PEAK = {"metric": "max_abs_control", "stat": "quantile", "alpha": 0.98, "bound": [1300, 1000]}
NO_ALPHA = {k: v for k, v in PEAK.items() if k != "alpha"}


@pytest.mark.parametrize(
    ("k", "n", "c"),
    [(1, 10, 0.9), (5, 100, 0.999), (21, 2000, 0.999), (22, 2000, 0.999), (7, 2000, 0.999),
     (1151, 10_000, 0.999), (3, 7, 0.5), (499, 1000, 0.99)],
)  # fmt: skip
def test_the_upper_bound_is_scipys_beta_quantile(k, n, c):
    assert certificate.clopper_pearson_upper(k, n, c) == pytest.approx(
        beta.ppf(c, k + 1, n - k), rel=1e-12
    )


def test_the_most_violations_that_certify_and_the_fewest_scenarios():
    for alpha, n, c in ((0.98, 2000, 0.999), (0.99, 2000, 0.999), (0.9, 50, 0.95)):
        k = certificate.allowed_violations(alpha, n, c)
        assert certificate.clopper_pearson_upper(k, n, c) <= 1 - alpha
        assert certificate.clopper_pearson_upper(k + 1, n, c) > 1 - alpha
    assert certificate.allowed_violations(0.98, 2000) == 21
    assert certificate.allowed_violations(0.99, 2000) == 7
    need = certificate.scenarios_needed(0.99)  # (1 - alpha)^N <= 1 - confidence
    assert certificate.allowed_violations(0.99, need) == 0
    assert certificate.allowed_violations(0.99, need - 1) == -1
    cert = certificate.certificate(21, 2000, 0.98, 0.999, 7)
    assert cert["met"] and cert["seed"] == 7 and cert["violations"] == 21
    assert not certificate.certificate(22, 2000, 0.98, 0.999, 7)["met"]


def test_too_few_certificate_scenarios_are_refused_naming_what_would_do():
    with pytest.raises(ConfigError) as e:
        config.load(None, {"goals": [PEAK], "certificate": {"scenarios": 300}})
    msg = str(e.value)
    need = certificate.scenarios_needed(0.98)
    assert "can never certify goals[0]" in msg and f"at least {need} scenarios" in msg
    assert "\n" not in msg
    config.load(None, {"goals": [PEAK], "certificate": {"scenarios": need}})


@pytest.mark.parametrize(
    ("over", "words"),
    [
        ({"goals": [{**PEAK, "alpha": 1.0}]}, "must be in [0, 1)"),
        ({"goals": [{**PEAK, "alpha": 0.0}]}, "must be in (0, 1)"),
        ({"goals": [NO_ALPHA]}, "'goals[0].alpha' is missing"),
        ({"goals": [{**PEAK, "stat": "mean"}]}, "only for stat"),
        ({"goals": [PEAK, {**PEAK, "bound": 900}]}, "repeats goals[0]'s metric and stat"),
        ({"goals": [{"metric": "saturated_fraction", "stat": "mean", "bound": 1.5}],
          "actuator": {"limit": [1000, 1000]}}, "outside the range of saturated_fraction"),
        ({"certificate": {"seed": 0}}, "'certificate.seed' = 0 is seed"),
        ({"seed": 4, "certificate": {"seed": 5}}, "is the held-out seed"),
        ({"certificate": {"scenarios": 0}}, "'certificate.scenarios' must be positive"),
        ({"certificate": {"confidence": 1.0}}, "'certificate.confidence'"),
    ],
)  # fmt: skip
def test_bad_goals_and_certificates_are_one_line(over, words):
    with pytest.raises(ConfigError) as e:
        config.load(None, over)
    assert words in str(e.value) and "\n" not in str(e.value)


def test_the_certificate_seed_defaults_apart_from_training_and_heldout():
    for seed in (0, 9):
        cfg = config.load(None, {"seed": seed})
        assert cfg.certificate.seed == seed + 2
    cfg = config.load(None, {"seed": 9, "certificate": {"seed": 3}})
    assert cfg.certificate.seed == 3


def test_a_chance_goals_constraint_is_its_smoothed_count_of_violations():
    g = goals.Goal("max_abs_control", "quantile", 0.98, (10.0, 4.0))
    rng = np.random.default_rng(0)
    m = rng.uniform(0, 12, (50, 2))
    ok = rng.uniform(size=50) > 0.1
    for allow in (0.0, 2.5, 7.0):
        v = np.where(ok[:, None], m / np.array([10.0, 4.0]), goals.DIVERGED_VALUE)
        count = np.sum(1.0 / (1.0 + np.exp(-(v - 1.0) / goals.SMOOTH)), axis=0)
        expected = 1 - count / (allow + 0.5)
        c = goals.quantile_constraint(g, jnp.asarray(m), jnp.asarray(ok), allow)
        np.testing.assert_allclose(np.asarray(c), expected, rtol=1e-13)
    # positive when at most `allow` scenarios are beyond the bound (clear of it)
    m = np.array([[5.0, 1.0]] * 10 + [[11.0, 1.0]] * 2)
    ok = np.ones(12, bool)
    assert goals.quantile_constraint(g, jnp.asarray(m), jnp.asarray(ok), 1.0)[0] < 0
    assert goals.quantile_constraint(g, jnp.asarray(m), jnp.asarray(ok), 2.0)[0] > 0
    assert goals.quantile_constraint(g, jnp.asarray(m), jnp.asarray(~ok), 11.0)[0] < 0  # diverged
    # the tuner aims at a share of what the certificate allows: 21 of 2000 for alpha 0.98
    rate = certificate.allowed_violations(0.98, 2000) / 2000
    assert goals.allowed(rate, 1024) == pytest.approx(goals.SAFETY * 21 / 2000 * 1024)
