"""Hard goals (tuning.goals): the config's validation, the statistics, the constraints' Jacobian
against finite differences, L-BFGS's feasibility phase on a numpy problem, and each method
meeting a binding goal on a tiny tuning job (the gain file's goals list, an unmeetable goal's
reason)."""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tuning import config, gainset, goals, tune
from tuning.methods import lbfgs
from tuning.problem import Problem, keys

PEAK = {"metric": "max_abs_control", "stat": "max", "bound": [1250, 1000]}
VARIATION = {"metric": "control_variation_per_s", "stat": "mean", "bound": [6800, 3300]}


def error_of(overrides) -> str:
    with pytest.raises(config.ConfigError) as e:
        config.load(None, overrides)
    msg = str(e.value)
    assert "\n" not in msg
    return msg


# ----------------------------------------------------------------------------- the config


def test_the_issue_s_goals_load_and_record_as_written():
    cfg = config.load(None, {"goals": [PEAK, VARIATION]})
    assert cfg.to_dict()["goals"] == [PEAK, VARIATION]
    parsed = cfg.parsed["goals"]
    assert parsed[0] == goals.Goal("max_abs_control", "max", 0.9, (1250.0, 1000.0))
    assert parsed[1].bound == (6800.0, 3300.0)
    assert config.load(None, cfg.to_dict()) == cfg
    assert config.load().goals == ()  # none by default
    one = config.load(None, {"goals": [{"metric": "rms_error", "stat": "cvar", "alpha": 0.75,
                                        "bound": 0.01}]})  # fmt: skip
    assert one.parsed["goals"][0] == goals.Goal("rms_error", "cvar", 0.75, (0.01, 0.01))


@pytest.mark.parametrize(
    "goal, words",
    [
        ({**PEAK, "metric": "peak_torque"}, ["'goals[0].metric'", "must be one of"]),
        ({**PEAK, "bound": [1, 2, 3]}, ["'goals[0].bound'", "one per input (2)", "3 values"]),
        ({**PEAK, "bound": [1250, -1]}, ["'goals[0].bound[1]'", "must be positive"]),
        ({**PEAK, "bound": 0}, ["'goals[0].bound'", "must be positive"]),
        ({**PEAK, "stat": "median"}, ["'goals[0].stat'", "must be one of"]),
        ({**PEAK, "weight": 2}, ["unknown config key 'goals[0].weight'"]),
        ({**PEAK, "alpha": 0.5}, ["'goals[0].alpha'", "only for stat"]),
        ({"metric": "rms_error", "stat": "max"}, ["'goals[0].bound' is missing"]),
        ({**PEAK, "bound": "1"}, ["'goals[0].bound'", "must be a number"]),
        (
            {"metric": "saturated_fraction", "stat": "mean", "bound": 0.1},
            ["'goals[0].metric'", "needs 'actuator.limit'"],
        ),
    ],
)
def test_a_bad_goal_is_a_one_line_error(goal, words):
    msg = error_of({"goals": [VARIATION, goal][1:]})
    for w in words:
        assert w in msg, msg


def test_goals_must_be_a_list_of_objects():
    assert "must be a list of goals" in error_of({"goals": PEAK})
    assert "must be an object" in error_of({"goals": [3]})


def test_the_saturated_fraction_with_a_limit():
    cfg = config.load(None, {"actuator": {"limit": [2000, 2000]},
                             "goals": [{"metric": "saturated_fraction", "stat": "mean",
                                        "bound": 0.05}]})  # fmt: skip
    assert cfg.parsed["goals"][0].bound == (0.05, 0.05)


# ----------------------------------------------------------------------------- the statistics


def test_the_statistics_leave_out_the_diverged():
    rng = np.random.default_rng(0)
    m = rng.uniform(1, 2, (10, 2))
    ok = np.ones(10, bool)
    ok[3] = False
    m[3] = 100.0  # a diverged scenario: left out
    kept = m[ok]
    np.testing.assert_allclose(goals.stat(jnp.asarray(m), jnp.asarray(ok), "mean", 0.9),
                               kept.mean(0), rtol=1e-14)  # fmt: skip
    np.testing.assert_allclose(goals.stat(jnp.asarray(m), jnp.asarray(ok), "max", 0.9),
                               kept.max(0), rtol=1e-14)  # fmt: skip
    worst = np.sort(kept, axis=0)[::-1][:3]  # ceil(0.3 * 10) = 3 of the batch
    np.testing.assert_allclose(goals.stat(jnp.asarray(m), jnp.asarray(ok), "cvar", 0.7),
                               worst.mean(0), rtol=1e-14)  # fmt: skip


