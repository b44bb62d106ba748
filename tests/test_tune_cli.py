"""``dobjax tune`` end to end: the gain-set file, reproduce/--init accepting it, bit-for-bit
resume, and one-line errors with exit code 2.

The commands run in-process through ``cli.main`` (same exit code, stdout and stderr as the
command; the compiled programs are shared between the runs), except one subprocess smoke test
of a refused config (the exit code and the one stderr line of a real process). The resume test
drives ``tuning.tune.tune`` with ``stop_after``.
"""

import contextlib
import io
import json
import subprocess
import sys

import jax
import numpy as np
import pytest
from helpers import run_cli

from dobjax import paper
from tuning import cli, config, gainset, tune
from tuning import parameterisation as pz
from tuning.methods import lbfgs

pytestmark = pytest.mark.expensive

CONFIG = {
    "simulation": {"horizon": 0.3},
    "training": {"batch": 2, "heldout_batch": 3},
    "optimizer": {"steps": 4, "checkpoint_every": 2},
    "lbfgs": {"iterations": 4},
}
try:
    import cma  # noqa: F401

    HAVE_CMA = True
except ImportError:
    HAVE_CMA = False


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    d = tmp_path_factory.mktemp("tune")
    cfg = d / "config.json"
    cfg.write_text(json.dumps(CONFIG))
    return d, cfg


def run_main(*args) -> subprocess.CompletedProcess:
    """``dobjax ARGS`` in-process: ``cli.main``'s exit code and what it wrote."""
    argv = [str(a) for a in args]
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main(argv)
    return subprocess.CompletedProcess(argv, code, out.getvalue(), err.getvalue())


def assert_one_line_error(proc, *words):
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-3000:])
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("dobjax "), lines[0]
    for w in words:
        assert w in lines[0], (w, lines[0])
    return lines[0]


def write_gain_file(path, controller, z):
    """A minimal gain-set file (what ``--init`` reads: controller and variables)."""
    gainset.write(path, {"controller": controller, "variables": gainset.variables_to_json(z)})
    return path


# ----------------------------------------------------------------------------- the runs

#: Bad configs: the file's text and words its error line must hold.
BAD_CONFIGS = {
    "unknown key": ('{"optimizer": {"lr": 0.1}}', ["optimizer.lr"]),
    "wrong type": ('{"simulation": {"horizon": "0.3"}}', ["simulation.horizon", "number"]),
    "NaN": ('{"objective": {"divergence_penalty": NaN}}', ["objective.divergence_penalty"]),
    "negative mass": (
        '{"distribution": {"params": {"M": [-1.0, 2.0]}}}',
        ["distribution.params.M", "positive"],
    ),
    "empty range": (
        '{"distribution": {"params": {"M": [2.0, 1.0]}}}',
        ["distribution.params.M", "empty"],
    ),
    "step too coarse for the pole bound": (
        '{"simulation": {"dt": 0.002}}',
        ["simulation.dt", "constraints.max_pole", "dt <= 0.001"],
    ),
}


def _paper(name):
    param = pz.for_controller(name)
    z = param.from_gains(pz.paper_gains(name))
    return param, jax.tree.map(np.asarray, z)


@pytest.fixture(scope="module")
def gain_files(work):
    """Hand-made gain files: valid ones for two controllers, infeasible and malformed ones."""
    d, _ = work
    e = d / "files"
    e.mkdir()
    _, z_dob = _paper("dob")
    _, z_smc = _paper("sliding_mode")
    files = {
        "dob": write_gain_file(e / "dob.gains.json", "dob", z_dob),
        "smc": write_gain_file(e / "smc.gains.json", "sliding_mode", z_smc),
    }
    # Q = 100 I with poles (-6, -8): Eq. (5) has no real stable solution (q >= 28.6).
    h = 0.5 * np.log(100.0)
    q100 = z_dob._replace(chol_Q=np.array([[h, 0.0, h], [h, 0.0, h]]))
    files["q100"] = write_gain_file(e / "q100.gains.json", "dob", q100)
    files["missing"] = e / "nope.json"
    files["broken"] = e / "broken.gains.json"
    files["broken"].write_text('{"format": "dobjax-gainset/1", "controller": ')
    files["other"] = e / "other.json"
    files["other"].write_text(json.dumps({"controller": "dob"}))
    doc = json.loads(files["dob"].read_text())
    doc["variables"]["log_k"] = doc["variables"]["log_k"][:3]
    files["shape"] = e / "shape.gains.json"
    files["shape"].write_text(json.dumps(doc))
    doc = json.loads(files["dob"].read_text())
    doc["variables"]["log_k"][0] = float("nan")
    files["nan"] = e / "nan.gains.json"
    files["nan"].write_text(json.dumps(doc))  # json writes NaN
    return files


