"""Tests of the worst-case search (tuning/worstcase.py, ``dobjax evaluate --worst-case K``) and
of the distribution's box in unit coordinates (dobjax.sampling: Unit, scenario_at, unit_of,
inside).

Every rollout here is short (0.2-0.3 s); the tests that compile a gradient through a rollout or
run the command are marked expensive.
"""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import ROOT

from dobjax import paper, sampling
from dobjax.plant import ArmParams
from dobjax.sampling import Range, ScenarioDistribution, fixed
from tuning import cli, config, registry, worstcase
from tuning.problem import Problem

TUNED = ROOT / "results" / "tuned_dob.json"


def leaves(tree):
    return [np.asarray(v) for v in jax.tree.leaves(tree)]


def assert_trees_close(a, b, rtol=1e-12):
    la, lb = leaves(a), leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb, strict=True):
        assert x.shape == y.shape
        np.testing.assert_allclose(x, y, rtol=rtol, atol=1e-300)


def custom_distribution():
    """Every kind of range (uniform, log-uniform, fixed), a bias and initial offsets."""
    return ScenarioDistribution(
        centre=paper.scenario(),
        params=ArmParams(
            M=Range(1.0, 2.0), alpha_m=Range(0.1, 10.0, True), alpha_s=Range(0.5, 1.5),
            alpha_f=fixed(0.45), k_m=Range(0.2, 0.6, True), k_s=Range(0.65, 1.05),
            k_f=Range(0.3, 0.6), g=fixed(9.81),
        ),
        amplitude_scale=Range(0.5, 1.5), frequency_scale=Range(0.8, 1.2, True),
        phase=Range(0.0, 2 * math.pi), bias=Range(-5.0, 3.0),
        initial_offset=(Range(-0.1, 0.1), fixed(0.0), Range(-0.05, 0.02), fixed(0.0)),
    )  # fmt: skip


DISTRIBUTIONS = {
    "default": lambda: config.distribution(config.load()),
    "custom": custom_distribution,
}


# ----------------------------------------------------------------------------- the box


@pytest.mark.expensive  # compiles the box maps of both distributions (2 to 6 s)
@pytest.mark.parametrize("name", sorted(DISTRIBUTIONS))
def test_unit_of_inverts_scenario_at_on_sampled_scenarios(name):
    dist = DISTRIBUTIONS[name]()
    batch = sampling.sample_scenarios_at(dist, jax.random.PRNGKey(7), jnp.arange(6))
    units = jax.vmap(lambda s: sampling.unit_of(dist, s))(batch)
    for v in leaves(units):
        assert np.all(v >= 0.0) and np.all(v <= 1.0)
    back = jax.vmap(lambda u: sampling.scenario_at(dist, u))(units)
    assert_trees_close(back, batch, rtol=1e-12)
    assert bool(jnp.all(jax.vmap(lambda s: sampling.inside(dist, s))(batch)))


@pytest.mark.expensive  # compiles the draws of both distributions (2 s)
@pytest.mark.parametrize("name", sorted(DISTRIBUTIONS))
def test_draws_are_scenario_at_of_the_uniform_draws(name):
    dist = DISTRIBUTIONS[name]()
    key = jax.random.PRNGKey(11)
    draws = sampling.sample_scenarios(dist, key, 5)
    u = sampling.sample_units(dist, key, 5)
    assert_trees_close(jax.vmap(lambda x: sampling.scenario_at(dist, x))(u), draws, rtol=1e-12)


def test_fixed_ranges_have_no_freedom_and_the_bounds_are_inside():
    dist = custom_distribution()
    free = sampling.free(dist)
    assert not bool(free.params.alpha_f) and not bool(free.params.g) and bool(free.params.M)
    assert np.asarray(free.initial_offset).tolist() == [True, False, True, False]
    lo = sampling.unit_shape(dist)
    hi = jax.tree.map(jnp.ones_like, lo)
    # a fixed coordinate is ignored: the lower corner with alpha_f's and g's at 1 is the same
    moved = lo._replace(params=lo.params._replace(alpha_f=1.0, g=0.7))
    assert_trees_close(sampling.scenario_at(dist, moved), sampling.scenario_at(dist, lo), 0)
    g = jax.grad(lambda u: sampling.scenario_at(dist, u).params.alpha_f)(lo)
    assert float(g.params.alpha_f) == 0.0
    for corner in (lo, hi):
        s = sampling.scenario_at(dist, corner)
        assert bool(sampling.inside(dist, s))
        u = sampling.unit_of(dist, s)
        assert_trees_close(sampling.scenario_at(dist, u), s, rtol=1e-12)
    s = sampling.scenario_at(dist, hi)
    assert float(s.params.M) == 2.0 and float(s.disturbance.bias[0]) == 3.0


