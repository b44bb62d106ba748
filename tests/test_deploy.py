"""Sampled-data control, actuator saturation and training noise (docs/deployment.md).

The sampled-data loop of :mod:`dobjax.simulation` (``control_period``): the input is held
between samples (ZOH), a period of one step ``dt`` agrees with the continuous-time loop to first
order in ``dt`` (the order of the hold and of the forward-Euler update of the controller state),
the saturation bound is never exceeded, gradients through the hold and the saturation match
central finite differences, its summary agrees with the metrics of its trajectory, and the
measurement noise of training is a function of the seed alone.
"""

import threading

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import SETUPS

from dobjax import controllers as ctl
from dobjax import paper, simulation
from dobjax.controllers import make_dob_gains
from dobjax.metrics import compute_metrics, from_summary
from dobjax.scenario import Disturbance, MeasurementNoise
from tuning import config
from tuning.config import ConfigError
from tuning.objective import NoisyBatch
from tuning.problem import Problem

pytestmark = pytest.mark.expensive

CONTROLLER = SETUPS["dob"].controller
GAINS = SETUPS["dob"].gains
SCENARIO = paper.scenario()
LIMIT = np.array([300.0, 300.0])  # the paper's gains exceed it in their first 0.2 s


def _rollout(horizon, dt, **kw):
    return jax.jit(
        lambda g: simulation.rollout(CONTROLLER, g, SCENARIO, horizon=horizon, dt=dt, **kw)
    )(GAINS)


def test_zero_order_hold_is_piecewise_constant_on_the_sample_grid():
    m, dt = 3, 1e-3
    tr = _rollout(0.3, dt, control_period=m * dt)
    u = np.asarray(tr.u)[:-1].reshape(-1, m, 2)  # 100 periods of 3 steps
    assert np.all(u == u[:, :1, :]), "u changes inside a period"
    jumps = np.abs(np.diff(u[:, 0, :], axis=0))
    assert np.all(jumps.max(axis=1) > 0), "u must change at every sample instant"
    assert np.all(np.asarray(tr.u_dot) == 0.0)
    assert not bool(tr.diverged)
    end = jax.jit(
        lambda g: simulation.rollout_final(
            CONTROLLER, g, SCENARIO, horizon=0.3, dt=dt, control_period=m * dt
        )
    )(GAINS)
    np.testing.assert_array_equal(np.asarray(end.x), np.asarray(tr.x[-1]))


def test_one_period_delay_applies_each_command_one_period_later():
    m, dt = 2, 1e-3
    late = _rollout(0.1, dt, control_period=m * dt, control_delay=1)
    now = _rollout(0.1, dt, control_period=m * dt)
    u_late, u_now = np.asarray(late.u), np.asarray(now.u)
    assert np.all(u_late[:m] == 0.0)  # nothing computed before the first sample
    # the first command is computed from the same initial state either way
    np.testing.assert_array_equal(u_late[m], u_now[0])


def test_period_of_one_step_agrees_with_the_continuous_loop_to_first_order():
    """Max state difference of the sampled loop (period = dt) and the continuous one, 0.3 s:
    the ZOH and the forward-Euler controller update are first order, so halving dt halves it."""
    diffs = []
    for dt in (1e-3, 5e-4, 2.5e-4):
        cont = _rollout(0.3, dt)
        samp = _rollout(0.3, dt, control_period=dt)
        diffs.append(float(jnp.max(jnp.abs(cont.x - samp.x))))
    orders = np.log2(np.asarray(diffs[:-1]) / np.asarray(diffs[1:]))
    assert np.all(np.abs(orders - 1.0) < 0.1), (diffs, orders)
    assert diffs[-1] < 1e-2 * float(jnp.max(jnp.abs(cont.x)))  # cont: the loop at dt = 2.5e-4


