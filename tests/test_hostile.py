"""Hostile input on the task surfaces (issue 35): a task's times, its reference's valid region,
sample files and input files that are not files, in a config and in a recorded gain file.

Each case runs the command in-process (``tuning.cli.main``) in a fresh folder and checks the
contract of docs/validation.md: exit code 2, one line on stderr naming the problem, no
traceback, and nothing written. Every refusal comes before any scenario is simulated, so the
cases take a second or less each.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import pytest
from helpers import ROOT

from tuning import cli, limits

TUNED_DOB = ROOT / "results" / "tuned_dob.json"


@pytest.fixture
def work(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(limits, "memory_limit", lambda: 8 * 2**30)  # any machine: 8 GiB
    return tmp_path


def tree(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*")}


def refused(capsys, work, argv, *fragments) -> str:
    """Runs ``dobjax argv``: exit 2, one line on stderr with every fragment, nothing new."""
    before = tree(work)
    capsys.readouterr()
    code = cli.main(argv)
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1, (code, err[-3000:])
    assert "Traceback" not in err
    for f in fragments:
        assert re.search(f, lines[0]), (f, lines[0])
    assert tree(work) == before, tree(work) ^ before
    return lines[0]


def gain_file(work, task, name="gains.json") -> str:
    """The tuned arm DOB's gain file with ``task`` written into its recorded config as it is
    (unchecked: a hand-edited or corrupted file)."""
    doc = json.loads(TUNED_DOB.read_text())
    doc["config"]["task"] = task
    (work / name).write_text(json.dumps(doc))
    return name


def commands(gains: str) -> list[list[str]]:
    """Every command that reads a gain file."""
    return [
        ["reproduce", "--gains", gains, "--out", "out/reproduce"],
        ["evaluate", "--gains", gains, "--out", "out/evaluate"],
        ["tune", "--init", gains, "--out", "out/tuned.json"],
    ]


# ----------------------------------------------------------------------------- times

UNORDERED = [
    ({"disturbance": {"kind": "steps", "times": [0.4, 0.2], "values": [[1, 1], [2, 2]]}},
     r"'task.disturbance.times' must increase, but task.disturbance.times\[1\] = 0.2 follows 0.4"),
    ({"disturbance": [{"kind": "ramps", "start": [0.3, 0.1], "end": [0.5, 0.2],
                       "values": [[1, 1], [2, 2]]}]},
     r"'task.disturbance\[0\].start' must increase, but task.disturbance\[0\].start\[1\] = 0.1"),
    ({"reference": {"kind": "waypoints", "times": [0.0, 1.0, 1.0],
                    "positions": [[3, 1], [3, 1], [3, 1]]}},
     r"'task.reference.times' must increase, but task.reference.times\[2\] = 1 follows 1"),
]  # fmt: skip


@pytest.mark.parametrize("task, message", UNORDERED, ids=["steps", "ramps", "waypoints"])
def test_unordered_task_times_in_a_config(work, capsys, task, message):
    (work / "c.json").write_text(json.dumps({"task": task}))
    for argv in (["config", "--config", "c.json"], ["tune", "--config", "c.json"]):
        refused(capsys, work, argv, "config key " + message)


@pytest.mark.parametrize("task, message", UNORDERED, ids=["steps", "ramps", "waypoints"])
def test_unordered_task_times_in_a_recorded_gain_file(work, capsys, task, message):
    gains = gain_file(work, task)
    for argv in commands(gains):
        refused(capsys, work, argv, r"gain file 'gains.json': its recorded config key " + message)


def test_unordered_sample_times_in_a_recorded_task(work, capsys):
    """The recorded task's sample file is read where the task runs: dobjax reproduce."""
    (work / "q.csv").write_text("t,phi,l\n0,3,1\n0.5,3,1\n0.25,3,1\n1,3,1\n")
    gains = gain_file(work, {"reference": {"kind": "samples", "file": "q.csv"}})
    refused(capsys, work, commands(gains)[0], r"gain file 'gains.json': its recorded config: "
            r"sample file 'q.csv' \(config key 'task.reference.file'\): times must increase, but "
            r"line 4 \(t = 0.25\) follows t = 0.5")  # fmt: skip