@pytest.fixture(scope="module")
def tuned(work):
    """The tuning run (L-BFGS, four iterations): its output and its file ``tuned.json``."""
    d, cfg = work
    proc = run_main("tune", "--config", cfg, "--out", d / "tuned.json")
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc, d / "tuned.json"


@pytest.fixture(scope="module")
def method_runs(work):
    """``--method adam`` on the config, and ``--method cmaes`` on a smaller budget (or its error
    without the ``cma`` package): ``{method: (CompletedProcess, output path)}``."""
    d, cfg = work
    runs = {"adam": run_main("tune", "--config", cfg, "--method", "adam", "--out",
                             d / "adam.json")}  # fmt: skip
    c = d / "cmaes.cfg.json"
    c.write_text(json.dumps({**CONFIG, "optimizer": {"steps": 2}, "cmaes": {"popsize": 3}}))
    runs["cmaes"] = run_main("tune", "--config", c, "--method", "cmaes", "--out",
                             d / "cmaes.json")  # fmt: skip
    return {k: (p, d / f"{k}.json") for k, p in runs.items()}


# ----------------------------------------------------------------------------- the gain-set file


def test_tune_writes_a_gain_set(work, tuned):
    d, cfg = work
    proc, path = tuned
    assert f"wrote {path}" in proc.stdout
    doc = json.loads(path.read_text())
    for key in ("controller", "gains", "derived", "variables", "config", "seed", "versions",
                "history", "heldout"):  # fmt: skip
        assert key in doc, key
    assert doc["format"] == gainset.FORMAT
    assert doc["controller"] == "dob"
    assert doc["seed"] == 0
    assert doc["config"] == config.load(cfg).to_dict()
    assert {"python", "jax", "numpy", "optax"} <= set(doc["versions"])
    assert np.asarray(doc["derived"]["P"]).shape == (2, 2, 2)
    assert np.asarray(doc["derived"]["K_o"]).shape == (2, 2)
    assert set(doc["variables"]) == {"log_k", "log_observer", "chol_Q"}
    k = np.exp(doc["variables"]["log_k"])
    np.testing.assert_allclose([doc["gains"][f"k{i + 1}"] for i in range(4)], k, rtol=1e-12)
    rows = doc["history"]["per_step"]
    assert doc["history"]["method"] == "lbfgs"
    assert [r["iteration"] for r in rows] == list(range(1, len(rows) + 1))
    assert 1 <= len(rows) <= 4 and doc["history"]["reason"] in lbfgs.REASONS
    costs = [r["cost"] for r in rows]
    assert all(np.isfinite(costs)) and costs == sorted(costs, reverse=True)
    assert costs[-1] == doc["history"]["final_cost"] < doc["history"]["initial_cost"]
    assert all(r["slack"] > 0 for r in rows)
    for which in ("start", "tuned"):
        h = doc["heldout"][which]
        assert h["n"] == 3
        assert isinstance(h["diverged"], int) and 0 <= h["diverged"] <= 3
        assert len(h["rms_error"]) == 2 and all(v > 0 for v in h["rms_error"])
        assert len(h["rms_control"]) == 2 and all(v > 0 for v in h["rms_control"])
    # The derived P and K_o are those of the stored variables.
    controller, z, gains, _ = gainset.read(path, expect_controller="dob")
    assert controller == "dob"
    np.testing.assert_array_equal(z.log_k, doc["variables"]["log_k"])
    np.testing.assert_allclose(gains.P, doc["derived"]["P"], rtol=1e-12)
    np.testing.assert_allclose(gains.K_o, doc["derived"]["K_o"], rtol=1e-12)
    # Whole files only: no checkpoint or temporary file left behind.
    assert not (d / "tuned.json.ckpt.npz").exists()
    assert not [p.name for p in d.iterdir() if p.name.endswith(".tmp")]


@pytest.mark.slow  # the whole of dobjax reproduce (14 s)
def test_reproduce_accepts_the_gain_set(work, tuned):
    """``dobjax reproduce --gains FILE --horizon 0.5`` runs the tuned gains beside the paper's.

    With a horizon of at most 1 s the "after 1 s" metrics do not exist: the claims that need
    them are reported as not assessable and the table prints n/a (a regression test: they
    once raised a TypeError).
    """
    d, _ = work
    proc = run_main(
        "reproduce", "--gains", tuned[1], "--horizon", "0.5", "--no-step-check", "--out",
        d / "rep",
    )  # fmt: skip
    assert "simulating dob_tuned" in proc.stderr, proc.stderr[-3000:]  # the file was accepted
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr
    doc = json.loads((d / "rep" / "metrics.json").read_text())
    assert "dob_tuned" in doc["controllers"]


