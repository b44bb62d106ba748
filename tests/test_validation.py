"""Hostile input: every known case ends in one line on stderr with exit code 2,
no traceback and nothing written, or in a clean run with strictly valid JSON.

The commands run in-process through ``cli.main`` in a temporary working folder; the refusals
come before any scenario is sampled, so most cases take milliseconds.
"""

import json
import math
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from helpers import TINY

from tuning import cli, config, gainset, io, limits, registry
from tuning import parameterisation as pz
from tuning.problem import keys

pytestmark = pytest.mark.expensive


def strict_load(text: str):
    def refuse(name):
        raise ValueError(f"non-standard JSON constant {name}")

    return json.loads(text, parse_constant=refuse)


def tree(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*")}


def gain_doc(controller="dob", variables=None):
    param = pz.for_controller(controller)
    z = param.from_gains(registry.paper_gains(controller))
    doc = {"format": gainset.FORMAT, "controller": controller,
           "variables": gainset.variables_to_json(z)}  # fmt: skip
    if variables is not None:
        doc["variables"] = {**doc["variables"], **variables(doc["variables"])}
    return doc


def deep(n: int) -> str:
    return "[" * n + "]" * n


@pytest.fixture
def work(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(limits, "memory_limit", lambda: 8 * 2**30)  # any machine: 8 GiB
    (tmp_path / "tiny.json").write_text(json.dumps(TINY))
    (tmp_path / "paper.gains.json").write_text(json.dumps(gain_doc()))
    return tmp_path


def run(capsys, argv):
    capsys.readouterr()
    try:
        code = cli.main(argv)
    except SystemExit as e:  # argparse
        code = e.code
    out = capsys.readouterr()
    return code, out.out, out.err


def write(work, name, content) -> str:
    p = work / name
    p.write_text(content if isinstance(content, str) else json.dumps(content))
    return name


def bad_gains(**changes):
    def f(v):
        return {k: (c(v[k]) if callable(c) else c) for k, c in changes.items()}

    return json.dumps(gain_doc(variables=f))


DEEP_CONFIG = '{"objective": {"error_weights": ' + deep(100_000) + "}}"
DEEP_GAINS = '{"format": "dobjax-gainset/1", "variables": ' + deep(100_000) + "}"


def _files():
    return {
        "deep.json": DEEP_CONFIG,
        "deep.gains.json": DEEP_GAINS,
        "array.json": "[1, 2]",
        "str.gains.json": bad_gains(log_k=lambda v: [str(x) for x in v]),
        "bool.gains.json": bad_gains(log_k=lambda v: [True for _ in v]),
        "overflow.gains.json": bad_gains(log_k=lambda v: [800.0 for _ in v]),
        "bigint.gains.json": bad_gains(log_k=lambda v: [10**400 for _ in v]),
        "seed63.json": '{"seed": 9223372036854775808}',
        "seedfloat.json": '{"seed": 1e19}',
        "steps_bad.json": '{"optimizer": {"steps": "many"}, "lbfgs": {"iterations": -1}}',
        "horizon.json": '{"simulation": {"horizon": 1e9}}',
        "quarter.json": '{"simulation": {"horizon": 300}}',
        "dt.json": '{"simulation": {"dt": 1e-9}}',
        "batch.json": '{"training": {"batch": 1e9}}',
        "popsize.json": '{"optimizer": {"method": "cmaes"}, "cmaes": {"popsize": 1e9}}',
        "sigma.json": '{"optimizer": {"method": "cmaes"}, "cmaes": {"sigma0": 1e308}}',
        "weights.json": '{"objective": {"error_weights": [1e308, 1e308]}}',
        "penalty.json": '{"objective": {"divergence_penalty": 1e308}}',
        "mass.json": '{"distribution": {"params": {"M": 1e-300}}}',
        "bias.json": '{"distribution": {"bias": 1e308}}',
        "negative_l.json": '{"distribution": {"initial_offset": {"l": -2.0}}}',
        "min_l.json": '{"distribution": {"initial_offset": {"l": -0.9995}}}',
        "infeasible.json": json.dumps({**TINY, "constraints": {"max_pole": 10.0}}),
        "batch_float.json": '{"training": {"batch": 16.5}}',
        "batch_str.json": '{"training": {"batch": "16"}}',
        "batch_bool.json": '{"training": {"batch": true}}',
        "nan.json": '{"simulation": {"horizon": NaN}}',
        "broken.json": '{"seed": ',
        "binary.json": b"\xff\xfe\x00".decode("latin-1"),
    }


# fmt: off
CASES = [
    # tracebacks of the issue
    (["tune", "--config", "seed63.json"], "'seed'"),
    (["tune", "--config", "seedfloat.json"], "'seed'"),
    (["tune", "--seed", "9223372036854775807"], "--seed"),
    (["tune", "--seed", "2147483647"], "--seed"),
    (["evaluate", "--gains", "paper.gains.json", "--seed", "-1"], "--seed"),
    (["tune", "--config", "horizon.json"], "steps per rollout"),
    (["tune", "--config", "dt.json"], "steps per rollout"),
    (["tune", "--config", "batch.json"], "tune (lbfgs, batch 1000000000"),
    (["evaluate", "--gains", "paper.gains.json", "--scenarios", "1e12"], "evaluation.scenarios"),
    (["evaluate", "--gains", "paper.gains.json", "--scenarios", "500000000"], "x 2 gain sets"),
    (["tune", "--config", "popsize.json"], "population 1000000000"),
    (["tune", "--config", "deep.json"], "nested too deeply"),
    (["evaluate", "--gains", "deep.gains.json"], "nested too deeply"),
    (["reproduce", "--gains", "deep.gains.json"], "nested too deeply"),
    (["tune", "--init", "deep.gains.json"], "nested too deeply"),
    (["reproduce", "--horizon", "inf"], "--horizon"),
    (["reproduce", "--horizon", "nan"], "--horizon"),
    (["reproduce", "--horizon", "-inf"], "--horizon"),
    (["tune", "--config", "sigma.json"], "cmaes.sigma0"),
    # the hang
    (["reproduce", "--horizon", "1e9"], "beyond the limit of 1e+06 steps"),
    (["reproduce", "--horizon", "200", "--no-step-check"], "for adaptive"),
    (["tune", "--config", "quarter.json"], "quarter of the step"),
    (["reproduce", "--horizon", "200"], "for adaptive"),
    # output left behind
    (["tune", "--config", "infeasible.json", "--out", "newdir/sub/t.json"], "max_pole"),
    (["reproduce", "--horizon", "0.0015", "--out", "newdir/rep"], "whole number of steps"),
    (
        ["evaluate", "--gains", "paper.gains.json", "--config", "weights.json", "--out", "ev"],
        "error_weights[0]",
    ),
    # NaN in the outputs of accepted extremes
    (["tune", "--config", "weights.json"], "objective.error_weights[0]"),
    (["tune", "--config", "penalty.json"], "objective.divergence_penalty"),
    (["tune", "--config", "mass.json"], "distribution.params.M"),
    (["tune", "--config", "bias.json"], "distribution.bias"),
    # accepted where an error is expected
    (["tune", "--out", ""], "--out must not be empty"),
    (["reproduce", "--out", ""], "--out must not be empty"),
    (["evaluate", "--gains", "paper.gains.json", "--out", ""], "--out must not be empty"),
    (["evaluate", "--gains", "str.gains.json"], "variables.log_k is not numeric"),
    (["reproduce", "--gains", "bool.gains.json"], "variables.log_k is not numeric"),
    (["tune", "--init", "str.gains.json"], "variables.log_k is not numeric"),
    (["evaluate", "--gains", "overflow.gains.json"], "gains that are not finite"),
    (["reproduce", "--gains", "overflow.gains.json"], "gains that are not finite"),
    (["reproduce", "--gains", "bigint.gains.json"], "variables.log_k is not numeric"),
    (["tune", "--config", "steps_bad.json", "--steps", "3"], "optimizer.steps"),
    (["tune", "--config", "steps_bad.json", "--method", "adam", "--steps", "3"], "steps"),
    (["tune", "--config", "negative_l.json"], "initial_offset.l"),
    (["evaluate", "--gains", "paper.gains.json", "--config", "min_l.json"], "initial_offset.l"),
    # numbers as users write them: refused forms
    (["tune", "--config", "batch_float.json"], "training.batch' must be a whole number"),
    (["tune", "--config", "batch_str.json"], "training.batch' must be a number"),
    (["tune", "--config", "batch_bool.json"], "training.batch' must be a number"),
    (["tune", "--steps", "1.5"], "--steps: must be a whole number"),
    (["tune", "--steps", "inf"], "--steps: must be a whole number"),
    (["tune", "--seed", "true"], "--seed: must be a whole number"),
    (["evaluate", "--gains", "paper.gains.json", "--chunk", "0.5"], "--chunk"),
    (["evaluate", "--gains", "paper.gains.json", "--memory-budget", "inf"], "--memory-budget"),
    (["tune", "--config", "nan.json"], "simulation.horizon"),
    # other readers
    (["tune", "--config", "array.json"], "must hold a JSON object"),
    (["tune", "--config", "broken.json"], "not valid JSON"),
    (["tune", "--config", "binary.json"], "config file 'binary.json'"),
    (["evaluate", "--gains", "array.json"], "gain file 'array.json'"),
    (["tune", "--config", "."], "is a folder"),
    (["tune", "--bogus"], "unrecognized arguments"),
]
# fmt: on


@pytest.mark.parametrize(("argv", "fragment"), CASES, ids=[" ".join(c[0]) for c in CASES])
def test_hostile_input_is_one_line_exit_2_and_leaves_nothing(work, capsys, argv, fragment):
    for name, content in _files().items():
        write(work, name, content)
    before = tree(work)
    code, _, err = run(capsys, argv)
    lines = err.strip().splitlines()
    assert code == 2, (code, err[-2000:])
    assert len(lines) == 1, err[-2000:]
    assert "Traceback" not in err
    assert fragment in lines[0], lines[0]
    assert tree(work) == before, tree(work) ^ before


def test_whole_floats_are_integers_in_the_config():
    cfg = config.load(overrides={
        "seed": 1.0, "training": {"batch": 16.0, "heldout_batch": 4.0},
        "evaluation": {"scenarios": 16.0, "seed": 2.0, "chunk": 8.0},
        "cmaes": {"popsize": 8.0}, "optimizer": {"steps": 1e2}, "lbfgs": {"starts": 2.0},
    })  # fmt: skip
    for v in (cfg.seed, cfg.training.batch, cfg.evaluation.scenarios,
              cfg.evaluation.chunk, cfg.cmaes.popsize, cfg.optimizer.steps,
              cfg.lbfgs.starts, cfg.evaluation.seed):  # fmt: skip
        assert type(v) is int


def test_whole_float_flags_are_integers():
    p = cli.build_parser()
    a = p.parse_args(["tune", "--steps", "10.0", "--seed", "1e3", "--starts", "2"])
    assert (a.steps, a.seed, a.starts) == (10, 1000, 2)
    assert all(type(v) is int for v in (a.steps, a.seed, a.starts))


def test_seed_limit_leaves_room_for_derived_seeds():
    cfg = config.load(overrides={"seed": limits.SEED_LIMIT - 1})
    keys(cfg.seed)  # seed + 1 must not overflow
    assert cfg.seed + 1 < 2**31
    with pytest.raises(limits.SizeError, match="seed"):
        config.load(overrides={"seed": limits.SEED_LIMIT})


def test_memory_is_checked_against_the_limit(monkeypatch):
    cfg = config.load(overrides={"training": {"batch": 4096}})
    need = limits.tune_bytes(cfg)
    monkeypatch.setattr(limits, "memory_limit", lambda: int(need) - 1)
    with pytest.raises(limits.SizeError) as e:
        limits.check_tune(cfg)
    msg = str(e.value)
    assert "batch 4096" in msg and "MiB" in msg and "more than the" in msg
    monkeypatch.setattr(limits, "memory_limit", lambda: int(need) + 1)
    limits.check_tune(cfg)


def test_default_sizes_fit():
    cfg = config.load()
    limits.check_tune(cfg)
    limits.check_evaluate(cfg, 4)


@pytest.mark.xla_memory
def test_trajectory_bound_covers_xla_estimate():
    """The per-step bound of a full trajectory (reproduce) covers XLA's memory analysis."""
    import jax

    import dobjax
    from dobjax import paper

    s = paper.setups()["adaptive"]  # the largest estimates
    sizes = []
    for h in (0.01, 0.02):

        def f(g, sc, h=h):
            return dobjax.rollout(s.controller, g, sc, horizon=h, dt=s.dt)

        ma = jax.jit(f).lower(s.gains, paper.scenario()).compile().memory_analysis()
        sizes.append(ma.temp_size_in_bytes + ma.output_size_in_bytes)
    per_step = (sizes[1] - sizes[0]) / (round(0.02 / s.dt) - round(0.01 / s.dt))
    assert 0 < per_step <= limits.TRAJECTORY_BYTES_PER_STEP / 2  # device and host copy


# ----------------------------------------------------------------------------- files


def test_strict_writer_writes_null_for_non_finite(tmp_path):
    doc = {"controller": "dob", "history": {"per_step": [
        {"cost": math.nan, "grad_norm": math.inf, "rms_error": [np.nan, 0.0]}]}}  # fmt: skip
    p = gainset.write(tmp_path / "g.json", doc)
    d = strict_load(p.read_text())
    assert d["history"]["per_step"][0] == {"cost": None, "grad_norm": None,
                                           "rms_error": [None, 0.0]}  # fmt: skip


@pytest.mark.parametrize("path", sorted(Path("results").glob("*.json")), ids=str)
def test_committed_results_are_strict_json(path):
    root = Path(__file__).resolve().parents[1]
    strict_load((root / path).read_text())


def test_committed_results_exist():
    root = Path(__file__).resolve().parents[1]
    assert len(list((root / "results").glob("*.json"))) >= 10


def test_read_json_errors_name_the_file(tmp_path):
    for name, text, words in [
        ("a.json", deep(100_000), "nested too deeply"),
        ("b.json", "[]", "JSON object, not a JSON array"),
        ("c.json", "{", "not valid JSON"),
        ("d.json", '{"x": ' + "1" * 5000 + "}", "not usable JSON"),
    ]:
        (tmp_path / name).write_text(text)
        with pytest.raises(io.UsageError, match=words) as e:
            io.read_json(tmp_path / name, "thing")
        assert name in str(e.value) and "\n" not in str(e.value)


# ----------------------------------------------------------------------------- tiny runs


def test_resume_from_a_truncated_checkpoint_is_one_line(work, capsys):
    ckpt = work / "t.json.ckpt.npz"
    ckpt.write_bytes(b"PK\x03\x04" + b"\0" * 40)
    code, _, err = run(capsys, ["tune", "--config", "tiny.json", "--out", "t.json", "--resume"])
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "t.json.ckpt.npz" in lines[0] and "BadZipFile" in lines[0]
    assert ckpt.exists() and not (work / "t.json").exists()


@pytest.mark.slow
def test_whole_floats_run_end_to_end(work, capsys):
    """``"seed": 1.0``, ``"batch": 1.0`` and ``--steps 1.0`` run (they crashed inside JAX)."""
    cfg = {**TINY, "seed": 1.0, "training": {"batch": 1.0, "heldout_batch": 1.0}}
    write(work, "floats.json", cfg)
    code, _, err = run(capsys, ["tune", "--config", "floats.json", "--steps", "1.0",
                                "--out", "new/t.json"])  # fmt: skip
    assert code == 0, err
    doc = strict_load((work / "new" / "t.json").read_text())
    assert doc["seed"] == 1 and doc["config"]["training"]["batch"] == 1
    assert sorted(p.name for p in (work / "new").iterdir()) == ["t.json"]
    code, _, err = run(capsys, ["evaluate", "--gains", "new/t.json", "--config", "floats.json",
                                "--scenarios", "2.0", "--out", "ev"])  # fmt: skip
    assert code == 0, err
    strict_load((work / "ev" / "summary.json").read_text())


def test_everything_diverging_is_clean(work, capsys):
    """Every scenario diverged: strict JSON with nulls, and no warning (matplotlib's included)."""
    write(work, "diverge.json", {**TINY, "distribution": {"initial_offset": {"dl": 1e6}}})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        code, _, err = run(capsys, ["evaluate", "--gains", "paper.gains.json", "--config",
                                    "diverge.json", "--out", "ev"])  # fmt: skip
    assert code == 0, err
    assert "Warning" not in err
    doc = strict_load((work / "ev" / "summary.json").read_text())
    for s in doc["gain_sets"].values():
        assert s["diverged"] == s["n"]


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-q"]))


def test_an_error_after_the_figures_leaves_nothing(work, capsys, monkeypatch):
    """evaluate wrote figures, then failed: the figures, the table and the folder go."""
    from tuning import plots
    from tuning.errors import UsageError

    def fail(*args, **kwargs):
        raise UsageError("the third figure failed")

    monkeypatch.setattr(plots, "worst_figure", fail)
    before = tree(work)
    code, _, err = run(capsys, ["evaluate", "--gains", "paper.gains.json", "--config",
                                "tiny.json", "--out", "new/ev"])  # fmt: skip
    assert code == 2, err  # after the progress lines of the work done, the error
    assert err.strip().splitlines()[-1] == "dobjax evaluate: error: the third figure failed"
    assert tree(work) == before


@pytest.mark.slow  # the whole of dobjax reproduce (13 s)
def test_reproduce_error_while_writing_leaves_no_folder(work, capsys, monkeypatch):
    from tuning import plots
    from tuning.errors import UsageError

    def fail(*args, **kwargs):
        raise UsageError("cannot draw")

    monkeypatch.setattr(plots, "reproduction_figures", fail)
    before = tree(work)
    code, _, err = run(capsys, ["reproduce", "--horizon", "1.2", "--no-step-check",
                                "--out", "new/rep"])  # fmt: skip
    assert code == 2, err
    assert err.strip().splitlines()[-1] == "dobjax reproduce: error: cannot draw"
    assert tree(work) - before == set()