def test_outside_the_box_is_not_inside():
    dist = custom_distribution()
    mid = jax.tree.map(lambda a: a + 0.5, sampling.unit_shape(dist))
    s = sampling.scenario_at(dist, mid)
    assert bool(sampling.inside(dist, s))
    beyond = mid._replace(amplitude_scale=mid.amplitude_scale.at[1, 0].set(1.01))
    assert not bool(sampling.inside(dist, sampling.scenario_at(dist, beyond)))
    below = mid._replace(params=mid.params._replace(k_m=-0.01))
    assert not bool(sampling.inside(dist, sampling.scenario_at(dist, below)))
    fixed_moved = s._replace(params=s.params._replace(g=9.8))
    assert not bool(sampling.inside(dist, fixed_moved))
    ref = s.reference._replace(amplitude=jnp.asarray(s.reference.amplitude) * 1.1)
    assert not bool(sampling.inside(dist, s._replace(reference=ref)))


# ----------------------------------------------------------------------------- the ascent


def paper_gains(controller):
    return jax.tree.map(
        lambda v: jnp.asarray(np.asarray(v, float)), registry.paper_gains(controller, "arm")
    )


def only(horizon=0.2, **distribution):
    """A short computed-torque job on the paper's true plant with no sinusoidal disturbance,
    everything fixed but what ``distribution`` gives."""
    P = paper.TRUE_PARAMS
    dist = {
        "params": {f: float(getattr(P, f)) for f in P._fields},
        "amplitude_scale": 0.0, "frequency_scale": 1.0, "phase": 0.0, "bias": 0.0,
        **distribution,
    }  # fmt: skip
    over = {"controller": "computed_torque", "simulation": {"horizon": horizon},
            "distribution": dist}  # fmt: skip
    return Problem.of(config.load(None, over))


@pytest.mark.expensive
def test_ascent_ends_at_the_known_worst_corner_of_the_bias():
    """Only the bias varies, in [-20, 20] per axis, over 0.3 s. The cost is monotone in each
    bias over the whole range: computed torque through the nominal model leaves a model-mismatch
    error (the true plant is heavier) that a negative bias adds to on both axes. So the worst
    point of the box is its (-20, -20) corner; the grid checks that premise, and the ascent must end
    exactly there."""
    problem = only(0.3, bias=[-20.0, 20.0])
    gains = paper_gains("computed_torque")
    lo = sampling.unit_shape(problem.dist)
    grid = np.linspace(0.0, 1.0, 3)
    points = [lo._replace(bias=jnp.asarray([a, b])) for a in grid for b in grid]
    scenarios = [sampling.scenario_at(problem.dist, u) for u in points]
    J = np.array([c for c, _, _ in worstcase.costs_of(problem, [gains] * 9, scenarios,
                                                      [None] * 9)]).reshape(3, 3)  # fmt: skip
    assert np.all(np.diff(J, axis=0) < 0) and np.all(np.diff(J, axis=1) < 0)  # the premise
    start = lo._replace(bias=jnp.asarray([0.6, 0.35]))
    (a,) = worstcase.ascend(problem, [gains], [start], [None])
    assert a.stopped == "budget" and a.steps == worstcase.STEPS and not a.diverged
    assert np.asarray(a.u.bias).tolist() == [0.0, 0.0]  # the corner, clipped onto the bound
    # every fixed coordinate stayed where it started
    for x, y in zip(leaves(a.u._replace(bias=start.bias)), leaves(start), strict=True):
        np.testing.assert_array_equal(x, y)
    assert a.cost == pytest.approx(J[0, 0], rel=1e-12)
    assert a.cost == max(a.history) and a.history[0] < J[1, 0] < a.cost
    assert len(a.history) == worstcase.STEPS + 1


