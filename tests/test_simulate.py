"""Tests of dobjax.simulate: records as folds (a user's own among them), a dict of records, the
loop's parts as objects, the checkpoint policy as an object, and their errors."""

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import SETUPS

import dobjax
from dobjax import paper
from dobjax.loop import ActuatorLimit, ClosedLoop, NoisySensor, SampledData
from dobjax.metrics import input_summary, summarize
from dobjax.scenario import MeasurementNoise
from dobjax.simulation import (
    Checkpoint,
    SaveFinal,
    SaveInputs,
    SaveSummary,
    SaveTrajectory,
    rollout,
    rollout_summary,
    simulate,
)

HORIZON, DT = 0.2, 1e-3
DOB = SETUPS["dob"]
NOISE = MeasurementNoise(jnp.array([1e-3, 1e-2, 1e-3, 1e-2]), jax.random.PRNGKey(7))


@dataclass(frozen=True)
class PeakSpeed:
    """A user's record: the largest |phi'| over the samples, a fold of its own."""

    samples = True

    def init(self, run):
        return jnp.zeros((), run.dtype)

    def update(self, run, acc, k, t, x, sample):
        return jnp.maximum(acc, jnp.abs(x[1])), ()

    def finish(self, run, acc, outs, final, end):
        return jnp.maximum(acc, jnp.abs(end.x[1]))


@pytest.fixture(scope="module")
def records():
    """Every record of one deployable loop (a period, a delay, a limit and a noisy sensor), each
    on its own and all four as one dict, in one compiled program."""
    loop = ClosedLoop(
        DOB.controller,
        parts=(ActuatorLimit((250.0, 250.0)), SampledData(2e-3, 1), NoisySensor(NOISE)),
    )

    @jax.jit
    def run(gains, sc):
        one = {
            name: simulate(loop, gains, sc, horizon=HORIZON, dt=DT, record=record)
            for name, record in (("traj", SaveTrajectory()), ("summary", SaveSummary()),
                                 ("inputs", SaveInputs()), ("peak", PeakSpeed()))
        }  # fmt: skip
        together = simulate(
            loop, gains, sc, horizon=HORIZON, dt=DT,
            record={"summary": SaveSummary(), "inputs": SaveInputs(), "final": SaveFinal(),
                    "peak": PeakSpeed()},
        )  # fmt: skip
        return one, together

    return run(DOB.gains, paper.scenario())


@pytest.mark.expensive
def test_a_dict_of_records_gives_each_record_its_own_result(records):
    one, together = records
    for name in ("summary", "inputs", "peak"):
        for a, b in zip(jax.tree.leaves(one[name]), jax.tree.leaves(together[name]), strict=True):
            np.testing.assert_array_equal(a, b, err_msg=name)
    traj = one["traj"]
    np.testing.assert_array_equal(together["final"].x, traj.x[-1])


@pytest.mark.expensive
def test_the_records_agree_with_the_trajectory(records):
    one, _ = records
    traj = one["traj"]
    assert float(one["peak"]) == pytest.approx(float(jnp.max(jnp.abs(traj.x[:, 1]))), rel=0, abs=0)
    s = summarize(traj, control_period=2e-3)
    for f in ("sq_error", "sq_control", "control_variation", "sq_control_rate"):
        np.testing.assert_allclose(getattr(one["summary"], f), getattr(s, f), rtol=1e-9)
    ins = input_summary(traj, input_limit=(250.0, 250.0), control_period=2e-3)
    np.testing.assert_allclose(one["inputs"].max_abs_control, ins.max_abs_control, rtol=1e-12)
    np.testing.assert_allclose(one["inputs"].saturated_time, ins.saturated_time, rtol=1e-9)
    assert float(jnp.max(jnp.abs(traj.u))) <= 250.0


@pytest.mark.expensive
def test_parts_compose_in_any_order():
    parts = (ActuatorLimit((250.0, 250.0)), SampledData(2e-3, 1), NoisySensor(NOISE))
    sc = paper.scenario()

    def end(order):
        loop = ClosedLoop(DOB.controller, parts=tuple(parts[i] for i in order))
        return simulate(loop, DOB.gains, sc, horizon=0.05, dt=DT, record=SaveFinal()).x

    np.testing.assert_array_equal(end((0, 1, 2)), end((2, 0, 1)))


