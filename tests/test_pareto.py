"""The trade-off sweep (tuning.pareto): bad input refused without writing, the orchestration
(order, bounds from fractions, warm starts, one entry per bound) with the tune replaced by a
stand-in, and a real sweep on a tiny job whose tighter bounds must not raise the metric."""

import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest

from tuning import goals, pareto, tune

TINY = {
    "simulation": {"horizon": 0.2},
    "training": {"batch": 2, "heldout_batch": 2},
    "lbfgs": {"iterations": 5},
}


def strict_json(path):
    def refuse(name):
        raise AssertionError(f"non-strict JSON constant {name}")

    return json.loads(path.read_text(), parse_constant=refuse)


@pytest.fixture
def tiny_config(tmp_path):
    path = tmp_path / "tiny.json"
    path.write_text(json.dumps(TINY))
    return path


# ----------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "flags, words",
    [
        (["--metric", "peak_torque", "--fractions", "0.8"], ["'goals[0].metric'", "one of"]),
        (["--metric", "rms_error", "--stat", "median", "--fractions", "0.8"], ["'goals[0].stat'"]),
        (["--metric", "rms_error", "--fractions", ""], ["--fractions", "at least one"]),
        (["--metric", "rms_error", "--fractions", "0.8,"], ["at least one"]),
        (["--metric", "rms_error", "--fractions", "0.8,-0.5"], ["--fractions -0.5", "positive"]),
        (["--metric", "rms_error", "--bounds", "0"], ["--bounds 0", "positive"]),
        (["--metric", "rms_error", "--bounds", "1:2:3"], ["one per axis (2)", "3 values"]),
        (["--metric", "rms_error", "--fractions", "0.8,0.8"], ["repeats"]),
        (["--metric", "rms_error", "--fractions", "0.8,half"], ["'half' is not a number"]),
        (["--metric", "rms_error", "--fractions", "nan"], ["not finite"]),
        (["--metric", "rms_error", "--alpha", "0.5", "--fractions", "0.8"], ["only for stat"]),
        (["--metric", "saturated_fraction", "--fractions", "0.8"], ["needs 'actuator.limit'"]),
        (["--fractions", "0.8"], ["--metric is required"]),
        (["--metric", "rms_error"], ["--fractions or --bounds"]),
        (["--metric", "rms_error", "--fractions", "0.8", "--steps", "-1"], ["--steps"]),
    ],
)
def test_bad_input_is_one_line_exit_2_and_nothing_written(tmp_path, capsys, flags, words):
    out = tmp_path / "new" / "pareto.json"
    png = tmp_path / "new" / "pareto.png"
    assert pareto.main([*flags, "--out", str(out), "--figure", str(png)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.startswith(f"{pareto.PROG}: error: "), err
    for w in words:
        assert w in err, err
    assert not (tmp_path / "new").exists()


def test_argument_errors_are_one_line_too(tmp_path, capsys):
    out = tmp_path / "p.json"
    with pytest.raises(SystemExit) as e:
        pareto.main(["--metric", "rms_error", "--fractions", "0.8", "--bounds", "1", "--out",
                     str(out)])  # fmt: skip
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "not allowed with argument" in err
    assert not out.exists()


def test_an_unknown_config_key_and_a_folder_as_out(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"training": {"batches": 2}}))
    args = ["--metric", "rms_error", "--fractions", "0.8"]
    assert pareto.main([*args, "--config", str(bad), "--out", str(tmp_path / "p.json")]) == 2
    assert "unknown config key 'training.batches'" in capsys.readouterr().err
    assert pareto.main([*args, "--out", str(tmp_path)]) == 2
    assert "is a folder" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.json"]


def _one_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.startswith(f"{pareto.PROG}: error: "), err
    return err


RESULTS = Path(__file__).resolve().parents[1] / "results"


def _write(tmp_path, doc):
    path = tmp_path / "doc.json"
    path.write_text(json.dumps(doc))
    return path


def _results_file(tmp_path, **changes):
    doc = json.loads((RESULTS / "pareto_deployable.json").read_text())
    doc.update(changes)
    path = tmp_path / "results.json"
    path.write_text(json.dumps(doc))
    return path


def _broken_point(tmp_path, **point):
    doc = json.loads((RESULTS / "pareto_deployable.json").read_text())
    doc["points"][1].update(point)
    path = tmp_path / "broken.json"
    path.write_text(json.dumps(doc))
    return path