@pytest.mark.expensive
def test_a_diverging_step_is_the_worst_and_ends_the_ascent():
    """The arm's initial length offset in [-1.2, 0]: from -0.36 m (unit 0.7) the cost grows as
    the offset does (on a grid when this test was written: 0.035 at -0.36 m, 0.79 at -0.96 m),
    and past -0.999 m the arm starts below the simulation's 1 mm and diverges at t = 0."""
    problem = only(initial_offset={"l": [-1.2, 0.0]})
    start = sampling.unit_shape(problem.dist)
    start = start._replace(initial_offset=start.initial_offset.at[2].set(0.7))
    (a,) = worstcase.ascend(problem, [paper_gains("computed_torque")], [start], [None])
    assert a.diverged and a.stopped == "diverged" and a.steps < worstcase.STEPS
    assert a.cost == problem.penalty == a.history[-1]
    assert math.isfinite(a.diverged_at) and 0.0 <= a.diverged_at <= problem.rollout.horizon
    assert all(c < problem.penalty for c in a.history[:-1])  # nothing averaged in
    assert float(a.u.initial_offset[2]) < 1 - 0.999 / 1.2
    assert a.diverged_at == 0.0


def test_starts_are_the_costliest_divergences_first():
    cost = np.array([1.0, 5.0, 3.0, 7.0, 2.0])
    div = np.array([False, False, True, False, True])
    at = np.array([np.inf, np.inf, 0.5, np.inf, 0.2])
    assert worstcase.starts_of(cost, div, at, 10.0, 3) == [4, 2, 3]
    assert worstcase.starts_of(cost, div * False, at, 10.0, 2) == [3, 1]


# ----------------------------------------------------------------------------- the command


CONFIG = {
    "simulation": {"horizon": 0.2},
    "evaluation": {"scenarios": 4, "measurement_noise": {"phi": [1e-5, 1e-4]}},
}


def strict_json(path):
    def refuse(name):
        raise AssertionError(f"non-standard JSON constant {name}")

    return json.loads(path.read_text(), parse_constant=refuse)


@pytest.fixture(scope="module")
def command(tmp_path_factory):
    """``dobjax evaluate --worst-case 2`` in-process on a 0.2 s, 4-scenario job with encoder
    noise, the ascent cut to 4 steps."""
    tmp = tmp_path_factory.mktemp("worst")
    cfg = tmp / "config.json"
    cfg.write_text(json.dumps(CONFIG))
    out = tmp / "out"
    mp = pytest.MonkeyPatch()
    mp.setattr(worstcase, "STEPS", 4)
    try:
        rc = cli.main(["evaluate", "--gains", str(TUNED), "--config", str(cfg), "--no-paper",
                       "--worst-case", "2", "--out", str(out)])  # fmt: skip
    finally:
        mp.undo()
    return rc, out, config.load(cfg)


@pytest.mark.expensive
@pytest.mark.slow  # the whole command (its fixture: a minute): in .ci/run's -m slow step
def test_command_writes_worst_case_json_with_the_documented_keys(command):
    rc, out, _ = command
    assert rc == 0
    assert (out / "fig_worst_case.png").stat().st_size > 0
    doc = strict_json(out / "worst_case.json")
    assert doc["format"] == worstcase.FORMAT and doc["worst_case"] == 2
    assert doc["measurement_noise"] is True and doc["method"]["steps"] == 4
    (label,) = doc["gain_sets"]
    g = doc["gain_sets"][label]
    s, f = g["sampled_worst"], g["found"]
    assert set(s) >= {"index", "cost", "diverged", "scenario"}
    assert set(f) >= {"cost", "scenario", "inside", "history", "ratio", "start_index"}
    assert f["inside"] is True and f["diverged"] is False and len(f["history"]) == 5
    assert len(g["starts"]) == 2 and s["index"] == g["starts"][0]["index"]
    # the ascent starts at the sampled worst, re-simulated (the same J as the evaluation's)
    assert f["history"][0] == pytest.approx(s["cost"], rel=1e-9) or f["start_index"] != s["index"]
    assert g["starts"][0]["start_cost"] == pytest.approx(s["cost"], rel=1e-9)
    assert f["cost"] >= s["cost"] and f["ratio"] == pytest.approx(f["cost"] / s["cost"])
    summary = strict_json(out / "summary.json")
    assert "worst_case" not in summary  # the summary is unchanged
    # the sampled worst is the evaluation's costliest scenario: J = weighted RMS error squared
    worst = summary["gain_sets"][label]["worst"]
    assert worst["index"] == s["index"]
    assert s["cost"] == pytest.approx(worst["weighted_rms_error"] ** 2, rel=1e-12)
    sc = s["scenario"]
    assert set(sc) == {"params", "reference", "disturbance", "initial_offset", "noise"}
    assert len(sc["noise"]["key"]) == 2 and sc["noise"]["std"][0] > 0


