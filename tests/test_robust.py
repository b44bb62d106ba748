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


def _tune(tmp_path, job: dict, name: str) -> dict:
    """``dobjax tune`` of ``job`` written to ``tmp_path / name``, its gain file read back."""
    cfg_file = tmp_path / name
    cfg_file.write_text(json.dumps(job))
    out = tmp_path / "t.json"
    assert cli.main(["tune", "--config", str(cfg_file), "--out", str(out)]) == 0
    return json.loads(out.read_text())


@pytest.mark.slow  # a whole tune of two rounds (a minute): in .ci/run's -m slow step
def test_each_round_adds_the_worst_cases_found(tmp_path, capsys):
    doc = _tune(tmp_path, TINY, "robust.json")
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


@pytest.mark.slow  # compiles the pool's forward batch and the goal's ascent (20-30 s)
def test_with_goals_the_rounds_climb_the_goal_most_violated(monkeypatch):
    """With a goal of one scenario, a robust round's worst cases are the goal pool's scenarios
    furthest beyond a goal (a diverged one first), climbed on that goal's normalised value:
    the ascent keeps its best point, never below the start, and the scenario found, simulated
    again, has the value the ascent reports. With mean goals only there are none (the tracking
    cost's worst cases are the round's)."""
    import numpy as np

    from tuning import robust, worstcase
    from tuning.problem import Problem

    monkeypatch.setattr(worstcase, "STEPS", 3)
    peak = {"metric": "max_abs_control", "stat": "quantile", "alpha": 0.9, "bound": [900, 700]}
    cfg = config.load(None, {**TINY, "training": {**TINY["training"], "goal_scenarios": 12},
                             "goals": [peak]})  # fmt: skip
    p = Problem.of(cfg)
    z = p.start()
    found, record = robust.goal_worst_cases(p, z, 2)
    m = p.metrics(p.param.to_gains(z), p.pool)
    v = np.max(np.asarray(m["max_abs_control"]) / np.asarray(peak["bound"]), axis=1)
    v = np.where(m["diverged"], np.inf, v)
    assert record["pool_starts"] == [int(i) for i in np.argsort(-v, kind="stable")[:2]]
    for start, end in zip(record["start_values"], record["found_values"], strict=True):
        assert start is None or end >= start
    again = p.metrics(p.param.to_gains(z), found)
    for row, (c, value, div) in enumerate(
        zip(record["climbed"], record["found_values"], record["found_diverged"], strict=True)
    ):
        if not div:
            got = again["max_abs_control"][row, c["index"]] / peak["bound"][c["index"]]
            assert got == pytest.approx(value, rel=1e-9)
    mean = {"metric": "control_variation_per_s", "stat": "mean", "bound": [6800, 3300]}
    only_mean = Problem.of(config.load(None, {**TINY, "goals": [mean]}))
    assert robust.goal_worst_cases(only_mean, z, 1) is None


@pytest.mark.slow  # a whole tune with a goal and a robust round: in .ci/run's -m slow step
def test_a_robust_round_with_a_chance_goal_runs_the_whole_plan(tmp_path):
    """With a chance goal, the robust round adds the goal's worst cases (climbed from the
    pool) and the job still ends with the certificate."""
    peak = {"metric": "max_abs_control", "stat": "quantile", "alpha": 0.9, "bound": [5000, 5000]}
    job = {**TINY, "training": {**TINY["training"], "goal_scenarios": 8, "goal_rounds": 0},
           "certificate": {"scenarios": 100}, "goals": [peak]}  # fmt: skip
    doc = _tune(tmp_path, job, "robust_goal.json")
    rows = doc["history"]["robust_rounds"]
    assert [r["training_batch"] for r in rows] == [2, 3]
    assert rows[0]["searched"] == "goals" and len(rows[0]["pool_starts"]) == 1
    assert rows[0]["found_values"][0] >= (rows[0]["start_values"][0] or 0.0)
    assert doc["goals"][0]["certificate"]["scenarios"] == 100
    assert sorted(p.name for p in tmp_path.iterdir()) == ["robust_goal.json", "t.json"]
