"""``dobjax bench`` and its baselines: each baseline agrees with dobjax (and a wrong one is
refused), and ``--quick`` writes every key of the document. No timing is asserted."""

import json

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import cli_env, run_cli

from dobjax import paper
from tuning import cli
from tuning.bench import agreement, cases, harness, workers
from tuning.bench import baselines as bl

pytestmark = pytest.mark.expensive

H, DT = 0.03, 1e-3  # 30 steps


@pytest.fixture(scope="module")
def case():
    sc = cases.make_batch(3)
    _, gains, _ = cases.dob_setup()
    x_ref, est_ref = agreement.reference_trajectory(sc, H, DT)
    return sc, gains, x_ref, est_ref


def test_batch_scenarios_differ_within_the_spread():
    sc = cases.make_batch(64)
    M = np.asarray(sc.params.M)
    true_M = float(paper.TRUE_PARAMS.M)
    assert M.shape == (64,) and np.unique(M).size == 64
    assert np.all(np.abs(M / true_M - 1.0) <= cases.SPREAD)
    assert np.all(np.asarray(sc.params.g) == float(paper.TRUE_PARAMS.g))
    assert np.asarray(sc.disturbance.amplitude).shape == (64, 2, 2)


def test_numpy_baseline_agrees_with_dobjax(case):
    sc, gains, x_ref, est_ref = case
    data = bl.loop_data(sc, gains, paper.NOMINAL_PARAMS)
    y = bl.numpy_rk4(data, horizon=H, dt=DT, record=True)
    assert y.shape == (bl.STATE_SIZE, round(H / DT) + 1, 3)
    agree = agreement.check_agreement("numpy", y, data, x_ref, est_ref, horizon=H)
    assert agree["max_scaled_state_diff"] < 1e-12
    assert agree["max_scaled_estimate_diff"] < 1e-12
    final = bl.numpy_rk4(data, horizon=H, dt=DT)
    np.testing.assert_array_equal(final, y[:, -1])


def test_solve_ivp_baseline_agrees_with_dobjax(case):
    sc, gains, x_ref, est_ref = case
    data = bl.select(bl.loop_data(sc, gains, paper.NOMINAL_PARAMS), slice(1, 2))
    y, nfev = bl.solve_ivp_dop853(data, horizon=H, dt=DT)
    assert nfev > 0
    agree = agreement.check_agreement(
        "solve_ivp", y, data, x_ref[..., 1:2], est_ref[..., 1:2], horizon=H
    )
    assert agree["max_scaled_state_diff"] < agreement.AGREEMENT_TOL


def test_diffrax_baseline_agrees_with_dobjax(case):
    """diffrax is in the test extra (optional for the bench itself)."""
    sc, gains, x_ref, est_ref = case
    data = bl.loop_data(sc, gains, paper.NOMINAL_PARAMS)
    import jax

    y = bl.diffrax_rk4(horizon=H, dt=DT, record=True)(jax.tree.map(jnp.asarray, data))
    agree = agreement.check_agreement("diffrax", y, data, x_ref, est_ref, horizon=H)
    assert agree["max_scaled_state_diff"] < 1e-12


def test_a_wrong_baseline_is_refused(case):
    """The same numpy loop on a controller designed on another model (a 1% heavier nominal
    mass) drifts from dobjax's trajectory, and the check refuses its timing."""
    sc, gains, x_ref, est_ref = case
    wrong = paper.NOMINAL_PARAMS._replace(M=1.01 * paper.NOMINAL_PARAMS.M)
    data = bl.loop_data(sc, gains, wrong)
    y = bl.numpy_rk4(data, horizon=H, dt=DT, record=True)
    with pytest.raises(agreement.BaselineMismatchError, match="numpy baseline disagrees"):
        agreement.check_agreement("numpy", y, data, x_ref, est_ref, horizon=H)


def test_agreement_scales_each_component():
    b = np.ones((2, 5, 1))
    b[1] *= 1000.0
    a = b.copy()
    a[1, 3, 0] += 1.0  # 1e-3 of component 1's scale
    assert bl.agreement(a, b) == pytest.approx(1e-3)
    with pytest.raises(ValueError, match="shapes differ"):
        bl.agreement(a[:, :4], b)