def test_init_accepts_the_gain_set(work, tuned):
    """``tune --init FILE`` starts from the file's variables (0 steps: the result is the start)."""
    d, cfg = work
    proc = run_main("tune", "--config", cfg, "--init", tuned[1], "--steps", "0", "--out",
                    d / "from_init.json")  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    first = json.loads(tuned[1].read_text())
    doc = json.loads((d / "from_init.json").read_text())
    assert doc["variables"] == first["variables"]
    # Same gains on the same held-out batch (same seed) as the first run's tuned ones.
    for key in ("rms_error", "rms_control"):
        np.testing.assert_allclose(
            doc["heldout"]["start"][key], first["heldout"]["tuned"][key], rtol=1e-12
        )


def test_resume_is_bit_for_bit_the_uninterrupted_run(tuned, work, monkeypatch):
    """Stopped after two iterations (a checkpoint every two), then resumed: the resumed run
    takes only the remaining iterations and ends with the uninterrupted run's file."""
    d, cfg_path = work
    iterations = []
    run_iteration = lbfgs.run_iteration

    def counting(starts, *args):  # the iterations each run takes
        iterations.append([st.iteration for st in starts])
        return run_iteration(starts, *args)

    monkeypatch.setattr(lbfgs, "run_iteration", counting)
    cfg = config.load(cfg_path)
    out = d / "resumed.json"
    assert tune.tune(cfg, out=out, stop_after=2) == {}
    with np.load(tune.checkpoint_path(out)) as data:
        checkpoint_history = json.loads(str(data["meta"]))["history"]
    before = list(iterations)
    iterations.clear()
    doc = json.loads(json.dumps(tune.tune(cfg, out=out, resume=True)))
    first = json.loads(tuned[1].read_text())
    n = len(first["history"]["per_step"])
    assert n > 2, "the uninterrupted run ended too soon to test a resume"
    assert before == [[0], [1]]  # stopped after two iterations ...
    assert len(checkpoint_history) == 2  # ... with a checkpoint at iteration 2
    assert iterations == [[i] for i in range(2, n)]  # the resumed run took only the rest
    assert doc["variables"] == first["variables"]  # exactly: JSON floats round-trip

    def semantic(row):
        return {k: v for k, v in row.items() if k != "wall_s"}

    rows = doc["history"]["per_step"]
    assert [semantic(x) for x in rows] == [semantic(x) for x in first["history"]["per_step"]]
    # The first two rows are those stored in the checkpoint (they were not recomputed).
    assert rows[:2] == checkpoint_history


# ----------------------------------------------------------------------------- errors


def cli_error(capsys, tmp_path, *args, out=True):
    """``cli.main`` in-process for errors raised before any scenario is sampled."""
    target = tmp_path / "out.json"
    argv = [*args, "--out", str(target)] if out else list(args)
    capsys.readouterr()
    code = cli.main(argv)
    captured = capsys.readouterr()
    proc = subprocess.CompletedProcess(argv, code, captured.out, captured.err)
    assert not target.exists()
    return proc


@pytest.mark.parametrize("name", list(BAD_CONFIGS))
def test_bad_config_is_one_line_exit_2(capsys, tmp_path, name):
    text, words = BAD_CONFIGS[name]
    p = tmp_path / "cfg.json"
    p.write_text(text)
    assert_one_line_error(cli_error(capsys, tmp_path, "tune", "--config", str(p)), "config",
                          *words)  # fmt: skip
    assert not (tmp_path / "out.json.ckpt.npz").exists()


def test_a_refused_config_in_a_process_is_one_line_exit_2(tmp_path):
    """The subprocess smoke test: a real process's exit code and its one stderr line."""
    p = tmp_path / "cfg.json"
    p.write_text(BAD_CONFIGS["unknown key"][0])
    out = tmp_path / "out.json"
    proc = run_cli("tune", "--config", p, "--out", out)
    assert_one_line_error(proc, "config", "optimizer.lr")
    assert not out.exists() and not (tmp_path / "out.json.ckpt.npz").exists()


@pytest.mark.parametrize(
    ("case", "words"),
    [
        ({"constraints": {"max_pole": 10.0}}, ["pole", "constraints.max_pole"]),
        ({"constraints": {"min_margin": 100.0}}, ["K_o", "constraints.min_margin"]),
    ],
)
def test_infeasible_start_is_one_line_exit_2(capsys, tmp_path, case, words):
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({**CONFIG, **case}))
    assert_one_line_error(cli_error(capsys, tmp_path, "tune", "--config", str(cfg)), *words)