@pytest.mark.parametrize(
    "make, words",
    [
        (lambda t: _write(t, {}), ["is not a sweep result", "no 'goal'"]),
        (lambda t: RESULTS / "tuned_pick_and_place.json", ["is not a sweep result"]),
        (lambda t: _write(t, []), ["must hold a JSON object"]),
        (lambda t: _results_file(t, points=[]), ["'points' must be a non-empty list"]),
        (lambda t: _results_file(t, goal={"metric": "x"}), ["'goal.metric'"]),
        (lambda t: _broken_point(t, heldout=[1.0]), ["'points[1].heldout'", "of 2"]),
        (lambda t: _broken_point(t, heldout_rms_error="a"), ["'points[1].heldout_rms_error'"]),
        (lambda t: _broken_point(t, wall_s=None), ["'points[1].wall_s'"]),
        (lambda t: _broken_point(t, met="yes"), ["'points[1].met'"]),
        (lambda t: t / "missing.json", ["does not exist"]),
        (lambda t: Path("/dev/zero"), ["not a regular file"]),
    ],
)
def test_replot_of_a_file_that_is_not_a_sweep_result(tmp_path, capsys, make, words):
    png = tmp_path / "new" / "p.png"
    assert pareto.main(["--replot", str(make(tmp_path)), "--figure", str(png)]) == 2
    err = _one_line(capsys)
    for w in words:
        assert w in err, err
    assert not (tmp_path / "new").exists()


def test_replot_onto_its_own_results_file_is_refused(tmp_path, capsys):
    path = _results_file(tmp_path)
    before = path.read_bytes()
    assert pareto.main(["--replot", str(path), "--figure", str(path)]) == 2
    assert "must be a .png file" in _one_line(capsys)
    named = path.rename(tmp_path / "results.png")  # a results file under a figure's name
    assert pareto.main(["--replot", str(named), "--figure", str(named)]) == 2
    assert "must not be the --replot file" in _one_line(capsys)
    assert named.read_bytes() == before


@pytest.mark.parametrize(
    "figure, words",
    [
        ("/proc/dobjax-nowhere/p.png", ["--figure", "cannot write in '/proc'"]),
        ("/dev/null", ["--figure '/dev/null'", "not a regular file"]),
        ("SAME", ["--figure and --out must be different files"]),
        ("FOLDER.png", ["is a folder, not a file"]),
        ("UNDER_FILE", ["exists and is not a folder"]),
        ("p.json", ["--figure 'p.json' must be a .png file"]),
    ],
)
def test_a_figure_that_cannot_be_written_is_refused_before_any_tune(
    tmp_path, capsys, monkeypatch, figure, words
):
    if figure.startswith("/proc") and not Path("/proc/self").exists():
        pytest.skip("no /proc here")
    if figure == "/dev/null" and not Path("/dev/null").exists():
        pytest.skip("no /dev/null here")

    def no_tune(*a, **k):
        raise AssertionError("a tune started")

    monkeypatch.setattr(tune, "tune", no_tune)
    monkeypatch.setattr(tune, "run", no_tune)
    out = tmp_path / "new" / ("p.png" if figure == "SAME" else "p.json")
    (tmp_path / "a_file").write_text("")
    (tmp_path / "a_folder.png").mkdir()
    figure = {"SAME": str(out), "FOLDER.png": str(tmp_path / "a_folder.png"),
              "UNDER_FILE": str(tmp_path / "a_file" / "p.png")}.get(figure, figure)  # fmt: skip
    args = ["--metric", "rms_error", "--fractions", "0.8", "--out", str(out), "--figure", figure]
    assert pareto.main(args) == 2
    err = _one_line(capsys)
    for w in words:
        assert w in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file", "a_folder.png"]


# ----------------------------------------------------------------------------- orchestration


def fake_tune(calls):
    """A stand-in for tune.run: the metric falls with the start's 'scale', the goal is met
    at 0.99 of its bound, the variables remember the call."""

    def run(cfg, *, init_z=None, out, progress=None, **kw):
        n = len(calls)
        calls.append({"cfg": cfg, "init_z": init_z, "out": out})
        z = {"k": np.asarray([float(n)])}
        goal = [goals.as_json(g) for g in cfg.parsed["goals"]]
        entries = [
            {**g, "training": [0.99 * b for b in g["bound"]], "heldout": [1.02 * b for b in
             g["bound"]], "met": True} for g in goal
        ]  # fmt: skip
        doc = {
            "gains": {"k1": 1.0 + n},
            "variables": {"k": [float(n)]},
            "history": {"reason": "grad_tol", "iterations": 3, "final_cost": 1e-3 * (n + 1),
                        "rollouts": 10, "wall_s": 0.1},
            "heldout": {"tuned": {"rms_error": [1e-3 * (n + 1), 5e-4 * (n + 1)],
                                  "max_rms_error": [2e-3, 1e-3], "diverged": 0, "n": 2}},
        }  # fmt: skip
        if entries:
            doc["goals"] = entries
        return tune.Job(doc, None, z)

    return run


