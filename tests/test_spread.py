"""The tuning step on two CPU devices (``tuning.sharding.spread_batch``), in a subprocess
that forces them: its cost and gradient, and the held-out report's metrics, are those of one
device, the rollouts do run on both, and the exported step (``tuning.programs``) loads, runs
and feeds its state back without a second compile."""

import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from helpers import ROOT, cli_env

# processes of their own, tens of seconds each to start: CI runs them in its slow step
pytestmark = [pytest.mark.expensive, pytest.mark.slow]

SCRIPT = textwrap.dedent(
    """
    import json, logging, sys
    import jax, numpy as np
    jax.config.update("jax_enable_x64", True)
    from tuning import config, programs
    from tuning.methods import adam as optimise
    from tuning import problem as problems
    from tuning.problem import Problem
    from tuning import parameterisation as pz

    cfg = config.load(None, {"simulation": {"horizon": 0.05, "dt": 0.001},
                             "training": {"batch": 4}})
    obj = Problem.of(cfg)
    z0 = obj.param.from_gains(pz.paper_gains("dob"))
    train = obj.sample(jax.random.PRNGKey(0))
    out = {"devices": jax.device_count()}

    def value_and_grad():
        (v, info), g = jax.jit(jax.value_and_grad(obj.batch_loss, has_aux=True))(z0, train)
        return float(v), np.concatenate([np.ravel(x) for x in jax.tree.leaves(g)]), info

    v2, g2, info = value_and_grad()
    out["per_scenario_devices"] = len(info.per_scenario.sharding.device_set)
    real = problems.spread_batch
    problems.spread_batch = lambda tree: tree  # the same program on one device
    v1, g1, _ = value_and_grad()
    problems.spread_batch = real
    out["value"] = [v2, v1]
    out["grad_rel"] = float(np.max(np.abs(g2 - g1)) / np.max(np.abs(g1)))

    # the held-out report's batch (Problem.metrics) is spread too: the same numbers
    gains = obj.param.to_gains(z0)
    spread = obj._outcomes()(gains, train, None)
    out["metrics_devices"] = len(spread["rms_error"].sharding.device_set)
    problems.spread_batch = lambda tree: tree
    problems._batch_outcomes.cache_clear()
    single = obj._outcomes()(gains, train, None)
    problems.spread_batch = real
    problems._batch_outcomes.cache_clear()
    out["metrics_rel"] = max(
        float(np.max(np.abs(np.asarray(spread[k], float) - np.asarray(single[k], float))
                     / np.maximum(np.abs(np.asarray(single[k], float)), 1e-300)))
        for k in ("rms_error", "rms_control", "control_variation_per_s", "cost")
    )

    optimizer = optimise.make_optimizer(cfg.optimizer)
    state = optimise.init_state(z0, optimizer)
    step = optimise.make_step(obj, optimizer, train, constraints=cfg.constraints)
    key = {"program": "spread test"}
    compiles = []
    handler = logging.Handler()
    handler.emit = lambda r: "Compiling" in r.getMessage() and compiles.append(r.getMessage())
    logging.getLogger("jax").addHandler(handler)
    states = []
    for _ in range(2):  # exported by the first, loaded from the file by the second
        run = programs.cached_jit(step, (state,), key=key, folder=sys.argv[1],
                                  compiler_options=programs.quick_compile_options())
        s = state
        with jax.log_compiles(True):
            s, _ = run(s)
            first = len(compiles)
            for _ in range(2):
                s, _ = run(s)
        states.append(s)
        out.setdefault("compiles_after_first", []).append(len(compiles) - first)
        out.setdefault("compiles_at_first", []).append(first)
        compiles.clear()
    a, b = (np.concatenate([np.ravel(x) for x in jax.tree.leaves(s.z)]) for s in states)
    out["loaded_equals_exported"] = bool(np.array_equal(a, b))
    out["step_devices"] = len(jax.tree.leaves(states[0].z)[0].sharding.device_set)
    mixed = jax.jit(problems.spread_batch)({"a": np.ones((4, 3)), "s": np.ones(())})
    out["mixed_devices"] = [len(mixed[k].sharding.device_set) for k in ("a", "s")]
    print("RESULT " + json.dumps(out))
    """
)


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    folder = tmp_path_factory.mktemp("programs")
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(folder)],
        capture_output=True, text=True, cwd=ROOT, env=cli_env(devices=2), timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = [s for s in proc.stdout.splitlines() if s.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT ") :])


def test_the_rollouts_run_on_both_devices(result):
    assert result["devices"] == 2
    assert result["per_scenario_devices"] == 2


def test_a_leaf_without_the_batch_axis_is_left_alone(result):
    assert result["mixed_devices"][0] == 2  # the (4, 3) leaf is spread
    assert result["mixed_devices"][1] >= 1  # the scalar is accepted, wherever XLA puts it


def test_the_report_s_batch_runs_on_both_devices_with_one_device_s_numbers(result):
    assert result["metrics_devices"] == 2
    assert result["metrics_rel"] < 1e-13


def test_cost_and_gradient_are_those_of_one_device(result):
    v2, v1 = result["value"]
    np.testing.assert_allclose(v2, v1, rtol=1e-13)
    assert result["grad_rel"] < 1e-12


def test_the_exported_two_device_step_loads_and_compiles_once(result):
    assert result["step_devices"] == 2
    assert result["compiles_at_first"][0] > 0  # the log is seen
    assert result["compiles_after_first"] == [0, 0]
    assert result["loaded_equals_exported"]
