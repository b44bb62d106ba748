"""``dobjax export``: the jaxpr-to-C translator, the generated controller against the Python one
(the golden replay compiled with the issue's flags, and the C closed around dobjax's own plant
through ctypes), and the one-line refusals of bad input.

The tests that compile C skip, with the reason, when no C compiler is found (CI has one).
"""

import contextlib
import ctypes
import io
import json
import shutil
import subprocess
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import run_cli

from dobjax import ActuatorLimit, ClosedLoop, SampledData
from tuning import cli, gainset, plants, registry
from tuning.export import ExportError, command
from tuning.export.jaxpr_c import Const, Translator, UnsupportedPrimitiveError

ROOT = Path(__file__).parents[1]
CC = command.compiler()
needs_cc = pytest.mark.skipif(
    CC is None, reason="no C compiler (cc, gcc or clang) on the PATH to compile the exported C"
)
#: The issue's flags, and no contraction of a * b + c into one rounding.
FLAGS = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O2", "-ffp-contract=off"]


# -- the translator


def _c_function(fn, n_in: int, tmp_path: Path):
    """``fn`` ((n_in,) -> array) translated, compiled and loaded: ``f(x) -> y`` (flat)."""
    t = Translator()
    closed = jax.make_jaxpr(fn)(jnp.zeros(n_in))
    (out,) = t.run_closed(closed, [Translator.symbolic("x", (n_in,))])
    elems = list(out.reshape(-1))
    body = t.statements(elems)
    body += [
        f"y[{i}] = {v.expr if not isinstance(v, Const) else repr(float(v.value))};"
        for i, v in enumerate(elems)
    ]
    src = "#include <math.h>\nvoid f(const double *x, double *y)\n{\n    (void)x;\n    "
    src += "\n    ".join(body) + "\n}\n"
    (tmp_path / "f.c").write_text(src)
    lib = tmp_path / "libf.so"
    subprocess.run([CC, *FLAGS, "-shared", "-fPIC", "-o", str(lib), str(tmp_path / "f.c"), "-lm"],
                   check=True, capture_output=True)  # fmt: skip
    f = ctypes.CDLL(str(lib)).f
    d = ctypes.POINTER(ctypes.c_double)
    f.argtypes = [d, d]

    def call(x):
        x = np.ascontiguousarray(x, np.float64)
        y = np.zeros(len(elems))
        f(x.ctypes.data_as(d), y.ctypes.data_as(d))
        return y

    return call, len(body)


def _mixed(x):
    """A function of the primitives the controllers use, and a few more."""
    a = x[:3] * x[3:] + jnp.sin(x[0]) - jnp.cos(x[1]) / (1.0 + x[2] ** 2)
    b = jnp.where(x[:3] > 0.1, jnp.clip(a, -0.5, 0.5), jnp.maximum(a, x[3:]))
    m = jnp.stack([x[:3], x[3:], a]).T  # (3, 3): stack, transpose
    v = m @ x[:3] + jnp.cumsum(x[::-1][:3])
    s = b.at[1].set(jnp.round(4.0 * x[5]) + jnp.floor(x[4]))
    return jnp.concatenate([a, b, v, s, jnp.sum(m, axis=0), jnp.exp(-(x[:2] ** 2))])


@needs_cc
def test_the_translated_c_computes_what_jax_does(tmp_path):
    f, _ = _c_function(_mixed, 6, tmp_path)
    rng = np.random.default_rng(0)
    for x in rng.normal(size=(20, 6)):
        np.testing.assert_allclose(f(x), np.asarray(jax.jit(_mixed)(x)), rtol=1e-14, atol=1e-15)


def _linear_algebra(x):
    """A Cholesky solve and triangular solves from either side, of a matrix made from x."""
    a = x[:9].reshape(3, 3)
    m = a @ a.T + 3.0 * jnp.eye(3)
    b = x[9:12]
    lo = jnp.tril(m)
    return jnp.concatenate([
        jax.scipy.linalg.cho_solve((jnp.linalg.cholesky(m), True), b),
        jax.scipy.linalg.solve_triangular(lo, b, lower=True, trans=1),
        jax.scipy.linalg.solve_triangular(lo.T, b, lower=False),
        jax.lax.linalg.triangular_solve(lo, b[None, :], left_side=False, lower=True)[0],
    ])  # fmt: skip


@needs_cc
def test_the_translated_linear_algebra(tmp_path):
    f, _ = _c_function(_linear_algebra, 12, tmp_path)
    for x in np.random.default_rng(1).normal(size=(10, 12)):
        np.testing.assert_allclose(f(x), np.asarray(jax.jit(_linear_algebra)(x)), rtol=1e-12)


