"""tuning.stages: a job is a plan of stages; stages compose and a killed job resumes bit for bit.

The plans of the configs (fast), and a job of every stage kind at once, a continuation followed
by a robust round, killed in each of its stages (a progress callback that raises, as an
interrupt would, after the checkpoint of the step before) and resumed: the same gain file as
the uninterrupted job.
"""

from __future__ import annotations

import pytest

from tuning import config, stages, tune

#: The job of issue 33's done-when: a continuation, then one robust round of two worst cases.
COMPOSED = {
    "simulation": {"horizon": 0.5, "control_period": 0.002},
    "training": {"batch": 4, "heldout_batch": 4, "continuation": True, "worst_case_rounds": 1,
                 "worst_cases": 2},
    "lbfgs": {"iterations": 3},
    "optimizer": {"checkpoint_every": 1},
}  # fmt: skip


def kinds(cfg) -> list[str]:
    return [type(s).__name__ for s in stages.plan(cfg)]


def test_the_plans_of_the_configs():
    assert kinds(config.load()) == ["Tune"]
    assert kinds(config.load(None, {"training": {"continuation": True}})) == ["Ideal", "Tune"]
    rounds = {"training": {"worst_case_rounds": 2}}
    assert kinds(config.load(None, rounds)) == ["Tune", "RobustRound"] * 2 + ["Tune"]
    assert kinds(config.load(None, COMPOSED)) == ["Ideal", "Tune", "RobustRound", "Tune"]
    cfg = config.load(None, COMPOSED)
    # progress: three tunes of 3 iterations (a round itself reports none)
    assert stages.total_steps(cfg, stages.plan(cfg)) == 9


class KilledError(Exception):
    pass


def _without_times(doc):
    """The document without what the clock writes."""
    if isinstance(doc, dict):
        clock = ("wall_s", "compile_s")
        return {k: _without_times(v) for k, v in doc.items() if not k.endswith(clock)}
    if isinstance(doc, list):
        return [_without_times(v) for v in doc]
    return doc


@pytest.mark.slow
@pytest.mark.expensive
def test_continuation_then_a_robust_round_resumes_bit_for_bit_from_every_stage(tmp_path):
    cfg = config.load(None, COMPOSED)
    whole = tune.tune(cfg, out=tmp_path / "whole.json")
    rows = whole["history"]["robust_rounds"]
    assert [r["training_batch"] for r in rows] == [4, 6]  # the batch, then two worst cases
    assert whole["history"]["continuation"]["file"] == "whole.ideal.json"
    assert whole["config"]["training"]["continuation"] is True
    # killed after steps 2 (the ideal stage), 5 (round 0's tune) and 8 (the last tune)
    for kill in (2, 5, 8):
        out = tmp_path / f"k{kill}.json"

        def progress(done, total, text, kill=kill):
            if done >= kill:
                raise KilledError

        with pytest.raises(KilledError):
            tune.tune(cfg, out=out, progress=progress)
        resumed = tune.tune(cfg, out=out, resume=True)
        assert _without_times(resumed) == _without_times(whole) | {
            "history": {**_without_times(whole["history"]),
                        "continuation": {**_without_times(whole["history"]["continuation"]),
                                         "file": f"k{kill}.ideal.json"}},
        }  # fmt: skip


# ----------------------------------------------------------------------------- the held-out report

#: A small job for the held-out report: 50 steps, four held-out scenarios.
REPORT = {"simulation": {"horizon": 0.05}, "training": {"batch": 2, "heldout_batch": 4}}


def _record():
    return {"summary": {}, "history": [], "wall_s": 0.0, "reason": "max_iterations"}


def _report_threads():
    import threading

    return [t for t in threading.enumerate() if t.name == "dobjax-report"]


def test_a_prepared_report_is_the_report_made_at_the_end():
    """``Problem.prepare_report`` draws the held-out batch, compiles the report's programs and
    reports the start in a thread while a job tunes: the document's held-out report is the
    one made at the end, bit for bit."""
    import jax

    from tuning.problem import Problem

    problem = Problem.of(config.load(None, REPORT))
    z0 = problem.start()
    z = jax.tree.map(lambda a: a * 1.01, z0)  # any other gains
    plain = problem.document(_record(), z0, z)
    with problem.prepare_report(z0) as prepared:
        made = problem.document(_record(), z0, z, prepared=prepared)
    assert made["heldout"] == plain["heldout"]
    assert made["heldout"]["start"] != made["heldout"]["tuned"]
    assert not _report_threads()


def test_a_prepared_report_of_another_start_or_config_is_not_used():
    import jax

    from tuning.problem import Problem

    problem = Problem.of(config.load(None, REPORT))
    other = Problem.of(config.load(None, {**REPORT, "seed": 3}))
    z0 = problem.start()
    with problem.prepare_report(z0) as prepared:
        assert prepared.serves(problem, z0)
        assert not prepared.serves(problem, jax.tree.map(lambda a: a * 1.01, z0))
        assert not prepared.serves(other, z0)
        doc = other.document(_record(), z0, z0, prepared=prepared)
    assert doc["heldout"] == other.document(_record(), z0, z0)["heldout"]


def test_a_closed_report_stops_and_says_so():
    """Closing asks the thread to stop after the piece it is in and waits for it (a failed or
    interrupted job leaves no compile running); its result then says it was closed."""
    from tuning.problem import Problem

    problem = Problem.of(config.load(None, {**REPORT, "seed": 5}))
    prepared = problem.prepare_report(problem.start())
    prepared.close()
    assert not _report_threads()
    try:
        _, start = prepared.result()  # it may have finished before the close
    except RuntimeError as e:
        assert "closed before it was done" in str(e)
    else:
        assert start["n"] == 4