@pytest.mark.parametrize(
    ("args", "file", "words"),
    [
        ((), "q100", ["Eq. (5)"]),
        ((), "smc", ["smc.gains.json", "'sliding_mode'", "'dob'"]),
        (("--controller", "sliding_mode"), "dob", ["dob.gains.json", "'dob'", "'sliding_mode'"]),
        ((), "missing", ["nope.json", "does not exist"]),
        ((), "broken", ["broken.gains.json", "not valid JSON"]),
        ((), "other", ["other.json", "not a dobjax gain set"]),
        ((), "shape", ["shape.gains.json", "log_k", "shape"]),
        ((), "nan", ["nan.gains.json", "log_k", "not finite"]),
    ],
)
def test_bad_gain_file_is_one_line_exit_2(capsys, tmp_path, work, gain_files, args, file, words):
    _, cfg = work
    proc = cli_error(
        capsys, tmp_path, "tune", "--config", str(cfg), *args, "--init", str(gain_files[file])
    )
    assert_one_line_error(proc, *words)


def test_reproduce_with_a_missing_gain_file(capsys, tmp_path, gain_files):
    proc = cli_error(
        capsys, tmp_path, "reproduce", "--gains", str(gain_files["missing"]), "--horizon", "0.5",
        "--no-step-check", "--out", str(tmp_path / "rep"), out=False,
    )  # fmt: skip
    assert_one_line_error(proc, "nope.json", "does not exist")


@pytest.mark.parametrize("command", ["evaluate", "reproduce"])
def test_gains_with_no_eq5_solution_are_refused_everywhere(capsys, tmp_path, gain_files, command):
    """Not only tune's start check: reading the file derives K_o, which has no real stable
    solution for Q = 100 I, and every command that reads gains says so instead of running."""
    out = tmp_path / "result"
    proc = cli_error(
        capsys, tmp_path, command, "--gains", str(gain_files["q100"]), "--out", str(out),
        out=False,
    )  # fmt: skip
    assert_one_line_error(proc, "Eq. (5)", "no real stable solution")
    assert not out.exists()


def test_cmaes_without_cma_names_the_package(work, tmp_path, capsys, monkeypatch):
    """With ``cma`` hidden (an import of it fails), --method cmaes is a one-line error."""
    _, cfg = work
    monkeypatch.setitem(sys.modules, "cma", None)
    target = tmp_path / "out.json"
    capsys.readouterr()
    code = cli.main(["tune", "--config", str(cfg), "--method", "cmaes", "--out", str(target)])
    err = capsys.readouterr().err
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "'cma'" in lines[0], err
    assert not target.exists()


@pytest.mark.skipif(not HAVE_CMA, reason="the cma package is not installed")
def test_tiny_cmaes_run(method_runs):
    proc, out = method_runs["cmaes"]
    assert proc.returncode == 0, proc.stderr[-3000:]
    doc = json.loads(out.read_text())
    assert doc["config"]["optimizer"]["method"] == "cmaes"
    assert doc["history"]["method"] == "cmaes"
    assert doc["history"]["generations"] >= 1
    assert 0 < doc["history"]["rollouts"] <= 2 * 2  # steps x batch
    _, _, gains, _ = gainset.read(out, expect_controller="dob")
    assert all(np.all(np.isfinite(np.asarray(v))) for v in jax.tree.leaves(gains))
    assert doc["heldout"]["tuned"]["n"] == 3


def test_adam_run(method_runs):
    """``--method adam`` on the same config: four steps, each row a step of the optimiser."""
    proc, out = method_runs["adam"]
    assert proc.returncode == 0, proc.stderr[-3000:]
    doc = json.loads(out.read_text())
    assert doc["history"]["method"] == "adam"
    rows = doc["history"]["per_step"]
    assert [r["step"] for r in rows] == [1, 2, 3, 4]
    assert all(np.isfinite(r["cost"]) for r in rows if r["valid"])
    assert doc["history"]["compile_s"] > 0
    assert all(r["wall_s"] >= 0 for r in rows)


def test_hand_made_gain_files_are_readable(gain_files):
    """The valid files the error cases start from are themselves usable."""
    for key, name in (("dob", "dob"), ("smc", "sliding_mode")):
        controller, z, _, _ = gainset.read(gain_files[key], expect_controller=name)
        assert controller == name
        _, z0 = _paper(name)
        for a, b in zip(jax.tree.leaves(z), jax.tree.leaves(z0), strict=True):
            np.testing.assert_array_equal(a, b)
    g = gainset.read(gain_files["dob"])[2]
    np.testing.assert_allclose(g.K_o, paper.dob_gains().K_o, rtol=1e-12)