def test_the_report_and_the_reason_of_a_missed_goal():
    g = (goals.Goal("max_abs_control", "max", 0.9, (100.0, 50.0)),
         goals.Goal("rms_error", "mean", 0.9, (0.1, 0.1)))  # fmt: skip
    rows = goals.report(g, [90.0, 60.0, 0.05, 0.01], [95.0, 55.0, 0.06, 0.02])
    assert rows[0] == {"metric": "max_abs_control", "stat": "max", "bound": [100.0, 50.0],
                       "training": [90.0, 60.0], "heldout": [95.0, 55.0], "met": False}  # fmt: skip
    assert rows[1]["met"] is True
    reason = goals.unmet(g, [90.0, 60.0, 0.05, 0.01], ("phi", "l"))
    assert reason.startswith("goal_unmet: max_abs_control max [u2] = 60 > bound 50")
    assert "missed by 10, 20%" in reason and "rms_error" not in reason
    assert goals.unmet(g, [90.0, 50.0, 0.05, 0.01], ("phi", "l")) is None


# ----------------------------------------------------------------------------- L-BFGS, numpy


def _goal_problem(bound: float):
    """min (x0 - 2)^2 + (x1 - 1)^2 with the goal x0 <= bound (c = 1 - x0 / bound)."""

    def constraint_fn(X):
        return np.ones((len(X), 1)), np.zeros((len(X), 1, 2))

    def evaluate_fn(X):
        out = []
        for x in np.asarray(X):
            f = (x[0] - 2) ** 2 + (x[1] - 1) ** 2
            g = np.array([2 * (x[0] - 2), 2 * (x[1] - 1)])
            c = np.array([1 - x[0] / bound])
            out.append(lbfgs.Evaluation(f, g, 0, np.zeros(2), c, np.array([[-1 / bound, 0.0]])))
        return out

    return constraint_fn, evaluate_fn


def _run_numpy(x0, bound, settings):
    constraint_fn, evaluate_fn = _goal_problem(bound)
    tuner = lbfgs.Tuner(settings, constraint_fn=constraint_fn, evaluate_fn=evaluate_fn,
                        points=lambda: np.array([x0]), unravel=lambda x: x, batch=1)  # fmt: skip
    state, rows = tuner.init(), []
    while tuner.done(state) is None:
        state, step = tuner.step(state)
        rows.append(step.row)
    return tuner.result(state), rows, evaluate_fn


def test_lbfgs_brings_a_violating_start_inside_then_minimises_on_the_goal():
    settings = lbfgs.Settings(iterations=60, stall_tol=1e-12, grad_tol=1e-9)
    (x, summary), rows, _ = _run_numpy([3.0, 0.0], 1.0, settings)
    assert rows[0]["phase"] == "feasibility" and rows[-1]["phase"] == "optimisation"
    # once inside, every accepted point meets the goal
    inside = [r for r in rows if r["phase"] == "optimisation"]
    assert all(r["goal_slack"] > 0 for r in inside)
    np.testing.assert_allclose(x, [1.0, 1.0], atol=5e-3)  # on the bound: x0 = 1
    assert x[0] < 1.0
    assert summary["final_cost"] == pytest.approx(1.0, abs=1e-2)


def test_lbfgs_without_goals_is_unchanged_by_them():
    """A start with goals far from binding takes the same path as without goals."""
    settings = lbfgs.Settings(iterations=30, stall_tol=1e-12, grad_tol=1e-9)
    (x, _), _, _ = _run_numpy([0.0, 0.0], 1e9, settings)

    def evaluate_plain(X):
        return [ev._replace(goals=None, goal_jac=None) for ev in _goal_problem(1e9)[1](X)]

    tuner = lbfgs.Tuner(
        settings, constraint_fn=_goal_problem(1e9)[0], evaluate_fn=evaluate_plain,
        points=lambda: np.array([[0.0, 0.0]]), unravel=lambda x: x, batch=1,
    )  # fmt: skip
    state = tuner.init()
    while tuner.done(state) is None:
        state, _ = tuner.step(state)
    x_plain, _ = tuner.result(state)
    np.testing.assert_allclose(x, x_plain, rtol=0, atol=1e-12)


# ----------------------------------------------------------------------------- the rollouts

TINY_JOB = {
    "simulation": {"horizon": 0.2},
    "training": {"batch": 2, "heldout_batch": 2},
    "lbfgs": {"iterations": 8},
}


def _job(goal_list, **more):
    return config.load(None, {**TINY_JOB, **more, "goals": goal_list})