def test_constants_are_folded_and_named():
    """What depends on constants alone (here a loop over them, a primitive the translator
    could not emit) is folded; a constant that is an element of a named input keeps its C
    name."""
    gains = jnp.array([2.0, -3.0])

    def fn(g, x):
        e = jax.lax.fori_loop(0, 3, lambda i, v: v * 1.5 + 1.0, g)
        return e * x + g[1] * x

    t = Translator()
    closed = jax.make_jaxpr(fn)(gains, jnp.zeros(2))
    (out,) = t.run_closed(
        closed, [Translator.constant(np.asarray(gains), "G"), Translator.symbolic("x", (2,))]
    )
    lines = t.statements(list(out))
    folded = 2.0 * 1.5**3 + 1.5**2 + 1.5 + 1.0  # the loop's value for g[0] = 2
    assert any(f"{folded!r} * x[0]" in line for line in lines), lines
    assert any("G[1] * x[0]" in line for line in lines), lines
    assert len(lines) == 6  # e * x, G[1] * x and their sums, per element


@pytest.mark.parametrize(
    ("fn", "name"),
    [
        (lambda x: jax.lax.while_loop(lambda c: c[0] < 3.0, lambda c: c + 1.0, x), "while"),
        (lambda x: jnp.linalg.eigh(jnp.outer(x, x) + jnp.eye(2))[0], "eigh"),
    ],
)
def test_an_unknown_primitive_is_refused_by_name(fn, name):
    t = Translator()
    closed = jax.make_jaxpr(fn)(jnp.ones(2))
    with pytest.raises(UnsupportedPrimitiveError, match=f"'{name}'") as e:
        t.run_closed(closed, [Translator.symbolic("x", (2,))])
    assert e.value.primitive == name


def test_dead_statements_are_dropped():
    t = Translator()
    closed = jax.make_jaxpr(lambda x: (x[0] * x[1], jnp.sin(x[1])))(jnp.ones(2))
    out, _unused = t.run_closed(closed, [Translator.symbolic("x", (2,))])
    assert t.statements([out.item()]) == ["const double t0 = (x[0] * x[1]);"]


# -- the generated controller against the Python one


def _gains(name: str, plant: str, path: str | None):
    """The gains of a committed gain file, or the tuner's start (the paper's gains)."""
    if path is None:
        return registry.paper_gains(name, plant)
    _, _, gains, _ = gainset.read(ROOT / path, expect_controller=name, expect_plant=plant)
    return gains


#: (plant, controller, period, delay, discretisation, limit, gain file): every controller of
#: both arms, and the loop's options on the DOB (tuned gains where the sampled loop holds them:
#: the ideal-tuned DOB diverges at 5 ms, docs/deployment.md).
CASES = [
    ("arm", "dob", 2e-3, 0, "euler", None, "results/tuned_dob.json"),
    ("arm", "computed_torque", 2e-3, 0, "euler", None, "results/tuned_computed_torque.json"),
    ("arm", "sliding_mode", 2e-3, 0, "euler", None, "results/tuned_sliding_mode.json"),
    ("arm", "adaptive", 5e-4, 0, "euler", None, None),
    ("two_link", "dob", 2e-3, 0, "euler", None, "results/tuned_two_link.json"),
    ("two_link", "computed_torque", 2e-3, 0, "euler", None, None),
    ("two_link", "sliding_mode", 2e-3, 0, "euler", None, None),
    ("arm", "dob", 5e-3, 0, "exact", None, "results/tuned_dob_T5ms_from_tuned_dob_T10ms.json"),
    ("arm", "dob", 1e-3, 1, "euler", (1500.0, 1200.0), "results/tuned_dob_deployable.json"),
]
#: The cases of the default run: the DOB on both plants and each of the loop's options, computed
#: torque and sliding mode on the arm; the adaptive law (15 s) and the two-link arm's other
#: controllers run in CI's slow step.
SLOW_CASES = {("two_link", "computed_torque"), ("two_link", "sliding_mode"), ("arm", "adaptive")}


def _export(plant, name, period, delay, disc, limit, path, samples=2000):
    spec = plants.get(plant)
    ctl = registry.controller(name, plant=plant, input_limit=limit)
    parts = (SampledData(period, delay, disc),) + (() if limit is None else (ActuatorLimit(limit),))
    loop = ClosedLoop(ctl, spec.plant, parts)
    gains = _gains(name, plant, path)
    return command.assemble(loop, gains, spec.scenario(), registry.get(name).dt, samples)


