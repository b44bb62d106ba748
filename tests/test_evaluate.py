"""``dobjax evaluate`` (tuning.evaluate): outputs, agreement with an unchunked batch, one compile
for every chunk and gain set, one device against two, measurement noise, and one-line errors.

The main run goes through the command line in-process (``cli.main``) on a short horizon with
initial length offsets wide enough that some scenarios start outside the valid region (they
diverge at t = 0), so the divergence paths are exercised. The one-device / two-device check runs
two subprocesses (``XLA_FLAGS`` must be set before JAX is imported), started first so that they
compile while the in-process tests run.
"""

import contextlib
import csv
import io
import json
import math
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import ROOT, cli_env

from dobjax.metrics import from_summary
from dobjax.sampling import sample_noise_at, sample_scenarios_at
from dobjax.simulation import rollout_summary
from tuning import cli, config, evaluate, gainset
from tuning.registry import controller as controller_for

pytestmark = pytest.mark.expensive

TUNED = str(ROOT / "results" / "tuned_dob.json")
N, CHUNK = 10, 4  # three chunks, the last one padded
CONFIG = {
    "simulation": {"horizon": 0.2},
    "distribution": {"initial_offset": {"l": [-1.5, 0.5]}},
    "evaluation": {"scenarios": N, "chunk": CHUNK, "seed": 3},
}

# ----------------------------------------------------------------------------- devices

DEVICE_SCRIPT = textwrap.dedent(
    """
    import json, sys
    import jax
    jax.config.update("jax_enable_x64", True)
    from tuning import config, evaluate
    cfg = config.load(overrides=json.loads(sys.argv[1]))
    sets = evaluate.load_gain_sets([sys.argv[2]], "dob", include_paper=True)
    engine = evaluate.make_engine(cfg)
    doc = evaluate.evaluate(cfg, sets, None, engine=engine)
    print(json.dumps({"devices": len(engine.devices), "chunk": doc["execution"]["chunk"],
                      "gain_sets": doc["gain_sets"]}))
    """
)
TWO_DEVICE_CHUNK = 6  # two chunks of 6 (3 per device), the last padded by 2


@pytest.fixture(scope="module")
def two_devices():
    """The main run's config on two forced CPU devices, another chunk size; started at once,
    collected by the test that needs it."""
    cfg = json.loads(json.dumps(CONFIG))
    cfg["evaluation"]["chunk"] = TWO_DEVICE_CHUNK
    return subprocess.Popen(
        [sys.executable, "-c", DEVICE_SCRIPT, json.dumps(cfg), TUNED],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
        env=cli_env(devices=2),
    )  # fmt: skip


# ----------------------------------------------------------------------------- the main run


@pytest.fixture(scope="module")
def run(tmp_path_factory, two_devices):
    d = tmp_path_factory.mktemp("evaluate")
    cfg_path = d / "config.json"
    cfg_path.write_text(json.dumps(CONFIG))
    out = d / "out"
    engines = []
    real = evaluate.make_engine

    def recording(cfg, **kw):
        engines.append(real(cfg, **kw))
        return engines[-1]

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(evaluate, "make_engine", recording)
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            rc = cli.main(
                ["evaluate", "--gains", TUNED, "--config", str(cfg_path), "--out", str(out)]
            )
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    with open(out / "scenarios.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    return dict(
        out=out, summary=summary, rows=rows, engine=engines[0], cfg_path=cfg_path,
        stdout=buf.getvalue(),
    )  # fmt: skip


@pytest.fixture(scope="module")
def reference(run):
    """Every scenario at once (one vmap, no chunks, no padding, no mesh), from the same draws."""
    cfg = config.load(run["cfg_path"])
    engine = run["engine"]
    idx = jnp.arange(N)
    scenarios = sample_scenarios_at(config.distribution(cfg), engine.key, idx)
    ctl = controller_for("dob")
    f = jax.jit(
        jax.vmap(
            lambda g, s: from_summary(rollout_summary(ctl, g, s, horizon=0.2, dt=1e-3)),
            in_axes=(None, 0),
        )
    )
    out = {}
    for label, gains in (("paper", None), ("tuned_dob", gainset.read(TUNED)[2])):
        if gains is None:
            from tuning import parameterisation as pz

            gains = pz.paper_gains("dob")
        out[label] = jax.tree.map(np.asarray, f(gains, scenarios))
    return out, jax.tree.map(np.asarray, scenarios)


def test_every_output_is_written(run):
    names = {p.name for p in run["out"].iterdir()}
    assert names == {
        "scenarios.csv",
        "summary.json",
        "fig_rms_error.png",
        "fig_influence.png",
        "fig_worst.png",
    }
    for p in run["out"].iterdir():
        assert p.stat().st_size > 0