@pytest.mark.slow  # the goal programs compiled (20 s): in .ci/run's -m slow step
@pytest.mark.expensive
def test_the_goals_jacobian_matches_finite_differences():
    """The rows of L-BFGS's evaluate program with goals (one forward pass, a reverse pass per
    row) against central differences of the goals' constraints, float64."""
    from jax.flatten_util import ravel_pytree

    cfg = _job([{"metric": "control_variation_per_s", "stat": "mean", "bound": [4000, 3000]},
                {"metric": "rms_error", "stat": "cvar", "alpha": 0.5, "bound": 0.2}])  # fmt: skip
    obj = Problem.of(cfg)
    train = obj.training
    z0 = obj.start()
    x0, unravel = ravel_pytree(z0)
    _, evaluate, _ = lbfgs.programs(obj, x0, unravel, 1)
    cost, grad, _, _, c, J = (np.asarray(a) for a in evaluate(x0[None]))
    goal = jax.jit(lambda x: obj.goal_loss(unravel(x), train)[2])
    np.testing.assert_allclose(np.asarray(goal(x0)), c[0], rtol=1e-12)
    h = 1e-6
    rng = np.random.default_rng(1)
    for _ in range(3):
        v = rng.standard_normal(x0.size)
        v /= np.linalg.norm(v)
        fd = (np.asarray(goal(x0 + h * v)) - np.asarray(goal(x0 - h * v))) / (2 * h)
        np.testing.assert_allclose(J[0] @ v, fd, rtol=1e-5, atol=1e-8)
    assert np.all(np.isfinite(grad)) and math.isfinite(float(cost[0]))


@pytest.mark.slow  # 38 s compiling the goal programs with a tail: in .ci/run's -m slow step
def test_a_mean_goal_with_a_tail_estimates_the_pool_s_mean():
    """With a goal pool measured (``tuning.stages.measure``), a mean goal's statistic is the
    training batch's mean shifted to the pool's bulk plus the pool's largest values simulated
    themselves (``Problem.mean_shares``): at the point measured it is the pool's mean to
    rounding, and the evaluate program's Jacobian of it (bulk and tail rows added) matches
    central differences, float64."""
    from jax.flatten_util import ravel_pytree

    from tuning import stages

    goal = {"metric": "control_variation_per_s", "stat": "mean", "bound": [4000, 3000]}
    cfg = _job([goal], training={**TINY_JOB["training"], "goal_scenarios": 24})
    obj = Problem.of(cfg)
    z0 = obj.start()
    gb, _, record = stages.measure(obj, z0)
    assert 0 < len(gb.index) <= 2 * stages.MEAN_TAIL and gb.tail is not None
    p = obj.with_goal_batch(gb)
    estimate = p.goal_statistics(z0, p.training)
    np.testing.assert_allclose(estimate, record["goals"][0]["pool_mean"], rtol=1e-11)
    w_bulk, w_tail = p.mean_shares()
    assert w_tail == len(gb.index) / 24 and w_bulk + w_tail == 1.0
    x0, unravel = ravel_pytree(z0)
    _, evaluate, _ = lbfgs.programs(p, x0, unravel, 1)
    *_, c, J = (np.asarray(a) for a in evaluate(x0[None]))
    con = jax.jit(lambda x: p.goal_loss(unravel(x), p.training)[2])
    np.testing.assert_allclose(np.asarray(con(x0)), c[0], rtol=1e-12)
    h, rng = 1e-6, np.random.default_rng(2)
    for _ in range(2):
        v = rng.standard_normal(x0.size)
        v /= np.linalg.norm(v)
        fd = (np.asarray(con(x0 + h * v)) - np.asarray(con(x0 - h * v))) / (2 * h)
        np.testing.assert_allclose(J[0] @ v, fd, rtol=1e-5, atol=1e-8)
    # a later round's goal batch (its shifts moved) is a program of its own, not the cached
    # one of this round: its constraints move by the bulk's share of the shift
    moved = gb._replace(shift=tuple(v + 100.0 for v in gb.shift))
    p2 = obj.with_goal_batch(moved)
    assert p2.program_key() != p.program_key()
    _, evaluate2, _ = lbfgs.programs(p2, x0, unravel, 1)
    c2 = np.asarray(evaluate2(x0[None])[4])[0]
    np.testing.assert_allclose(c[0] - c2, w_bulk * 100.0 / np.asarray(goal["bound"]), rtol=1e-9)


def _start_value(cfg, metric: str, stat: str):
    """The paper's gains' statistic of ``metric`` on ``cfg``'s training batch (a goal below it
    binds at the start)."""
    probe = _job([{"metric": metric, "stat": stat, "bound": 1e9}])
    obj = Problem.of(probe)
    z0 = obj.start()
    _, _, c = jax.jit(obj.goal_loss)(z0, obj.sample(keys(cfg.seed)[0]))
    return (1 - np.asarray(c)) * 1e9