@pytest.mark.expensive
@pytest.mark.slow  # the whole command (its fixture: a minute): in .ci/run's -m slow step
def test_the_file_rebuilds_the_scenarios_and_their_costs(command):
    """Re-simulated from worst_case.json alone, the found worst case and the sampled worst give
    the file's costs (the noise draw rebuilt too)."""
    _, out, cfg = command
    doc = strict_json(out / "worst_case.json")
    problem = Problem.of(cfg)
    from tuning import gainset

    gains = jax.tree.map(lambda v: jnp.asarray(np.asarray(v, float)), gainset.read(TUNED)[2])
    for g in doc["gain_sets"].values():
        for which in ("found", "sampled_worst"):
            sc, nz = worstcase.scenario_from_entry(g[which]["scenario"], doc["plant"])
            assert nz is not None
            J, div, _ = worstcase.cost_of(problem, gains, sc, nz)
            assert not div
            assert pytest.approx(g[which]["cost"], rel=1e-9) == J
        sc, _ = worstcase.scenario_from_entry(g["found"]["scenario"], doc["plant"])
        assert bool(sampling.inside(problem.dist, sc))


@pytest.mark.parametrize("k", ["0", "-1", "5"])
def test_bad_worst_case_is_a_one_line_error_and_writes_nothing(tmp_path, capsys, k):
    cfg = tmp_path / "config.json"
    cfg.write_text(json.dumps(CONFIG))
    out = tmp_path / "out"
    rc = cli.main(["evaluate", "--gains", str(TUNED), "--config", str(cfg),
                   f"--worst-case={k}", "--out", str(out)])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 2 and "--worst-case" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


# ----------------------------------------------------------------------------- every task and plant

WAYPOINT_TASK = {
    "reference": {"kind": "waypoints", "times": [0.0, 0.1, 0.25],
                  "positions": [[-0.8, 1.2], [-0.7, 1.1], [-0.8, 1.2]]},
    "disturbance": [{"kind": "steps", "times": [0.05, 0.12], "values": [[1.0, 0.5], [-0.5, 0.2]]},
                    {"kind": "ramps", "start": [0.02], "end": [0.2], "values": [[0.3, -0.3]]}],
}  # fmt: skip


def _samples(tmp_path, name, rows):
    path = tmp_path / name
    path.write_text("t,a,b\n" + "".join(",".join(repr(float(v)) for v in r) + "\n" for r in rows))
    return str(path)


def _task_configs(tmp_path):
    """A config of every task kind (the sinusoid, waypoints, samples; steps, ramps, a trace)
    on every shipped plant kind (the arm, the two-link arm, a URDF robot)."""
    t = np.linspace(0.0, 0.3, 7)
    ref = _samples(tmp_path, "ref.csv", [(x, 3.0 + 0.2 * x, 1.0 + 0.1 * x) for x in t])
    trace = _samples(tmp_path, "trace.csv", [(x, np.sin(x), np.cos(x)) for x in t])
    return {
        "arm sinusoid": {"simulation": {"horizon": 0.3}},
        "arm samples and trace": {
            "simulation": {"horizon": 0.3},
            "task": {
                "reference": {"kind": "samples", "file": ref},
                "disturbance": {"kind": "samples", "file": trace},
            },
        },
        "two_link waypoints, steps, ramps, jittered": {
            "plant": "two_link",
            "simulation": {"horizon": 0.3},
            "task": WAYPOINT_TASK,
            "distribution": {
                "task": {
                    "waypoint_time": [-0.01, 0.01],
                    "step_time": [-0.01, 0.01],
                    "waypoint_position": [-0.02, 0.02],
                    "step_value_scale": [0.5, 1.5],
                }
            },
        },
        "urdf planar3": {
            "plant": {"urdf": str(ROOT / "robots" / "planar3.urdf")},
            "simulation": {"horizon": 0.3},
        },
    }