def test_comparison_table_is_printed(run):
    lines = [ln for ln in run["stdout"].splitlines() if ln.startswith("|")]
    assert lines[0].startswith("| gain set | diverged | P(divergence) bound | RMS error mean")
    # every quantity with its unit: the arm's angle and length, its torque and force
    assert "RMS error mean (phi [rad], l [m])" in lines[0]
    assert "mean RMS control (u1 [N m], u2 [N])" in lines[0]
    assert "mean control variation (u1 [N m/s], u2 [N/s])" in lines[0]
    s = run["summary"]["gain_sets"]
    for label in ("paper", "tuned_dob"):
        row = next(ln for ln in lines if ln.startswith(f"| {label} |"))
        bound = s[label]["failure_bound"]
        assert bound == evaluate.failure_bound(s[label]["diverged"], N, 0.999)
        assert f"| {s[label]['diverged']}/{N} | <= {bound['upper']:.2g} (99.9%) |" in row
        assert f"{s[label]['rms_error']['mean'][0]:.4g}" in row


def test_compiled_once_for_every_chunk_and_gain_set(run):
    engine = run["engine"]
    assert run["summary"]["execution"]["chunks"] == math.ceil(N / CHUNK)
    assert len(run["summary"]["gain_sets"]) == 2
    assert engine.traces == 1


def test_interrupted_run_leaves_no_partial_files(run, tmp_path):
    cfg = config.load(run["cfg_path"])
    sets = evaluate.load_gain_sets([TUNED], "dob", include_paper=True)

    def stop(done, total, text):
        if done == 3:  # the second chunk: the table has rows by then
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        evaluate.evaluate(cfg, sets, tmp_path, engine=run["engine"], progress=stop)
    assert list(tmp_path.iterdir()) == []
    assert run["engine"].traces == 1  # the compiled programs were reused


def test_table_matches_an_unchunked_batch(run, reference):
    ref, scenarios = reference
    rows = run["rows"]
    assert len(rows) == 2 * N
    for label in ("paper", "tuned_dob"):
        mine = [r for r in rows if r["gain_set"] == label]
        assert [int(r["scenario"]) for r in mine] == list(range(N))
        m = ref[label]
        for i, r in enumerate(mine):
            assert float(r["M"]) == pytest.approx(float(scenarios.params.M[i]), rel=1e-9)
            assert float(r["offset_l"]) == pytest.approx(
                float(scenarios.initial_offset[i, 2]), rel=1e-9, abs=1e-12
            )
            assert int(r["diverged"]) == int(m.diverged[i])
            if m.diverged[i]:
                assert r["rms_error_phi"] == "" and r["diverged_at"] != ""
            else:
                for a, ax in enumerate(("phi", "l")):
                    assert float(r[f"rms_error_{ax}"]) == pytest.approx(
                        float(m.rms_error[i, a]), rel=1e-9
                    )
                    assert float(r[f"max_abs_error_{ax}"]) == pytest.approx(
                        float(m.max_abs_error[i, a]), rel=1e-9
                    )
                assert float(r["rms_control_u2"]) == pytest.approx(
                    float(m.rms_control[i, 1]), rel=1e-9
                )
                assert r["diverged_at"] == ""


def test_summary_statistics(run, reference):
    ref, _ = reference
    s = run["summary"]
    assert s["scenarios"] == N and s["controller"] == "dob"
    text = (run["out"] / "summary.json").read_text()
    assert "NaN" not in text and "Infinity" not in text
    for label, m in ref.items():
        g = s["gain_sets"][label]
        div = np.asarray(m.diverged)
        # the config's wide length offsets make some, not all, diverge (at t = 0)
        assert 0 < div.sum() < N
        assert g["n"] == N and g["diverged"] == int(div.sum())
        assert g["diverged_index"] == np.flatnonzero(div).tolist()
        ok = m.rms_error[~div]
        for key, fn in (
            ("mean", lambda v: np.mean(v, axis=0)),
            ("p50", lambda v: np.percentile(v, 50, axis=0)),
            ("p90", lambda v: np.percentile(v, 90, axis=0)),
            ("p99", lambda v: np.percentile(v, 99, axis=0)),
            ("max", lambda v: np.max(v, axis=0)),
        ):
            np.testing.assert_allclose(g["rms_error"][key], fn(ok), rtol=1e-12)
        np.testing.assert_allclose(
            g["rms_control"]["mean"], np.mean(m.rms_control[~div], axis=0), rtol=1e-12
        )
        w = g["worst"]
        assert w["diverged"] and w["index"] in g["diverged_index"]
        assert w["diverged_at"] == 0.0