@needs_cc
@pytest.mark.expensive
@pytest.mark.parametrize(
    "case",
    [pytest.param(c, marks=pytest.mark.slow) if c[:2] in SLOW_CASES else c for c in CASES],
    ids=lambda c: "-".join(str(v) for v in c[:5]),
)
def test_the_golden_replay_and_the_closed_loop(case, tmp_path):
    """``make test`` (cc -std=c99 -Wall -Wextra -Werror -pedantic) replays the golden samples
    to 1e-9, and the C closed around dobjax's plant gives dobjax.simulate's trajectory to 1e-9
    over 5 s."""
    ex = _export(*case)
    for name, text in ex.files.items():
        (tmp_path / name).write_text(text)
    run = subprocess.run(["make", "-C", str(tmp_path), "test", f"CC={CC}"], capture_output=True,
                         text=True)  # fmt: skip
    assert run.returncode == 0, run.stdout + run.stderr
    assert "PASS" in run.stdout and "2000 samples" in run.stdout
    src = ex.files["dobjax_controller.c"]
    assert "#include <stdio.h>" not in src and "malloc" not in src and "static double" not in src
    if case[4] == "exact":
        assert "dobjax_gamma" in src
    lib = command.compile_shared(tmp_path, CC)
    diff = command.closed_loop_difference(ex, lib, horizon=5.0)
    assert not diff["diverged"]
    print(case[:6], diff)  # the closed-loop difference (pytest -s shows it)
    assert diff["max_state_difference"] <= 1e-9, diff


@needs_cc
@pytest.mark.expensive
def test_the_c_catches_a_wrong_golden_sample(tmp_path):
    """The replay fails when one command of the golden file is off by 1e-8 relative."""
    ex = _export("arm", "computed_torque", 2e-3, 0, "euler", None, None, samples=50)
    for name, text in ex.files.items():
        (tmp_path / name).write_text(text)
    lines = ex.files["golden.csv"].splitlines()
    row = lines[30].split(",")
    row[-1] = repr(float(row[-1]) * (1 + 1e-8))
    lines[30] = ",".join(row)
    (tmp_path / "golden.csv").write_text("\n".join(lines) + "\n")
    run = subprocess.run(["make", "-C", str(tmp_path), "test", f"CC={CC}"], capture_output=True,
                         text=True)  # fmt: skip
    assert run.returncode != 0 and "FAIL" in run.stdout


@pytest.mark.expensive
def test_refusals_of_the_generator():
    """The adaptive law's exact update needs its state Jacobian at the first sample, which
    moves with the state: refused in one line, as a DOB whose step reads the time."""
    spec = plants.get("arm")
    loop = ClosedLoop(registry.controller("adaptive"), spec.plant, (SampledData(5e-4, 0, "exact"),))
    with pytest.raises(ExportError, match="depends on the measured state") as e:
        command.assemble(loop, registry.paper_gains("adaptive"), spec.scenario(), 2.5e-4, 10)
    assert "\n" not in str(e.value)
    dob = registry.controller("dob")
    timed = dob._replace(step=lambda g, c, t, x, r: dob.step(g, c, t, x, r)._replace(
        u=dob.step(g, c, t, x, r).u * (1.0 + t)))  # fmt: skip
    loop = ClosedLoop(timed, spec.plant, (SampledData(2e-3),))
    with pytest.raises(ExportError, match="reads the time"):
        command.assemble(loop, registry.paper_gains("dob"), spec.scenario(), 1e-3, 10)


# -- the command


@needs_cc
@pytest.mark.expensive
def test_the_command_on_the_issues_gain_file(tmp_path):
    gains = ROOT / "results/tuned_dob_T5ms_from_tuned_dob_T10ms.json"
    out = tmp_path / "c"
    proc = run_cli("export", "--gains", gains, "--out", out)
    assert proc.returncode == 0, proc.stderr
    assert sorted(p.name for p in out.iterdir()) == sorted(command.FILES)
    header = (out / "dobjax_controller.h").read_text()
    interface = (
        "#define DOBJAX_AXES 2",
        "#define DOBJAX_PERIOD 0.005",
        "typedef struct dobjax_state dobjax_state;",
        "size_t dobjax_state_size(void);",
        "void dobjax_init(dobjax_state *s, const double *x0);",
        "void dobjax_step(dobjax_state *s, const double *x, const double *ref, double *u);",
    )
    for line in interface:
        assert line in header
    src = (out / "dobjax_controller.c").read_text()
    assert [line for line in src.splitlines() if line.startswith("#include <")] == [
        "#include <math.h>", "#include <stddef.h>", "#include <string.h>"]  # fmt: skip
    params = json.loads((out / "params.json").read_text())
    assert params["source"]["sha256"] == command._sha256(gains)
    assert params["control_period"] == 0.005 and params["discretisation"] == "euler"
    doc = json.loads(gains.read_text())
    assert params["derived"]["K_o"] == doc["derived"]["K_o"]
    k_o = doc["derived"]["K_o"][1][0]
    assert f"{k_o:.17g}" in src or repr(k_o) in src  # K_o at 17 significant digits
    assert len((out / "golden.csv").read_text().splitlines()) == 10_001
    run = subprocess.run(["make", "-C", str(out), "test", f"CC={CC}"], capture_output=True,
                         text=True)  # fmt: skip
    assert run.returncode == 0 and "10000 samples" in run.stdout, run.stdout + run.stderr


