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
    """dobjax reproduce --gains runs the file's task: a reference through l = 0 is refused
    naming the axis and the time, before anything runs (it was accepted and diverged)."""
    gains = gain_file(work, THROUGH_ZERO)
    refused(capsys, work, commands(gains)[0], r"^dobjax reproduce: error: the task of gain file "
            r"'gains.json': config key 'task.reference' leaves the valid region of plant 'arm' "
            r"at t = 0\.[0-9]+ s: axis 'l' \(q = ")  # fmt: skip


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