@pytest.mark.expensive
def test_the_keyword_wrappers_are_simulate():
    sc = paper.scenario()
    kw = dict(noise=NOISE, control_period=2e-3, control_delay=1, input_limit=(250.0, 250.0))
    loop = ClosedLoop(
        DOB.controller,
        parts=(NoisySensor(NOISE), SampledData(2e-3, 1), ActuatorLimit((250.0, 250.0))),
    )
    a = rollout(DOB.controller, DOB.gains, sc, horizon=0.05, **kw)
    b = simulate(loop, DOB.gains, sc, horizon=0.05)
    np.testing.assert_array_equal(a.x, b.x)
    s, ins = rollout_summary(DOB.controller, DOB.gains, sc, horizon=0.05, inputs=True, **kw)
    d = simulate(loop, DOB.gains, sc, horizon=0.05, record={"s": SaveSummary(), "i": SaveInputs()})
    np.testing.assert_array_equal(s.sq_error, d["s"].sq_error)
    np.testing.assert_array_equal(ins.max_abs_control, d["i"].max_abs_control)
    assert dobjax.simulate is simulate and dobjax.ClosedLoop is ClosedLoop


def test_checkpoint_is_an_object_with_the_policies_of_the_keyword():
    assert Checkpoint.of(True) == Checkpoint("segments")
    assert Checkpoint.of(False) == Checkpoint("none")
    assert Checkpoint.of(Checkpoint("blocks")) == Checkpoint("blocks")
    with pytest.raises(ValueError, match="checkpoint must be one of"):
        Checkpoint.of("sometimes")


@pytest.mark.parametrize(
    ("make", "error", "match"),
    [
        (lambda: ClosedLoop(DOB.controller, parts=(object(),)), TypeError, "a loop part must be"),
        (
            lambda: ClosedLoop(DOB.controller, parts=(SampledData(2e-3), SampledData(1e-3))),
            ValueError,
            "at most one SampledData",
        ),
        (lambda: ClosedLoop(DOB.controller, parts=(SampledData(2e-3, 2),)), ValueError, "0 or 1"),
        (lambda: ClosedLoop(DOB.controller, parts=(SampledData(1.5e-3),)), ValueError, "whole"),
        (lambda: ClosedLoop(DOB.controller, plant="arm"), TypeError, "dobjax.plants.Plant"),
        (lambda: "not a loop", TypeError, "must be a dobjax.ClosedLoop"),
    ],
)
def test_a_bad_loop_is_refused_with_one_line(make, error, match):
    with pytest.raises(error, match=match) as e:
        simulate(make(), DOB.gains, paper.scenario(), horizon=HORIZON, dt=DT)
    assert "\n" not in str(e.value)


def test_a_bad_record_is_refused():
    loop = ClosedLoop(DOB.controller)
    with pytest.raises(TypeError, match="record must have init, update and finish"):
        simulate(loop, DOB.gains, paper.scenario(), horizon=HORIZON, dt=DT, record=object())


@pytest.mark.slow  # compiles 8 rollouts and gradients (25 s): in .ci/run's -m slow step
@pytest.mark.parametrize("integrator", ["rk4", "heun"])
def test_a_plant_with_rolled_stages_simulates_as_unrolled(integrator):
    """A plant with ``rolled_stages`` (its integrator's later stages one loop, as the
    rigid-body chain has) gives the rollout and its gradient of the unrolled stages to
    rounding, continuous and sampled-data."""
    from dobjax.plants import ARM

    sc = paper.scenario()
    rolled = ARM._replace(rolled_stages=True)
    for parts in ((), (SampledData(2e-3, 1),)):

        def final(plant, gains, parts=parts):
            loop = ClosedLoop(DOB.controller, plant=plant, parts=parts)
            end = simulate(loop, gains, sc, horizon=0.05, dt=DT, integrator=integrator,
                           record=SaveFinal())  # fmt: skip
            return end.x

        a = jax.jit(lambda g: final(ARM, g))(DOB.gains)
        b = jax.jit(lambda g: final(rolled, g))(DOB.gains)
        np.testing.assert_allclose(b, a, rtol=1e-13, atol=1e-15)
        grads = [jax.jit(jax.grad(lambda g, p=p: jnp.sum(final(p, g) ** 2)))(DOB.gains)
                 for p in (ARM, rolled)]  # fmt: skip
        for u, v in zip(jax.tree.leaves(grads[0]), jax.tree.leaves(grads[1]), strict=True):
            np.testing.assert_allclose(v, u, rtol=1e-11, atol=1e-13)