def test_all_diverged_gives_null_statistics_not_nan():
    res = evaluate.Results(
        ["x"], [np.full((3, 2), 1e9)], [np.full(3, 1e9)], [np.ones(3, bool)], [np.zeros(3)],
        [{k: {"sum": np.zeros(2), "max": np.full(2, -np.inf), "count": np.zeros(2)}
          for k in evaluate.PER_AXIS[1:]}],
        {"M": np.arange(3.0)}, 3, 1, None, 0.0,
    )  # fmt: skip
    s = evaluate.summarise(res, [evaluate.GainSet("x", "x", None)])["x"]
    assert s["diverged"] == 3 and s["rms_error"] is None
    assert s["rms_control"]["mean"] == [None, None]
    json.dumps(s, allow_nan=False)
    table = evaluate.comparison_table({"gain_sets": {"x": s}})
    assert s["failure_bound"] == {"diverged": 3, "scenarios": 3, "confidence": 0.999, "upper": 1.0}
    assert "| x | 3/3 | <= 1 (99.9%) | n/a |" in table


def test_worst_scenario_is_resimulated_exactly(run):
    w = run["summary"]["gain_sets"]["tuned_dob"]["worst"]
    if w["diverged"]:
        assert w["check_weighted_rms_error"] is None
    else:
        assert w["check_weighted_rms_error"] == pytest.approx(w["weighted_rms_error"], rel=1e-9)


def test_influence_is_the_largest_rank_correlation(run):
    g = run["summary"]["gain_sets"]["tuned_dob"]["influence"]
    assert g["parameter"] in g["all"]
    assert abs(g["spearman"]) == max(abs(v) for v in g["all"].values())
    # fixed leaves (g, bias, unsampled offsets) are not candidates
    assert "g" not in g["all"] and "d_bias_phi" not in g["all"] and "offset_dphi" not in g["all"]


def test_spearman():
    x = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    assert evaluate.spearman(x, x**3) == pytest.approx(1.0)
    assert evaluate.spearman(x, -np.exp(x)) == pytest.approx(-1.0)
    y = np.array([2.0, 1.0, 4.0, 3.0, 5.0])
    assert evaluate.spearman(x, y) == pytest.approx(0.8)  # 1 - 6 * 4 / (5 * 24)
    assert evaluate.spearman(x, np.array([1.0, 1.0, 2.0, 2.0, 3.0])) == pytest.approx(
        0.9486832980505138
    )  # ties share their mean rank (scipy.stats.spearmanr's value)


def test_default_chunk():
    assert evaluate.default_chunk(10, 1) == 10
    assert evaluate.default_chunk(1024, 1) == 256
    assert evaluate.default_chunk(100_000, 1) == 6250
    assert evaluate.default_chunk(7, 2) == 8  # a multiple of the device count
    assert evaluate.default_chunk(100_001, 3) % 3 == 0


def test_one_device_and_two_devices_agree(run, two_devices):
    out, err = two_devices.communicate(timeout=600)
    assert two_devices.returncode == 0, err[-3000:]
    two = json.loads(out.strip().splitlines()[-1])
    one = run["summary"]
    assert len(one["execution"]["devices"]) == 1
    assert two["devices"] == 2 and two["chunk"] == TWO_DEVICE_CHUNK
    assert one["execution"]["chunk"] == CHUNK
    for label, a in one["gain_sets"].items():
        b = two["gain_sets"][label]
        assert a["n"] == b["n"] == N
        assert a["diverged_index"] == b["diverged_index"]
        assert a["influence"]["parameter"] == b["influence"]["parameter"]
        for key in ("rms_error", "weighted_rms_error", "rms_control", "max_abs_error"):
            for stat in a[key]:
                np.testing.assert_allclose(a[key][stat], b[key][stat], rtol=1e-12, atol=0)


# ----------------------------------------------------------------------------- noise