@pytest.mark.parametrize("period", [None, 2e-3])
def test_saturation_bound_is_never_exceeded(period):
    tr = _rollout(0.3, 1e-3, control_period=period, input_limit=LIMIT)
    u = np.abs(np.asarray(tr.u))
    assert np.all(u <= LIMIT), u.max(axis=0)
    assert np.all(u.max(axis=0) == LIMIT), "the test needs a saturating input"
    s, ins = jax.jit(
        lambda g: simulation.rollout_summary(
            CONTROLLER, g, SCENARIO, horizon=0.3, control_period=period, input_limit=LIMIT,
            inputs=True,
        )
    )(GAINS)  # fmt: skip
    m = from_summary(s, ins)
    assert np.all(np.asarray(m.max_abs_control) <= LIMIT)
    frac = np.asarray(m.saturated_fraction)
    assert np.all(frac > 0) and np.all(frac < 1), frac


def test_held_summary_equals_the_metrics_of_its_trajectory():
    """rollout_summary's exact integrals of the held input == those of the trajectory."""
    kw = dict(control_period=2e-3, control_delay=1, input_limit=LIMIT)
    tr = _rollout(0.4, 1e-3, **kw)
    s, ins = jax.jit(
        lambda g: simulation.rollout_summary(
            CONTROLLER, g, SCENARIO, horizon=0.4, settle_time=0.2, inputs=True, **kw
        )
    )(GAINS)
    m_online = from_summary(s, ins)
    m_traj = compute_metrics(
        tr, settle_time=0.2, input_limit=LIMIT, control_period=2e-3, inputs=True
    )
    for field in m_traj._fields:
        a, b = np.asarray(getattr(m_online, field)), np.asarray(getattr(m_traj, field))
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-300, err_msg=field)
    # the held input's integral is exact: sum of dt * u^2 over the held values
    u = np.asarray(tr.u)[:-1]
    np.testing.assert_allclose(np.asarray(s.sq_control), 1e-3 * np.sum(u * u, axis=0), rtol=1e-12)


ANTI_WINDUP = ctl.dob(paper.NOMINAL_PARAMS, input_limit=LIMIT)


def _cost(scale, period, limit, controller=CONTROLLER):
    """Sum of the squared-error integrals of a 0.2 s rollout, the tracking and observer gains
    scaled by ``scale`` (2,)."""
    k, obs, Q = (jnp.asarray(v) for v in paper.dob_design())
    gains = make_dob_gains(k * scale[0], obs * scale[1], Q)
    s = simulation.rollout_summary(
        controller, gains, SCENARIO, horizon=0.2, control_period=period, input_limit=limit
    )
    return jnp.sum(s.sq_error) + 1e-7 * jnp.sum(s.sq_control)


@pytest.mark.parametrize(
    ("period", "limit", "controller"),
    [(2e-3, None, CONTROLLER), (2e-3, LIMIT, CONTROLLER), (None, LIMIT, CONTROLLER),
     (2e-3, LIMIT, ANTI_WINDUP)],
    ids=["hold", "hold-saturation", "saturation", "hold-saturation-anti-windup"],
)  # fmt: skip
def test_gradient_through_hold_and_saturation_matches_central_differences(
    period, limit, controller
):
    """One compiled program per case: the differences take the cost from value_and_grad."""
    vg = jax.jit(jax.value_and_grad(lambda a: _cost(a, period, limit, controller)))

    def f(a):
        return vg(a)[0]

    a0 = jnp.array([1.0, 1.0])
    g = np.asarray(vg(a0)[1])
    h = 1e-6
    fd = np.array([(float(f(a0 + h * e)) - float(f(a0 - h * e))) / (2 * h) for e in np.eye(2)])
    np.testing.assert_allclose(g, fd, rtol=1e-5)
    assert np.all(np.abs(g) > 0)


LOW = np.array([100.0, 100.0])  # without a disturbance the paper's gains ask ~150 at first


def _exact_model_rollout(controller, limit):
    """0.4 s on the nominal plant with no external disturbance: the lumped disturbance the
    observer should estimate is zero; the paper's gains saturate at ``LOW`` early on."""
    zero = Disturbance(*(jnp.zeros_like(v) for v in SCENARIO.disturbance))
    sc = paper.scenario(paper.NOMINAL_PARAMS)._replace(disturbance=zero)
    return jax.jit(lambda g: simulation.rollout(controller, g, sc, horizon=0.4, input_limit=limit))(
        GAINS
    )