def _round_trip(sc, plant):
    entry = json.loads(json.dumps(worstcase.scenario_entry(sc)))
    back, noise = worstcase.scenario_from_entry(entry, plant)
    assert noise is None
    assert jax.tree.structure(back) == jax.tree.structure(sc)
    for a, b in zip(leaves(sc), leaves(back), strict=True):
        np.testing.assert_array_equal(a, b)
    assert worstcase.scenario_entry(back) == entry
    return entry


def test_a_waypoint_task_with_steps_and_ramps_goes_through_its_entry(tmp_path):
    """The regression of issue 35: the search's JSON entry only knew the sinusoid ('Piecewise'
    object has no attribute 'offset')."""
    cfg = config.load(None, _task_configs(tmp_path)["two_link waypoints, steps, ramps, jittered"])
    entry = _round_trip(config.distribution(cfg).centre, "two_link")
    assert entry["reference"]["kind"] == "piecewise"
    assert [t["kind"] for t in entry["disturbance"]["terms"]] == ["steps", "ramps"]


@pytest.mark.slow  # three plants, a URDF robot among them (15 s)
@pytest.mark.expensive  # samples scenarios (a compile per distribution) and reads a URDF robot
def test_scenario_entries_rebuild_every_task_kind_on_every_plant_exactly(tmp_path):
    """worst_case.json's scenarios (sampled, jittered, and as the box's ascent makes them) go
    through JSON and back bit for bit: a piecewise reference and the disturbance terms too
    (the search crashed on a waypoint task: 'Piecewise' object has no attribute 'offset')."""
    for _name, over in _task_configs(tmp_path).items():
        cfg = config.load(None, over)
        dist = config.distribution(cfg)
        batch = sampling.sample_scenarios_at(dist, jax.random.PRNGKey(5), jnp.arange(2))
        one = jax.tree.map(lambda a: a[1], batch)
        boxed = sampling.scenario_at(dist, sampling.unit_of(dist, one))
        for sc in (one, boxed):
            _round_trip(sc, cfg.to_dict()["plant"])


@pytest.mark.expensive
@pytest.mark.slow  # the whole command on the two-link arm: in .ci/run's -m slow step
def test_the_command_on_a_waypoint_task_with_steps_and_ramps(tmp_path, monkeypatch, capsys):
    """``dobjax evaluate --worst-case 1`` on the gains tuned for pick and place, on a short
    waypoint task with steps and ramps: it runs, and the found scenario, rebuilt from the file,
    keeps the task and costs what the file says."""
    cfg_path = tmp_path / "task.json"
    cfg_path.write_text(
        json.dumps(
            {
                **_task_configs(tmp_path)["two_link waypoints, steps, ramps, jittered"],
                "evaluation": {"scenarios": 2},
            }
        )
    )
    gains = ROOT / "results" / "tuned_pick_and_place.json"
    monkeypatch.setattr(worstcase, "STEPS", 2)
    out = tmp_path / "out"
    rc = cli.main(["evaluate", "--gains", str(gains), "--config", str(cfg_path), "--no-paper",
                   "--worst-case", "1", "--out", str(out)])  # fmt: skip
    assert rc == 0, capsys.readouterr().err
    doc = strict_json(out / "worst_case.json")
    (g,) = doc["gain_sets"].values()
    entry = g["found"]["scenario"]
    assert entry["reference"]["kind"] == "piecewise"
    assert [t["kind"] for t in entry["disturbance"]["terms"]] == ["steps", "ramps"]
    cfg = config.load(cfg_path)
    sc, _ = worstcase.scenario_from_entry(entry, doc["plant"])
    from tuning import gainset

    J, div, _ = worstcase.cost_of(Problem.of(cfg), gainset.read(gains)[2], sc)
    assert not div and pytest.approx(g["found"]["cost"], rel=1e-9) == J