def test_bench_out_is_a_folder_is_a_one_line_error(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("DOBJAX_CACHE_DIR", "")  # no persistent cache in the test process
    assert cli.main(["bench", "--quick", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("dobjax bench: error: --out")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow  # compiles the benchmark's split gradient (15 s)
def test_grad_split_gives_the_gradient_of_value_and_grad():
    # the forward pass and the pullback jitted apart give value_and_grad's gradient bit for bit
    r = workers._worker_grad_split({"batch": 2, "horizon": 0.01, "dt": DT, "min_time_s": 0.0})
    assert r["same_gradient"] and r["checkpoint_policy"] == "steps"
    assert np.isfinite(r["value"]) and r["value"] > 0
    for key in ("value_and_grad_s", "forward_pass_s", "backward_pass_s"):
        assert r["ratios"][key] == r[key] / r["cost_s"] > 0


@pytest.mark.slow
def test_bench_quick_writes_every_key(tmp_path):
    out = tmp_path / "sub" / "bench.json"
    env = cli_env(DOBJAX_CACHE_DIR=tmp_path / "cache")
    proc = run_cli("bench", "--quick", "--out", out, cwd=tmp_path, env=env, timeout=None)
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(out.read_text())
    assert not [p for p in out.parent.iterdir() if p.name.endswith(".tmp")]
    m = doc["machine"]
    for key in ("cpu_model", "cpu_cores", "jax_version", "backend", "device_kind"):
        assert m[key], key
    impls = {r["impl"] for r in doc["forward"]}
    assert {"dobjax", "numpy", "solve_ivp", "diffrax"} <= impls
    for r in doc["forward"]:
        assert r["dtype"] in ("float64", "float32")
        assert r["scenario_steps_per_s"] > 0 and r["batch"] >= 1
    assert {r["dtype"] for r in doc["forward"] if r["impl"] == "dobjax"} == {"float64", "float32"}
    ours = [r for r in doc["forward"] if r["impl"] == "dobjax" and r["dtype"] == "float64"]
    for output in cases.OUTPUTS:
        assert sorted(r["batch"] for r in ours if r["output"] == output) == sorted(
            harness.SIZES[True]["batches"]
        )
    for name in ("numpy", "solve_ivp", "diffrax"):
        assert doc["agreement"][name]["max_scaled_state_diff"] <= agreement.AGREEMENT_TOL
    assert [r["batch"] for r in doc["grad_ratio"]] == list(harness.SIZES[True]["batches"])
    assert all(r["ratio"] > 0 for r in doc["grad_ratio"])
    # the ratio is to the cost itself (the same function's value), the summary's beside it
    assert all(r["ratio"] == r["grad_seconds"] / r["cost_seconds"] > 0 for r in doc["grad_ratio"])
    assert all(r["ratio_to_summary"] > 0 for r in doc["grad_ratio"])
    memory_cases = {(r["horizon_s"], r["checkpointed"]) for r in doc["memory"]}
    horizons = harness.SIZES[True]["memory_horizons"]
    assert memory_cases == {(h, c) for h in horizons for c in (True, False)}
    for r in doc["memory"]:
        assert r["batch"] == harness.SIZES[True]["memory_batch"]
        assert r["peak_bytes"] >= 0 and r["xla_estimate_bytes"] > 0
    keys = {"rollout_cold", "rollout_warm", "tune_step_cold", "tune_step_warm"}
    assert set(doc["compile_s"]) == keys and all(v >= 0 for v in doc["compile_s"].values())
    assert doc["compile_detail"]["tune_step_cold"]["cache_files"] > 0
    assert 0 <= doc["float32"]["rms_error_max_rel_dev"] < 1e-3
    assert "| batch | dobjax end state (e) | dobjax summary |" in proc.stdout
    assert str(out) in proc.stdout
    assert any((tmp_path / "cache").rglob("*")), "the command line's compilation cache is off"