# ----------------------------------------------------------------------------- the valid region

THROUGH_ZERO = {"reference": {"kind": "waypoints", "times": [0.0, 1.0, 2.0],
                              "positions": [[3.0, 1.0], [3.0, -0.5], [3.0, 1.0]]}}  # fmt: skip


def test_a_recorded_task_through_the_arms_zero_length(work, capsys):
    """A gain file whose task's reference runs through l = 0 is refused by dobjax reproduce,
    which runs the file's task, naming the axis and the time, before anything runs (it was
    accepted and diverged): its recorded config does not load."""
    gains = gain_file(work, THROUGH_ZERO)
    for argv in commands(gains)[:1]:  # evaluate and tune --init run their own config's task
        refused(capsys, work, argv, r"gain file 'gains.json': its recorded config: config key "
                r"'task.reference' leaves the valid region of plant 'arm' at t = 0\.[0-9]+ s: "
                r"axis 'l' \(q = ")  # fmt: skip


# ----------------------------------------------------------------------------- input files


def _kinds(work) -> dict[str, str]:
    """Paths that are not readable text files, by what they are."""
    out = {"a folder": str(work / "folder")}
    (work / "folder").mkdir()
    (work / "binary.csv").write_bytes(b"0,0,0\n\x00\x01\x02")
    out["binary"] = "binary.csv"
    (work / "latin.csv").write_bytes(b"t,\xe9\n")
    out["not UTF-8"] = "latin.csv"
    with open(work / "huge.csv", "wb") as f:
        f.truncate(2**40)  # sparse
    out["huge"] = "huge.csv"
    if Path("/dev/zero").exists():
        out["/dev/zero"] = "/dev/zero"
    if hasattr(os, "mkfifo"):
        os.mkfifo(work / "fifo.csv")
        out["a FIFO"] = "fifo.csv"
    return out


WHY = {
    "a folder": "is a folder, not a file",
    "binary": "is binary, not text",
    "not UTF-8": "is not UTF-8 text",
    "huge": "larger than the",
    "/dev/zero": "not a regular file",
    "a FIFO": "not a regular file",
}


def test_sample_files_that_are_not_text_files(work, capsys):
    for what, path in _kinds(work).items():
        task = {"disturbance": {"kind": "samples", "file": path}}
        (work / "c.json").write_text(json.dumps({"task": task}))
        where = r"config key 'task.disturbance.file': sample file '"
        refused(capsys, work, ["tune", "--config", "c.json"], where, re.escape(WHY[what]))


def test_config_and_gain_files_that_are_not_text_files(work, capsys):
    for what, path in _kinds(work).items():
        refused(capsys, work, ["tune", "--config", path], "config file '", re.escape(WHY[what]))
        refused(capsys, work, ["evaluate", "--gains", path], "gain file '", re.escape(WHY[what]))


# ----------------------------------------------------------------------------- output paths


def test_reproduce_refuses_an_unwritable_out_before_simulating(work, capsys, monkeypatch):
    from tuning import reproduce

    def no_run(*a, **k):
        raise AssertionError("a simulation started")

    monkeypatch.setattr(reproduce, "reproduce", no_run)
    if Path("/proc/self").exists():
        refused(capsys, work, ["reproduce", "--out", "/proc/dobjax-out"], r"^dobjax reproduce: "
                r"error: --out '/proc/dobjax-out': cannot write in '/proc'")  # fmt: skip
    (work / "file").write_text("")
    refused(capsys, work, ["reproduce", "--out", "file/sub"], "exists and is not a folder")
    refused(capsys, work, ["reproduce", "--out", "file"], "'file' exists and is not a folder")


def test_the_atomic_writer_never_replaces_a_device_or_fifo(work):
    from tuning import io
    from tuning.errors import UserError

    if hasattr(os, "mkfifo"):
        os.mkfifo(work / "fifo")
        with pytest.raises(UserError, match="'fifo' exists and is not a regular file"):
            io.write_text_atomic(Path("fifo"), "x")
        assert (work / "fifo").is_fifo()
    (work / "folder").mkdir()
    with pytest.raises(UserError, match="exists and is a folder"):
        io.write_text_atomic(Path("folder"), "x")
    assert {p.name for p in work.iterdir()} <= {"fifo", "folder"}  # no temporary file left


