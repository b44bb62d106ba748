"""Tests of tuning.robust: the robust rounds of training.worst_case_rounds (their config checks,
and a tiny job whose rounds add the worst cases found to the training batch)."""

import json

import pytest

from tuning import cli, config, stages
from tuning.config import ConfigError

TINY = {
    "simulation": {"horizon": 0.2},
    "training": {"batch": 2, "heldout_batch": 2, "worst_case_rounds": 1, "worst_cases": 1},
    "lbfgs": {"iterations": 2},
}


@pytest.mark.parametrize(
    ("training", "match"),
    [
        ({"worst_case_rounds": 1, "worst_cases": 3, "batch": 2}, "more than the training.batch"),
        ({"worst_case_rounds": -1}, "must not be negative"),
        ({"worst_case_rounds": 101}, "beyond the limit of 100"),
        ({"worst_cases": 0}, "must be positive"),
    ],
)
def test_bad_rounds_are_refused_in_one_line(training, match):
    with pytest.raises(ConfigError, match=match) as e:
        config.load(None, {"training": training})
    assert "\n" not in str(e.value)


def test_round_paths_sit_beside_the_output(tmp_path):
    assert stages.round_path(tmp_path / "t.json", 0, 2) == tmp_path / "t.round0.json"
    assert stages.round_path(tmp_path / "t.json", 2, 2) == tmp_path / "t.json"


@pytest.mark.slow  # a whole tune of two rounds (a minute): in .ci/run's -m slow step
def test_each_round_adds_the_worst_cases_found(tmp_path, capsys):
    cfg_file = tmp_path / "robust.json"
    cfg_file.write_text(json.dumps(TINY))
    out = tmp_path / "t.json"
    assert cli.main(["tune", "--config", str(cfg_file), "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    rows = doc["history"]["robust_rounds"]
    assert [r["round"] for r in rows] == [0, 1]
    assert [r["training_batch"] for r in rows] == [2, 3]  # the batch and one worst case
    first = rows[0]
    assert len(first["starts"]) == 1 and first["starts"][0] in (0, 1)
    # the ascent keeps the best point seen: never below its start
    assert first["found_costs"][0] >= first["start_costs"][0]
    # round 1 starts from round 0's gains on the batch and the worst case: its first cost is
    # their mean (a program compiled for round 0's batch would give round 0's final cost)
    expected = (2 * rows[0]["final_cost"] + first["found_costs"][0]) / 3
    assert doc["history"]["initial_cost"] == pytest.approx(expected, rel=1e-9)
    for r in rows:
        assert r["worst_cost"] >= r["mean_cost"] > 0
    assert doc["config"]["training"]["worst_case_rounds"] == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["robust.json", "t.json"]
    assert "round 1:" in capsys.readouterr().err