def test_anti_windup_observer_reads_no_disturbance_in_saturation():
    """The applied input drives the observer: with an exact model and no disturbance its
    estimate stays at round-off while the input saturates; the observer driven by the commanded
    acceleration reads the torque it did not get as a disturbance."""
    plain = _exact_model_rollout(CONTROLLER, LOW)
    aw = _exact_model_rollout(ctl.dob(paper.NOMINAL_PARAMS, input_limit=LOW), LOW)
    assert np.all(np.abs(np.asarray(aw.u)).max(axis=0) == LOW), "the test needs saturation"
    assert float(jnp.max(jnp.abs(aw.estimate))) < 1e-8
    assert float(jnp.max(jnp.abs(plain.estimate))) > 1.0


def test_anti_windup_changes_nothing_below_the_limit():
    """A limit never reached: the same trajectory, to round-off (XLA fuses the longer step
    differently, so not bit for bit)."""
    big = np.array([1e9, 1e9])
    aw = ctl.dob(paper.NOMINAL_PARAMS, input_limit=big)
    a = _rollout(0.3, 1e-3, input_limit=big)
    b = jax.jit(lambda g: simulation.rollout(aw, g, SCENARIO, horizon=0.3, input_limit=big))(GAINS)
    np.testing.assert_allclose(np.asarray(b.x), np.asarray(a.x), rtol=1e-11, atol=1e-13)
    np.testing.assert_allclose(np.asarray(b.u), np.asarray(a.u), rtol=1e-11, atol=1e-10)


def test_config_anti_windup_reaches_the_controller():
    cfg = config.load("configs/deployable.json", {})
    assert config.observer_limit(cfg) == tuple(cfg.actuator.limit)
    off = config.load("configs/deployable.json", {"actuator": {"anti_windup": False}})
    assert config.observer_limit(off) is None
    assert config.observer_limit(config.load(None, {})) is None
    with pytest.raises(ConfigError, match=r"actuator\.anti_windup"):
        config.load(None, {"actuator": {"anti_windup": 1}})


def test_noise_draws_are_a_function_of_the_seed():
    noise = {"phi": 1e-3, "dphi": 0.05, "l": 1e-4, "dl": 0.01}
    over = {
        "simulation": {"horizon": 0.2, "control_period": 2e-3},
        "training": {"batch": 2, "measurement_noise": noise},
    }
    cfg = config.load(overrides=over)
    obj = Problem.of(cfg)
    a = obj.sample(jax.random.PRNGKey(0))
    b = obj.sample(jax.random.PRNGKey(0))
    c = obj.sample(jax.random.PRNGKey(1))
    assert isinstance(a, NoisyBatch)
    np.testing.assert_allclose(np.asarray(a.noise.std), [list(noise.values())] * 2)
    assert np.array_equal(np.asarray(a.noise.key), np.asarray(b.noise.key))
    assert not np.array_equal(np.asarray(a.noise.key), np.asarray(c.noise.key))
    # common random numbers: the same batch gives the same cost, and noise changes it
    z = obj.param.from_gains(GAINS)
    loss = jax.jit(obj.batch_loss)
    c1, c2 = float(loss(z, a)[0]), float(loss(z, b)[0])
    assert c1 == c2
    clean = float(loss(z, a.scenarios)[0])
    assert c1 != clean
    # in the sampled loop there is one draw per sample: a period of m steps sees m times fewer
    one = jax.tree.map(lambda v: v[0], a)
    run = jax.jit(
        lambda nz: (
            simulation.rollout(
                CONTROLLER, GAINS, one.scenarios, horizon=0.2, control_period=2e-3, noise=nz
            ).u
        )
    )
    np.testing.assert_array_equal(np.asarray(run(one.noise)), np.asarray(run(one.noise)))
    other = MeasurementNoise(one.noise.std, jax.random.PRNGKey(7))
    assert not np.array_equal(np.asarray(run(one.noise)), np.asarray(run(other)))


def _error(over) -> str:
    with pytest.raises(ConfigError) as e:
        config.load(overrides=over)
    return str(e.value)