# ----------------------------------------------------------------------------- --out before work


def _no_work(monkeypatch, *targets):
    """Makes each ``(module, name)`` raise: a refusal must come before it runs."""

    def started(*a, **k):
        raise AssertionError("the work started before the inputs were checked")

    for module, name in targets:
        monkeypatch.setattr(module, name, started)


PROC = Path("/proc/self").exists()  # /proc takes no new file, even as root


@pytest.mark.skipif(not PROC, reason="needs /proc")
def test_tune_refuses_an_unwritable_out_before_tuning(work, capsys, monkeypatch):
    """It failed at the first checkpoint, after the compile and the first iterations."""
    from tuning import tune

    _no_work(monkeypatch, (tune, "tune"))
    refused(capsys, work, ["tune", "--out", "/proc/t.json"],
            r"^dobjax tune: error: --out '/proc/t.json': cannot write in '/proc'")  # fmt: skip
    refused(capsys, work, ["tune", "--out", "/dev/null"], "'/dev/null' exists and is not a regular")


@pytest.mark.skipif(not PROC, reason="needs /proc")
def test_bench_refuses_an_unwritable_out_before_measuring(work, capsys, monkeypatch):
    pytest.importorskip("scipy")  # else the missing baseline is the first refusal
    from tuning.bench import harness

    _no_work(monkeypatch, (harness, "run_bench"))
    refused(capsys, work, ["bench", "--quick", "--out", "/proc/b.json"],
            r"^dobjax bench: error: --out '/proc/b.json': cannot write in '/proc'")  # fmt: skip
    refused(capsys, work, ["bench", "--quick", "--out", "/dev/null"], "is not a regular file")


# ----------------------------------------------------------------------------- dobjax compare


def test_compare_report_of_a_file_that_is_no_summary(work, capsys):
    """``report missing.json`` ended in FileNotFoundError, ``report`` of ``{}`` in KeyError."""
    (work / "empty.json").write_text("{}")
    (work / "gains.json").write_text(TUNED_DOB.read_text())
    (work / "broken.json").write_text(json.dumps({"runs": [{"label": "x", "controller": 3}]}))
    for argv, message in [
        (["missing.json"], r"^dobjax compare: error: summary 'missing.json' does not exist$"),
        (["empty.json"], r"'empty.json' is not a summary of dobjax compare run: it has no 'runs'"),
        (["gains.json"], "'gains.json' is not a summary of dobjax compare run: it has no 'runs'"),
        (["broken.json"], r"'runs\[0\].controller' must be a string"),
        (["/dev/zero"], "summary '/dev/zero' is not a regular file"),
        (["empty.json", "--figure", "f.json"], "--figure 'f.json' must be a .png file"),
    ]:
        refused(capsys, work, ["compare", "report", *argv], message)


def test_compare_run_checks_every_input_before_the_first_tune(work, capsys, monkeypatch):
    """``--out`` was written only after every tune, ``--work`` made first, and ``--extra``
    checked by the first tune's failure (a multi-line message)."""
    import subprocess

    _no_work(monkeypatch, (subprocess, "run"))
    (work / "empty.json").write_text("{}")
    (work / "file").write_text("")
    run = ["compare", "run", "--controllers", "dob", "--methods", "lbfgs", "--seeds", "0"]
    cases = [
        (["--out", "/dev/null"], r"^dobjax compare: error: --out '/dev/null' exists and is not"),
        (["--out", "empty.json"], "'empty.json' is not a summary of dobjax compare run"),
        (["--work", "file"], "--work 'file' exists and is not a folder"),
        (["--seeds", "-1"], "--seeds must be in 0 <= seed"),
        (["--tag", "../up"], "--tag must be letters, digits"),
        (["--extra", "--bogus"], r"--extra is not what dobjax tune takes: unrecognized "
         r"arguments: --bogus$"),
        (["--extra", "--steps", "ten"], "--extra is not what dobjax tune takes: argument --steps"),
        (["--extra", "--out", "x.json"], "--extra must not set --out: dobjax compare sets it"),
        (["--extra", "--seed", "3"], "--extra must not set --seed"),
        (["--extra", "--config", "missing.json"], r"--extra, run of dob with lbfgs: config file "
         r"'missing.json' does not exist"),
        (["--extra", "--init", "empty.json"], "gain file 'empty.json' is not a dobjax gain set"),
    ]  # fmt: skip
    if PROC:
        cases.append((["--out", "/proc/c.json"], "cannot write in '/proc'"))
    for extra, message in cases:
        refused(capsys, work, run + extra, message)
    assert not (work / "out").exists()  # the default --work, never made


