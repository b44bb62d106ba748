"""The command line end to end: outputs, and one-line errors with exit code 2.

The commands run in-process through ``cli.main``; two smoke tests start a real ``dobjax``
process: ``--help`` through the installed entry point, and a one-line error with exit code 2.
"""

import contextlib
import io
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import cli_env, run_cli

from tuning import cli
from tuning.config import ConfigError
from tuning.errors import UsageError
from tuning.gainset import GainSetError

pytestmark = pytest.mark.expensive


@pytest.fixture(scope="module")
def reproduced(tmp_path_factory):
    """``dobjax reproduce`` in-process: its exit code, stdout and stderr, and its folder."""
    out = tmp_path_factory.mktemp("rep")
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        code = cli.main(["reproduce", "--out", str(out), "--horizon", "1.2", "--no-step-check"])
    proc = subprocess.CompletedProcess(["reproduce"], code, stdout.getvalue(), stderr.getvalue())
    return proc, out


def test_reproduce_writes_every_output(reproduced):
    proc, out = reproduced
    assert proc.returncode == 0, proc.stderr
    names = {p.name for p in out.iterdir()}
    assert {
        "metrics.json",
        "claims.md",
        "fig_tracking.png",
        "fig_errors.png",
        "fig_control.png",
        "fig_dob_correction.png",
    } <= names
    assert not [n for n in names if n.endswith(".tmp")]
    doc = json.loads((out / "metrics.json").read_text())
    for name in ("computed_torque", "adaptive", "sliding_mode", "dob", "dob_uncorrected"):
        m = doc["controllers"][name]
        assert isinstance(m["diverged"], bool)
        if not m["diverged"]:
            for key in (
                "rms_error",
                "rms_error_after_1s",
                "max_abs_error",
                "rms_control",
                "control_variation_per_s",
            ):
                assert len(m[key]) == 2
                assert all(v >= 0 for v in m[key])
    assert doc["derived"]["K_o"] == pytest.approx([47.97, 7.546], abs=0.01)
    assert doc["derived"]["P"][0] == pytest.approx([37.92, 0.21], abs=0.01)
    assert "| dob |" in proc.stdout
    assert "Holds:" in (out / "claims.md").read_text()


def test_out_is_a_file_gives_one_line_error(tmp_path):
    """A real ``dobjax`` process (the smoke test of the error path): one line, exit code 2."""
    f = tmp_path / "taken"
    f.write_text("x")
    proc = run_cli("reproduce", "--out", str(f))
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "not a folder" in lines[0]
    assert "Traceback" not in proc.stderr
    assert f.read_text() == "x"


def test_the_installed_entry_point_prints_its_help():
    """``dobjax --help`` through the console script that ``pip install`` wrote beside Python."""
    script = Path(sys.executable).with_name("dobjax")
    proc = subprocess.run(
        [str(script), "--help"], capture_output=True, text=True, env=cli_env(), timeout=300
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("usage: dobjax")
    for command in ("reproduce", "tune", "evaluate", "bench"):
        assert command in proc.stdout


def test_bad_horizon_is_rejected(tmp_path, capsys):
    out = tmp_path / "o"
    assert cli.main(["reproduce", "--out", str(out), "--horizon", "-1"]) == 2
    assert "--horizon must be positive" in capsys.readouterr().err


def test_a_horizon_of_no_whole_steps_is_a_one_line_error(tmp_path, capsys):
    out = tmp_path / "o"
    assert cli.main(["reproduce", "--out", str(out), "--horizon", "0.0015"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "whole number of steps" in err[0], err
    assert not out.exists()


@pytest.mark.parametrize(
    ("error", "code"),
    [(UsageError("bad argument"), 2), (ConfigError("bad key"), 2), (GainSetError("bad file"), 2)],
)
def test_a_user_error_is_one_line(monkeypatch, capsys, error, code):
    def fail(args):
        raise error

    monkeypatch.setattr(cli, "cmd_reproduce", fail)
    assert cli.main(["reproduce"]) == code
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"dobjax reproduce: error: {error}"]


@pytest.mark.parametrize("error", [ValueError("a bug"), KeyError("a bug"), TypeError("a bug")])
def test_a_bug_keeps_its_traceback(monkeypatch, error):
    """Only UserError (with DesignError and OSError) is reported in one line: a ValueError that
    no check raised on purpose is a bug, and propagates."""

    def fail(args):
        raise error

    monkeypatch.setattr(cli, "cmd_reproduce", fail)
    with pytest.raises(type(error)):
        cli.main(["reproduce"])


def test_reproduce_on_another_plant_runs_its_controllers_starts(tmp_path, capsys):
    """``--config`` with a plant other than the arm: every controller with a start there, with
    that start, on the config's scenario; metrics.json names the plant; a gain file of another
    plant is refused in one line with nothing written."""
    out = tmp_path / "two_link"
    root = Path(__file__).parents[1]
    argv = ["reproduce", "--config", str(root / "configs/two_link.json"), "--horizon", "0.2",
            "--no-step-check", "--out", str(out)]  # fmt: skip
    assert cli.main(argv) == 0
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["plant"] == "two_link"
    assert set(doc["controllers"]) == {"dob", "sliding_mode", "computed_torque"}
    for m in doc["controllers"].values():
        assert not m["diverged"] and all(np.isfinite(m["rms_error"])) and len(m["rms_error"]) == 2
    assert "| dob |" in capsys.readouterr().out
    bad = tmp_path / "bad"
    code = cli.main([*argv[:-1], str(bad), "--gains", str(root / "results/tuned_dob.json")])
    assert code == 2 and not bad.exists()
    assert "not 'two_link'" in capsys.readouterr().err