def test_config_checks_the_deployment_keys():
    cfg = config.load(path="configs/deployable.json")
    assert cfg.simulation.control_period == 0.001 and cfg.actuator.limit == (1500, 1200)
    assert config.rollout_options(config.load())["control_period"] is None
    assert config.training_noise_distribution(config.load()) is None
    assert "whole number of steps" in _error({"simulation": {"control_period": 1.5e-3}})
    assert "constraints.max_pole <= 100" in _error({"simulation": {"control_period": 5e-3}})
    config.load(
        overrides={"simulation": {"control_period": 5e-3}, "constraints": {"max_pole": 100}}
    )
    assert "'simulation.control_delay' needs" in _error({"simulation": {"control_delay": 1}})
    assert "0 or 1" in _error({"simulation": {"control_period": 2e-3, "control_delay": 2}})
    assert "'actuator.limit'" in _error({"actuator": {"limit": [100.0]}})
    assert "'actuator.limit[1]'" in _error({"actuator": {"limit": [100.0, -1.0]}})
    assert "training.measurement_noise.l" in _error(
        {"training": {"measurement_noise": {"l": -1.0}}}
    )
    with pytest.raises(ValueError, match="whole number"):
        simulation.rollout(CONTROLLER, GAINS, SCENARIO, horizon=0.1, control_period=1.5e-3)


#: A small deployable job: the paper's gains saturate at LIMIT within its 0.3 s.
SMALL_DEPLOYABLE = {
    "simulation": {"horizon": 0.3, "control_period": 2e-3, "control_delay": 1},
    "actuator": {"limit": LIMIT.tolist()},
    "training": {
        "batch": 2, "heldout_batch": 2, "continuation": True,
        "measurement_noise": {"phi": 1e-4, "dphi": 0.1, "l": 3e-6, "dl": 4e-3},
    },
    "lbfgs": {"iterations": 3},
    "optimizer": {"checkpoint_every": 1},
}  # fmt: skip


@pytest.mark.slow
@pytest.mark.expensive
def test_continuation_tunes_the_ideal_loop_first_and_resumes_bit_for_bit(tmp_path):
    """``training.continuation``: the first stage is a tune of the ideal loop written beside
    the result, the second starts from it under the config, the held-out ``start`` is the job's
    start; an interrupted first or second stage resumes to the uninterrupted result."""
    import dataclasses
    import json

    from tuning import gainset, tune

    cfg = config.load(None, SMALL_DEPLOYABLE)
    doc = tune.tune(cfg, out=tmp_path / "a.json")
    stage = json.loads(tune.stage_path(tmp_path / "a.json").read_text())
    assert stage["config"] == config.ideal_loop(cfg).to_dict()
    assert stage["config"]["actuator"]["limit"] is None
    assert stage["config"]["simulation"]["control_period"] is None
    assert doc["config"] == cfg.to_dict()
    assert doc["history"]["continuation"]["file"] == "a.ideal.json"
    # the second stage starts where the first ended
    _, ideal_end, _, _ = gainset.read(tune.stage_path(tmp_path / "a.json"))
    plain = dataclasses.replace(cfg, training=dataclasses.replace(cfg.training, continuation=False))
    from_stage = tune.tune(plain, init_z=ideal_end, out=tmp_path / "c.json")
    assert from_stage["variables"] == doc["variables"]
    # the held-out start is the paper's gains under the deployable loop, not the stage's end
    paper_start = tune.tune(plain, out=tmp_path / "p.json")["heldout"]["start"]
    assert doc["heldout"]["start"] == paper_start
    # interrupted in the first stage, then resumed
    out = tmp_path / "b.json"
    assert tune.tune(cfg, out=out, stop_after=2) == {}
    assert tune.checkpoint_path(tune.stage_path(out)).exists()
    # and leaves no held-out report compiling (tuning.problem.PreparedReport)
    assert not [t for t in threading.enumerate() if t.name == "dobjax-report"]
    assert tune.tune(cfg, out=out, resume=True)["variables"] == doc["variables"]
    # interrupted in the second stage: the finished first stage is read back, not re-run
    tune.checkpoint_path(out).unlink()  # the finished run's (the command line removes it)
    written = tune.stage_path(out).stat().st_mtime_ns
    assert tune.tune(cfg, out=out, resume=True, stop_after=1) == {}
    assert tune.stage_path(out).stat().st_mtime_ns == written
    assert tune.checkpoint_path(out).exists()
    assert tune.tune(cfg, out=out, resume=True)["variables"] == doc["variables"]