def _in_process(*args) -> subprocess.CompletedProcess:
    """``dobjax ARGS`` run by ``cli.main`` in this process (no new interpreter to start)."""
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        code = cli.main([str(a) for a in args])
    return subprocess.CompletedProcess(args, code, stdout.getvalue(), stderr.getvalue())


def _one_line_error(proc, *fragments):
    assert proc.returncode == 2, proc.stdout + proc.stderr
    lines = proc.stderr.strip().splitlines()  # notes (a URDF file's) may come before it
    errors = [line for line in lines if line.startswith("dobjax export: error:")]
    assert len(errors) == 1 and lines[-1] == errors[0], proc.stderr
    assert "Traceback" not in proc.stderr
    for f in fragments:
        assert f in errors[0], errors[0]


@pytest.mark.expensive
def test_bad_input_gets_one_line_and_nothing_written(tmp_path):
    out = tmp_path / "out"
    # a gain file tuned without a control period, and no --period
    proc = _in_process("export", "--gains", ROOT / "results/tuned_dob.json", "--out", out)
    _one_line_error(proc, "without a control period", "--period")
    assert not out.exists()
    # --period unlike the file's own
    proc = _in_process("export", "--gains", ROOT / "results/tuned_dob_T5ms.json", "--out", out,
                   "--period", "0.002")  # fmt: skip
    _one_line_error(proc, "0.005", "--period 0.002 differs")
    # an output folder that exists and is not empty
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    proc = _in_process("export", "--gains", ROOT / "results/tuned_dob_T5ms.json", "--out", out)
    _one_line_error(proc, "not empty", "--force")
    assert [p.name for p in out.iterdir()] == ["keep.txt"]
    # a controller the generator cannot export: the adaptive law's exact update
    doc = json.loads((ROOT / "results/tuned_adaptive.json").read_text())
    doc["config"]["simulation"].update(control_period=0.0005, discretisation="exact")
    bad = tmp_path / "adaptive_exact.json"
    bad.write_text(json.dumps(doc))
    fresh = tmp_path / "fresh"
    proc = _in_process("export", "--gains", bad, "--out", fresh)
    _one_line_error(proc, "adaptive", "depends on the measured state")
    assert not fresh.exists()
    # the same gain file with --force writes into a folder that is not empty
    proc = _in_process("export", "--gains", ROOT / "results/tuned_dob_T5ms.json", "--out", out,
                   "--samples", "20", "--force")  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert {p.name for p in out.iterdir()} == {"keep.txt", *command.FILES}


@needs_cc
@pytest.mark.expensive
@pytest.mark.slow
def test_a_urdf_plant_exports(tmp_path):
    """The shipped 3-joint URDF arm's tuned DOB at 1 ms (its RNEA unrolled), and with an
    actuator limit (the anti-windup's forward dynamics: a Cholesky solve): make test passes."""
    doc = json.loads((ROOT / "results/tuned_urdf_planar3.json").read_text())
    doc["config"]["actuator"]["limit"] = [50.0, 30.0, 10.0]
    limited = tmp_path / "urdf_limit.json"
    limited.write_text(json.dumps(doc))
    for gains in (ROOT / "results/tuned_urdf_planar3.json", limited):
        out = tmp_path / gains.stem
        proc = run_cli("export", "--gains", gains, "--out", out, "--period", "0.001",
                       "--samples", "500")  # fmt: skip
        assert proc.returncode == 0, proc.stderr
        assert "#define DOBJAX_AXES 3" in (out / "dobjax_controller.h").read_text()
        run = subprocess.run(["make", "-C", str(out), "test", f"CC={CC}"], capture_output=True,
                             text=True)  # fmt: skip
        assert run.returncode == 0 and "PASS" in run.stdout, run.stdout + run.stderr
    assert "sqrt(" in (tmp_path / "urdf_limit" / "dobjax_controller.c").read_text()


def test_no_compiler_is_reported(monkeypatch):
    monkeypatch.setattr(shutil, "which", lambda name: None)
    assert command.compiler() is None