@pytest.mark.slow  # a whole tune per method (20-30 s each): in .ci/run's -m slow step
@pytest.mark.parametrize("method", ["lbfgs", "adam", "cmaes"])
def test_each_method_meets_a_goal_the_start_violates(method, tmp_path):
    """The paper's gains violate the goal (a mean RMS error 20% below theirs on each axis):
    each method brings them inside and returns gains that meet it on the training batch; the
    file records it. (On 0.2 s the peak and the variation of the control are those of the
    reference's feedforward, which no gain lowers much: the binding goal at the end is
    tested on the numpy problem above and measured on the full job in docs/requirements.md.)"""
    if method == "cmaes":
        pytest.importorskip("cma")
    start = _start_value(_job([]), "rms_error", "mean")
    bound = [float(f"{0.8 * v:.4g}") for v in start]
    cfg = _job([{"metric": "rms_error", "stat": "mean", "bound": bound}],
               optimizer={"method": method, "steps": 20}, cmaes={"popsize": 4})  # fmt: skip
    doc = tune.tune(cfg, out=tmp_path / "g.json")
    (g,) = doc["goals"]
    assert g["metric"] == "rms_error" and g["bound"] == bound
    assert g["met"] is True, (g, doc["history"].get("reason"))
    assert all(v <= b for v, b in zip(g["training"], bound, strict=True))
    assert len(g["heldout"]) == 2
    assert not str(doc["history"].get("reason")).startswith("goal_unmet")
    path = gainset.write(tmp_path / "g.json", doc)
    assert json.loads(path.read_text())["goals"] == doc["goals"]


@pytest.mark.slow  # a whole tune: in .ci/run's -m slow step
def test_an_unmeetable_goal_ends_with_its_name_and_the_miss(tmp_path):
    cfg = _job([{"metric": "rms_error", "stat": "mean", "bound": [1e-9, 1e-9]}],
               lbfgs={"iterations": 3})  # fmt: skip
    doc = tune.tune(cfg, out=tmp_path / "u.json")
    reason = doc["history"]["reason"]
    assert reason.startswith("goal_unmet: rms_error mean [phi] = "), reason
    assert "> bound 1e-09 (missed by" in reason and "[l]" in reason
    assert doc["goals"][0]["met"] is False
    assert doc["history"]["method_reason"] in lbfgs.REASONS
    assert "the tuner could not meet every goal: goal_unmet" in tune.report(doc)


# ----------------------------------------------------------------------------- evaluate


@pytest.mark.expensive
def test_evaluate_bounds_the_probability_of_violating_each_goal(tmp_path):
    """summary.json gives each gain set, per goal, the scenarios beyond its bound on any
    input (or diverged) and the Clopper-Pearson bound of that count; the counts agree with the
    per-scenario table (a bound below every peak, one above every peak, one between)."""
    import csv

    from tuning import evaluate
    from tuning.evaluate import statistics

    bounds = [[400.0, 300.0], [1e6, 1e6], [465.0, 1e6]]
    # one goal per stat (a metric and stat given twice is refused); the count is per scenario
    stats = [{"stat": "max"}, {"stat": "quantile", "alpha": 0.9}, {"stat": "mean"}]
    cfg = config.load(None, {
        "simulation": {"horizon": 0.2}, "evaluation": {"scenarios": 8, "chunk": 4, "seed": 3},
        "goals": [{"metric": "max_abs_control", "bound": b, **stat}
                  for b, stat in zip(bounds, stats, strict=True)],
    })  # fmt: skip
    sets = evaluate.load_gain_sets([], "dob", include_paper=True)
    doc = evaluate.evaluate(cfg, sets, tmp_path, engine=evaluate.make_engine(cfg), plots=False)
    summary = json.loads((tmp_path / "summary.json").read_text())
    found = summary["gain_sets"]["paper"]["goals"]
    assert found == doc["gain_sets"]["paper"]["goals"]
    with (tmp_path / "scenarios.csv").open() as f:
        rows = list(csv.DictReader(f))
    counts = []
    for g, b in zip(found, bounds, strict=True):
        beyond = sum(
            r["diverged"] in ("1", "True", "true")
            or float(r["max_abs_control_u1"] or "inf") > b[0]
            or float(r["max_abs_control_u2"] or "inf") > b[1]
            for r in rows
        )
        assert g["violated"] == beyond, (g, beyond)
        assert g["failure_bound"] == statistics.failure_bound(beyond, 8)
        assert g["metric"] == "max_abs_control" and g["bound"] == b
        counts.append(beyond)
    assert counts[:2] == [8, 0], counts
