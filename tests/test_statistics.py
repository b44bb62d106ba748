"""Tests of tuning.evaluate.statistics' bound on the failure rate: the one-sided Clopper-Pearson
upper bound against scipy's beta quantile, its edge cases and its wording."""

import pytest
from scipy.stats import beta, binom

from tuning.evaluate import bound_in_words, clopper_pearson_upper, failure_bound

CASES = [(0, 10_000, 0.999), (0, 64, 0.95), (1, 64, 0.999), (3, 10_000, 0.999),
         (157, 1000, 0.999), (50, 64, 0.95), (3015, 10_000, 0.999), (63, 64, 0.5)]  # fmt: skip


@pytest.mark.parametrize(("k", "n", "c"), CASES)
def test_the_bound_is_the_beta_quantile(k, n, c):
    p = clopper_pearson_upper(k, n, c)
    assert p == pytest.approx(beta.ppf(c, k + 1, n - k), rel=1e-10)
    # its defining property: k or fewer failures have probability 1 - c at p
    assert binom.cdf(k, n, p) == pytest.approx(1 - c, rel=1e-6)


def test_no_failure_in_n_gives_the_closed_form_and_all_failures_give_one():
    assert clopper_pearson_upper(0, 10_000, 0.999) == pytest.approx(6.9054e-4, rel=1e-4)
    assert clopper_pearson_upper(5, 5, 0.999) == 1.0
    b = failure_bound(0, 10_000)
    assert b == {"diverged": 0, "scenarios": 10_000, "confidence": 0.999, "upper": b["upper"]}
    assert bound_in_words(b) == "P(divergence) <= 0.00069 at 99.9% confidence"


@pytest.mark.parametrize(("k", "n", "c"), [(-1, 5, 0.9), (6, 5, 0.9), (0, 0, 0.9), (0, 5, 1.0)])
def test_bad_arguments_are_refused(k, n, c):
    with pytest.raises(ValueError, match=r"need 0 <= k <= n|confidence must be in"):
        clopper_pearson_upper(k, n, c)