def test_the_sweep_runs_loosest_first_from_the_previous_point(tmp_path, tiny_config, monkeypatch):
    calls = []
    monkeypatch.setattr(tune, "run", fake_tune(calls))
    monkeypatch.setattr(pareto, "measure", lambda cfg, job: ([8000.0, 4000.0], [9000.0, math.nan]))
    out, png = tmp_path / "r" / "p.json", tmp_path / "r" / "p.png"
    args = ["--config", str(tiny_config), "--metric", "control_variation_per_s", "--fractions",
            "0.5,0.9,0.7:0.6", "--steps", "3", "--out", str(out), "--figure", str(png)]  # fmt: skip
    assert pareto.main(args) == 0
    doc = strict_json(out)
    assert doc["complete"] and doc["warm_start"] and doc["mode"] == "fractions"
    assert doc["overrides"] == {"lbfgs": {"iterations": 3}}
    pts = doc["points"]
    assert [p["label"] for p in pts] == ["unconstrained", "0.9", "0.7:0.6", "0.5"]
    assert pts[0]["heldout"] == [9000.0, None]  # a NaN is written as null
    assert pts[0]["met"] is None and pts[0]["bound"] is None
    np.testing.assert_allclose(pts[1]["bound"], [7200, 3600])
    np.testing.assert_allclose(pts[2]["bound"], [5600, 2400])
    np.testing.assert_allclose(pts[3]["bound"], [4000, 2000])
    # the unconstrained point runs the config as it is, without the swept goal
    assert calls[0]["init_z"] is None and calls[0]["cfg"].goals == ()
    assert calls[0]["cfg"].lbfgs.iterations == 3
    for i in (1, 2, 3):  # each constrained point from the previous one's variables
        assert calls[i]["init_z"]["k"][0] == i - 1
        assert not calls[i]["cfg"].training.continuation
        assert calls[i]["cfg"].parsed["goals"][-1].bound == tuple(pts[i]["bound"])
        assert pts[i]["start"] == f"point {i}'s gains"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the figure again from the file, without tuning
    png2 = tmp_path / "again.png"
    assert pareto.main(["--replot", str(out), "--figure", str(png2)]) == 0
    assert png2.exists()


def test_bounds_replace_a_config_goal_on_the_same_metric(tmp_path, monkeypatch):
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({**TINY, "goals": [
        {"metric": "control_variation_per_s", "stat": "mean", "bound": 1e9},
        {"metric": "max_abs_control", "stat": "max", "bound": 1e9}]}))  # fmt: skip
    calls = []
    monkeypatch.setattr(tune, "run", fake_tune(calls))
    monkeypatch.setattr(pareto, "measure", lambda cfg, job: ([1.0, 1.0], [1.0, 1.0]))
    out = tmp_path / "p.json"
    args = ["--config", str(cfg), "--metric", "control_variation_per_s", "--bounds", "5000:3000",
            "--no-warm-start", "--out", str(out)]  # fmt: skip
    assert pareto.main(args) == 0
    metrics = [[g.metric for g in c["cfg"].parsed["goals"]] for c in calls]
    assert metrics == [["max_abs_control"], ["max_abs_control", "control_variation_per_s"]]
    assert calls[1]["cfg"].parsed["goals"][-1].bound == (5000.0, 3000.0)
    assert calls[1]["init_z"] is None  # no warm start
    assert len(strict_json(out)["points"]) == 2


def test_cold_points_keep_or_drop_the_continuation(tmp_path, monkeypatch):
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({**TINY, "training": {**TINY["training"], "continuation": True}}))
    monkeypatch.setattr(pareto, "measure", lambda cfg, job: ([1.0, 1.0], [1.0, 1.0]))
    args = ["--config", str(cfg), "--metric", "rms_error", "--fractions", "0.5", "--out",
            str(tmp_path / "p.json"), "--no-warm-start"]  # fmt: skip
    for extra, constrained in (([], True), (["--no-continuation"], False)):
        calls = []
        monkeypatch.setattr(tune, "run", fake_tune(calls))
        assert pareto.main([*args, *extra]) == 0
        assert [c["cfg"].training.continuation for c in calls] == [True, constrained]
        assert [c["init_z"] for c in calls] == [None, None]


# ----------------------------------------------------------------------------- a real sweep


@pytest.mark.slow
def test_a_tiny_sweep_meets_tighter_bounds_with_a_lower_metric(tmp_path):
    # a mean goal is kept on the goal pool's mean (docs/requirements.md), which two training
    # plants estimate roughly: the tuner gets a small pool and the iterations to move there
    cfg = tmp_path / "tiny.json"
    over = {"lbfgs": {"iterations": 15}, "training": {**TINY["training"], "goal_scenarios": 32}}
    cfg.write_text(json.dumps({**TINY, **over}))
    out = tmp_path / "p.json"
    args = ["--config", str(cfg), "--metric", "control_variation_per_s", "--fractions",
            "0.9,0.7", "--out", str(out)]  # fmt: skip
    assert pareto.main(args) == 0
    pts = strict_json(out)["points"]
    assert [p["label"] for p in pts] == ["unconstrained", "0.9", "0.7"]
    met = [p for p in pts[1:] if p["met"]]
    assert met, [p["reason"] for p in pts]  # else the check below says nothing
    for p in met:
        assert all(t <= b for t, b in zip(p["training"], p["bound"], strict=True))
    training = [pts[0]["training"]] + [p["training"] for p in met]
    for looser, tighter in itertools.pairwise(training):
        assert all(b <= a for a, b in zip(looser, tighter, strict=True)), training
    for p in pts:
        assert p["heldout_diverged"] == 0 and all(e > 0 for e in p["heldout_rms_error"])