# ----------------------------------------------------------------------------- dobjax deploy


@pytest.fixture
def no_study(monkeypatch):
    from tuning import deploy, tune

    _no_work(monkeypatch, (deploy, "table_study"), (deploy, "sweep_study"), (tune, "tune"))


def test_deploy_refuses_bad_numbers_and_files_before_any_study(work, capsys, no_study):
    """``--scenarios 0`` ended in a ConfigError traceback, ``--init missing.json`` in one after
    the table study, ``--skip-table`` of a missing or empty ``--out`` in KeyError: 'table', and
    ``--out /dev/zero`` read forever."""
    (work / "empty.json").write_text("{}")
    (work / "sub" / "deployment.png").mkdir(parents=True)
    cases = [
        (["--scenarios", "0"], r"^dobjax deploy: error: --scenarios must be at least 1, got 0$"),
        (["--periods", "-1"], "--periods must be finite and at least 0 ms, got -1"),
        (["--periods", "0.5"], r"--periods 0.5: config key 'simulation.control_period'"),
        (["--iterations", "-1"], "--iterations must be at least 0"),
        (["--init", "missing.json"], r"gain file 'missing.json' does not exist$"),
        (["--init", "empty.json"], "gain file 'empty.json' is not a dobjax gain set"),
        (["--skip-table", "--out", "missing.json"], r"--skip-table re-uses the table of --out, "
         r"but 'missing.json' does not exist$"),
        (["--skip-table", "--out", "empty.json"], "but 'empty.json' holds none$"),
        (["--out", "/dev/zero"], r"--out '/dev/zero' exists and is not a regular file$"),
        (["--out", "sub/r.json"], r"the figure beside --out 'sub/deployment.png' is a folder"),
        (["--out", "deployment.png"], "--out must not be named deployment.png"),
        # outside the repository: the first file the studies read
        (["--out", "r.json"], "config file 'configs/deployable.json' does not exist"),
    ]  # fmt: skip
    if PROC:
        cases.append((["--out", "/proc/d.json"], "--out '/proc/d.json': cannot write in '/proc'"))
    for argv, message in cases:
        refused(capsys, work, ["deploy", *argv], message)


def test_deploy_skip_table_checks_the_results_it_reuses(work, capsys, no_study):
    good = json.loads((ROOT / "docs" / "deployment_results.json").read_text())
    broken = [
        ({"sweep": {}}, "it has no 'table' \\(drop --skip-table to compute it\\)"),
        ({**good, "table": []}, "'table' must be a non-empty object of loops"),
        ({**good, "table": {"ideal": good["table"]["ideal"], "other": {}}},
         r"'table.other' must have the gain sets \['paper', 'tuned_dob', 'tuned_dob_deployable'\]"),
        ({**good, "table": {"ideal": {"paper": {"n": 1}}}},
         "'table.ideal.paper' has no 'diverged'"),
        ({**good, "sweep": {"1": {**good["sweep"]["1"], "period_ms": "1"}}},
         "'sweep.1.period_ms' must be a number, at least 0"),
        ({**good, "sweep": {"1": {**good["sweep"]["1"], "retuned": {
            **good["sweep"]["1"]["retuned"], "rms_error_p50": [1.0]}}}},
         r"'sweep.1.retuned.rms_error_p50' must be null or a list of 2 numbers"),
    ]  # fmt: skip
    for doc, message in broken:
        (work / "r.json").write_text(json.dumps(doc))
        refused(capsys, work, ["deploy", "--skip-table", "--periods", "--out", "r.json"],
                r"--out 'r.json' is not a results file of dobjax deploy: " + message)  # fmt: skip
