"""``dobjax compare`` (:mod:`tuning.compare`): the summary of its runs, read back and checked.

The tunes are replaced by a stand-in for the subprocess that writes a committed gain file as
the run's output (the runs themselves take minutes each: docs/tuning.md), so these tests run
the command's own logic, in-process: the records it keeps, the summary it merges and writes,
its table, and the one line of a run that fails. The refusals of bad input before any tune are
in tests/test_hostile.py.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
from helpers import ROOT

from tuning import cli, compare

TUNED_DOB = ROOT / "results" / "tuned_dob.json"
RUN = ["compare", "run", "--controllers", "dob", "--seeds", "0", "--methods", "lbfgs", "adam"]


@pytest.fixture
def work(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    return tmp_path


def stand_in(calls: list, code: int = 0, stderr: str = ""):
    """A ``subprocess.run`` that records the argument list and, on success, writes the tuned
    DOB's gain file as the run's ``--out``."""

    def run(argv, **kwargs):
        calls.append(argv)
        if code == 0:
            out = Path(argv[argv.index("--out") + 1])
            out.write_text(TUNED_DOB.read_text())
        return subprocess.CompletedProcess(argv, code, "", stderr)

    return run


def test_a_run_keeps_one_record_per_tune_and_reports_it(work, capsys, monkeypatch):
    calls: list = []
    monkeypatch.setattr(subprocess, "run", stand_in(calls))
    assert cli.main([*RUN, "--out", "s.json"]) == 0
    assert [a[a.index("--method") + 1] for a in calls] == ["lbfgs", "adam"]
    assert all(a[3:5] == ["tune", "--controller"] for a in calls)
    runs = compare.check_summary(json.loads((work / "s.json").read_text()), "s.json")
    assert [r["label"] for r in runs] == ["dob-lbfgs-s0", "dob-adam-s0"]
    doc = json.loads(TUNED_DOB.read_text())
    h = doc["history"]
    for r in runs:
        assert r["final_cost"] == h["final_cost"] and r["rollouts"] == h["rollouts"]
        assert r["heldout_rms_error"] == doc["heldout"]["tuned"]["rms_error"]
        # the curve is the best cost so far, one point per step
        costs = [np.inf if s["cost"] is None else s["cost"] for s in h["per_step"]]
        assert r["curve"]["cost"] == pytest.approx(list(np.minimum.accumulate(costs)))
    # a second run finds the gain files and tunes nothing again; a third method is added
    calls.clear()
    capsys.readouterr()
    assert cli.main([*RUN, "cmaes", "--out", "s.json"]) == 0
    assert len(calls) == 1 and "cmaes" in calls[0]
    runs = compare.check_summary(json.loads((work / "s.json").read_text()), "s.json")
    assert sorted(r["method"] for r in runs) == ["adam", "cmaes", "lbfgs"]
    capsys.readouterr()
    assert cli.main(["compare", "report", "s.json", "--figure", "m.png"]) == 0
    table = capsys.readouterr().out
    row = next(line for line in table.splitlines() if line.startswith("| dob | lbfgs | 1 |"))
    assert f"| {h['final_cost']:.3g} |" in row
    assert (work / "m.png").read_bytes().startswith(b"\x89PNG")


def test_a_failed_tune_is_one_line_naming_the_run(work, capsys, monkeypatch):
    calls: list = []
    stderr = "  tune dob (lbfgs) ...\ndobjax tune: error: config key 'seed' is wrong\n"
    monkeypatch.setattr(subprocess, "run", stand_in(calls, code=2, stderr=stderr))
    assert cli.main([*RUN, "--out", "s.json", "--work", "w/runs"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == (
        "dobjax compare: error: run dob-lbfgs-s0 failed (dobjax tune exit status 2): "
        "dobjax tune: error: config key 'seed' is wrong"
    )
    assert len(calls) == 1  # the first failure ends the batch
    assert not (work / "s.json").exists() and not (work / "w").exists()  # nothing left

    monkeypatch.setattr(subprocess, "run", stand_in(calls, code=1, stderr="Traceback\nBoom\n"))
    assert cli.main([*RUN, "--out", "s.json"]) == 1  # not the user's doing: exit 1
    assert capsys.readouterr().err.strip().splitlines()[-1].endswith("exit status 1): Boom")


def test_a_gain_file_in_the_work_folder_that_no_run_wrote(work, capsys, monkeypatch):
    """An interrupted batch's files are re-used; one that is not a run's is refused before
    any tune, naming it."""
    monkeypatch.setattr(subprocess, "run", stand_in([]))
    (work / "out" / "compare").mkdir(parents=True)
    (work / "out" / "compare" / "dob-adam-s0.json").write_text('{"history": {}}')
    (work / "out" / "compare" / "dob-adam-s0.run.json").write_text('{"command_s": 1.0}')
    assert cli.main([*RUN, "--out", "s.json"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "run dob-adam-s0: 'out/compare/dob-adam-s0.json' or" in err[0]
    assert "is not what dobjax tune wrote (no 'per_step')" in err[0]
    assert not (work / "s.json").exists()
    assert not (work / "out" / "compare" / "dob-lbfgs-s0.json").exists()  # no tune ran


def test_the_committed_summary_reads_back_and_tables():
    doc = json.loads((ROOT / "results" / "compare.json").read_text())
    runs = compare.check_summary(doc, "results/compare.json")
    table = compare.table(runs)
    plain = [r for r in runs if r["controller"] == "dob" and r["method"] == "lbfgs"]
    plain = [r for r in plain if not r["args"]]
    row = next(line for line in table.splitlines() if line.startswith("| dob | lbfgs |"))
    cost = float(np.median([r["final_cost"] for r in plain]))
    assert row.startswith(f"| dob | lbfgs | {len(plain)} | {cost:.3g} |")


def test_time_to_reach_skips_the_steps_before_a_valid_cost():
    record = {"curve": {"wall_s": [1.0, 2.0, 3.0], "cost": [None, 0.5, 0.1]}}
    assert compare.time_to_reach(record, 0.5) == 2.0
    assert compare.time_to_reach(record, 0.01) is None