def test_measurement_noise_reaches_the_controller(run, reference):
    """The main run's config with noise on phi and l: one compiled program, which with zero
    deviations is exactly the main run's noise-free loop."""
    over = json.loads(json.dumps(CONFIG))
    over["evaluation"]["measurement_noise"] = {
        "phi": [0.0, 0.02],
        "l": {"low": 1e-3, "high": 1e-2, "log": True},
    }
    cfg = config.load(overrides=over)
    noise = config.noise_distribution(cfg)
    assert noise is not None and noise.std[1].high == 0.0
    engine = evaluate.make_engine(cfg)
    sets = evaluate.load_gain_sets([TUNED], "dob", include_paper=False)
    doc = evaluate.evaluate(cfg, sets, None, engine=engine)
    assert doc["measurement_noise"] is True and engine.traces == 1
    sc, (std, keys) = engine.chunk_scenarios(0)
    # the deviations are the documented draws (to rounding: jit may fuse exp/log)
    want = np.asarray(sample_noise_at(noise, engine.key, jnp.arange(CHUNK))[0])
    np.testing.assert_allclose(np.asarray(std), want, rtol=1e-15)
    assert np.all(want[:, 0] > 0) and np.all(want[:, 1] == 0) and np.all(want[:, 2] >= 1e-3)
    gains = engine.place(sets[0].gains)
    zeros = jax.device_put(np.zeros(std.shape), engine.batch)
    noisy = engine.metrics(gains, sc, (std, keys))
    clean = engine.metrics(gains, sc, (zeros, keys))
    ref = reference[0]["tuned_dob"]
    np.testing.assert_array_equal(clean["diverged"], ref.diverged[:CHUNK])
    np.testing.assert_array_equal(noisy["diverged"], ref.diverged[:CHUNK])
    ok = ~ref.diverged[:CHUNK]
    assert ok.any()
    np.testing.assert_allclose(clean["rms_error"][ok], ref.rms_error[:CHUNK][ok], rtol=1e-12)
    assert np.all(np.abs(noisy["rms_error"][ok] / clean["rms_error"][ok] - 1) > 1e-6)
    # and the summary is of the noisy loop
    s = doc["gain_sets"]["tuned_dob"]
    main = run["summary"]["gain_sets"]["tuned_dob"]
    assert s["diverged_index"] == main["diverged_index"]
    assert not np.allclose(s["rms_error"]["mean"], main["rms_error"]["mean"], rtol=1e-6)


def test_zero_noise_is_no_noise():
    assert config.noise_distribution(config.load()) is None
    cfg = config.load(overrides={"evaluation": {"measurement_noise": {"phi": [0.0, 0.0]}}})
    assert config.noise_distribution(cfg) is None


# ----------------------------------------------------------------------------- errors


def assert_one_line_error(capsys, rc, *words):
    assert rc == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("dobjax evaluate: error: "), err
    for w in words:
        assert w in lines[0], lines[0]


def _config(tmp_path, cfg):
    p = tmp_path / "cfg.json"
    p.write_text(json.dumps(cfg))
    return str(p)


@pytest.mark.parametrize(
    ("make_args", "words"),
    [
        (lambda t: ["--gains", str(t / "missing.json")], ("does not exist",)),
        (lambda t: ["--gains", _write(t, "bad.json", "{not json")], ("not valid JSON",)),
        (
            lambda t: ["--gains", _write(t, "other.json", json.dumps({"format": "x"}))],
            ("not a dobjax gain set",),
        ),
        (lambda t: ["--gains", TUNED, "--controller", "adaptive"], ("'dob'", "'adaptive'")),
        (
            lambda t: ["--gains", TUNED, "--config", _config(t, {"controller": "sliding_mode"})],
            ("'dob'", "'sliding_mode'"),
        ),
        (
            lambda t: ["--gains", TUNED, str(ROOT / "results" / "tuned_sliding_mode.json")],
            ("'sliding_mode'", "not for 'dob'"),
        ),
        (
            lambda t: [
                "--gains",
                TUNED,
                "--config",
                _config(t, {"distribution": {"params": {"k_f": [0.6, 0.3]}}}),
            ],
            ("distribution.params.k_f", "empty range"),
        ),
        (
            lambda t: [
                "--gains",
                TUNED,
                "--config",
                _config(t, {"evaluation": {"measurement_noise": {"l": [0.1, 0.01]}}}),
            ],
            ("evaluation.measurement_noise.l", "empty range"),
        ),
        (lambda t: ["--gains", TUNED, "--scenarios", "0"], ("--scenarios", "at least 1")),
        (lambda t: ["--gains", TUNED, "--scenarios", "-5"], ("--scenarios", "at least 1")),
        (
            lambda t: ["--gains", TUNED, "--config", _config(t, {"evaluation": {"scenarios": 0}})],
            ("evaluation.scenarios", "positive"),
        ),
        (lambda t: ["--gains", TUNED, "--chunk", "0"], ("--chunk",)),
        (lambda t: ["--gains", TUNED, "--memory-budget", "0"], ("--memory-budget",)),
    ],
)
def test_bad_input_is_a_one_line_error_without_output(tmp_path, capsys, make_args, words):
    out = tmp_path / "out"
    rc = cli.main(["evaluate", *make_args(tmp_path), "--out", str(out)])
    assert_one_line_error(capsys, rc, *words)
    assert not out.exists()


def test_out_is_a_file(tmp_path, capsys):
    f = tmp_path / "taken"
    f.write_text("x")
    rc = cli.main(["evaluate", "--gains", TUNED, "--out", str(f)])
    assert_one_line_error(capsys, rc, "not a folder")
    assert f.read_text() == "x"


def _write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return str(p)
