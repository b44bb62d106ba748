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


@pytest.mark.expensive
def test_confidence_flag_reaches_the_summary_and_a_bad_one_is_refused(tmp_path, capsys):
    import json
    from pathlib import Path

    from tuning import cli

    gains = Path(__file__).resolve().parents[1] / "results" / "tuned_dob.json"

    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"simulation": {"horizon": 0.2}, "evaluation": {"scenarios": 8}}))
    out = tmp_path / "ev"
    bad = ["evaluate", "--gains", str(gains), "--config", str(cfg)]
    assert cli.main([*bad, "--confidence", "1.0", "--out", str(out)]) == 2
    assert "--confidence must be in (0, 1)" in capsys.readouterr().err and not out.exists()
    assert cli.main([*bad, "--confidence", "0.95", "--no-paper", "--out", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())["gain_sets"]["tuned_dob"]
    assert s["failure_bound"] == failure_bound(s["diverged"], 8, 0.95)
    assert s["failure_bound"]["confidence"] == 0.95
