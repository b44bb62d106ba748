"""Tests of tuning.objective: the batch aggregates, the gradient with respect to the
unconstrained variables (against float64 central differences) and diverged scenarios."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import SMALL, small_objective
from jax.flatten_util import ravel_pytree

from dobjax.simulation import Summary
from tuning import config
from tuning import parameterisation as pz
from tuning.objective import aggregate, scenario_cost
from tuning.problem import Problem

pytestmark = pytest.mark.expensive

OVERRIDES = SMALL  # 0.3 s of 1 ms steps, a batch of 2


def sample(obj, seed):
    return obj.sample(jax.random.PRNGKey(seed))


@pytest.fixture(scope="module")
def setup():
    """``(cfg, obj, z0, scenarios, loss, value_and_grad)``, shared by the files on a worker."""
    return tuple(small_objective())


def diverging(scenarios, i=1):
    """Scenario ``i`` thrown at l' = -500 m/s: l passes through zero within a few steps."""
    off = jnp.asarray(scenarios.initial_offset).at[i].set(jnp.array([0.0, 0.0, 0.0, -500.0]))
    return scenarios._replace(initial_offset=off)


# ----------------------------------------------------------------------------- aggregates

J4 = np.array([1.0, 4.0, 2.0, 8.0])


def test_aggregate_mean_and_max():
    assert float(aggregate(jnp.asarray(J4), "mean")) == pytest.approx(np.mean(J4), rel=1e-15)
    assert float(aggregate(jnp.asarray(J4), "max")) == np.max(J4)


@pytest.mark.parametrize(
    ("alpha", "worst"),
    [(0.5, 2), (0.0, 4), (0.9, 1), (0.75, 1), (0.7, 2), (0.25, 3), (0.1, 4)],
)
def test_aggregate_cvar_of_four(alpha, worst):
    """CVaR_alpha = the mean of the worst ceil((1 - alpha) B) values (alpha = 0.5: top 2)."""
    expected = np.mean(np.sort(J4)[::-1][:worst])
    assert float(aggregate(jnp.asarray(J4), "cvar", alpha)) == pytest.approx(expected, rel=1e-15)
    assert float(aggregate(jnp.asarray(J4), "cvar", 0.5)) == 6.0


@pytest.mark.parametrize(
    ("alpha", "n", "worst"), [(0.7, 10, 3), (0.9, 10, 1), (0.8, 10, 2), (0.4, 5, 3)]
)
def test_aggregate_cvar_counts_the_worst_fraction_exactly(alpha, n, worst):
    """The worst 30 % of 10 scenarios are 3 of them, though (1 - 0.7) * 10 is
    3.0000000000000004 in floating point (``aggregate`` rounds before the ceiling)."""
    J = np.arange(1.0, n + 1.0)[::-1] ** 2
    expected = np.mean(np.sort(J)[::-1][:worst])
    got = float(aggregate(jnp.asarray(J), "cvar", alpha))
    assert got == pytest.approx(expected, rel=1e-15), (
        f"cvar {alpha} of {n}: {got}, expected the mean of the worst {worst} = {expected} "
        f"(ceil((1 - alpha) * B) = {math.ceil((1.0 - alpha) * n)})"
    )


def test_aggregate_is_jittable_and_rejects_unknown():
    f = jax.jit(lambda J: aggregate(J, "cvar", 0.5))
    assert float(f(jnp.asarray(J4))) == 6.0
    with pytest.raises(ValueError, match="unknown aggregate"):
        aggregate(jnp.asarray(J4), "median")


def test_scenario_cost_formula():
    z2 = jnp.zeros(2)
    s = Summary(
        horizon=jnp.asarray(2.0), settle_span=jnp.asarray(1.0),
        sq_error=jnp.array([3.0, 5.0]), sq_error_after=z2, error_after=z2, max_abs_error=z2,
        sq_control=jnp.array([7.0, 11.0]), control_variation=z2,
        sq_control_rate=jnp.array([13.0, 17.0]), diverged=jnp.asarray(False),
        diverged_at=jnp.asarray(jnp.inf),
    )  # fmt: skip
    w = [0.5, 2.0]
    assert float(scenario_cost(s, w, 0.0, 0.0)) == pytest.approx((1.5 + 10.0) / 2.0)
    assert float(scenario_cost(s, w, 0.1, 0.0)) == pytest.approx((11.5 + 0.1 * 18.0) / 2.0)
    assert float(scenario_cost(s, w, 0.1, 0.01)) == pytest.approx(
        (11.5 + 0.1 * 18.0 + 0.01 * 30.0) / 2.0
    )


# ----------------------------------------------------------------------------- gradient


def test_batch_loss_gradient_against_central_differences(setup):
    _, _, z0, scenarios, loss, value_and_grad = setup
    (cost, info), g = value_and_grad(z0, scenarios)
    assert int(info.diverged) == 0
    np.testing.assert_allclose(float(cost), float(loss(z0, scenarios)[0]), rtol=1e-13)
    flat_z, unravel = ravel_pytree(z0)
    flat_g, _ = ravel_pytree(g)
    assert np.all(np.isfinite(np.asarray(flat_g)))
    rng = np.random.default_rng(0)
    h = 1e-5
    for i in range(3):
        d = rng.standard_normal(flat_z.shape)
        d /= np.linalg.norm(d)
        plus = float(loss(unravel(flat_z + h * d), scenarios)[0])
        minus = float(loss(unravel(flat_z - h * d), scenarios)[0])
        fd = (plus - minus) / (2 * h)
        ad = float(np.dot(np.asarray(flat_g), d))
        rel = abs(fd - ad) / max(abs(fd), 1e-300)
        print(f"direction {i}: fd {fd:.10e} ad {ad:.10e} rel {rel:.2e}")
        assert rel < 1e-5, (i, fd, ad, rel)


def test_batch_loss_is_the_mean_of_the_scenario_costs(setup):
    _, _, z0, scenarios, loss, _ = setup
    cost, info = loss(z0, scenarios)
    assert info.per_scenario.shape == (2,)
    assert float(cost) == pytest.approx(float(np.mean(info.per_scenario)), rel=1e-14)
    assert np.all(np.asarray(info.per_scenario) > 0)
    assert info.rms_error.shape == (2,)


# ----------------------------------------------------------------------------- divergence


def test_diverged_scenario_gets_the_penalty_and_is_counted(setup):
    """A diverged scenario's cost is replaced by divergence_penalty, with no gradient from it;
    it is counted in LossInfo.diverged and left out of rms_error."""
    cfg, _, z0, scenarios, loss, value_and_grad = setup
    penalty = cfg.objective.divergence_penalty
    mixed = diverging(scenarios, 1)
    (cost, info), g = value_and_grad(z0, mixed)
    assert int(info.diverged) == 1
    _, ok_info = loss(z0, scenarios)
    assert int(ok_info.diverged) == 0
    J, J_ok = np.asarray(info.per_scenario), np.asarray(ok_info.per_scenario)
    assert J[1] == penalty
    assert J[0] == pytest.approx(J_ok[0], rel=1e-14)  # the other scenario is untouched
    assert float(cost) == pytest.approx(0.5 * (J_ok[0] + penalty), rel=1e-14)
    # Scenario 0 twice: the same cost for it, and twice the gradient of the mixed batch (the
    # diverged scenario contributes nothing, not even NaN).
    both0 = jax.tree.map(lambda v: jnp.stack([v[0], v[0]]), scenarios)
    (_, info00), g00 = value_and_grad(z0, both0)
    assert all(np.all(np.isfinite(np.asarray(v))) for v in jax.tree.leaves(g))
    for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(g00), strict=True):
        np.testing.assert_allclose(2.0 * np.asarray(a), b, rtol=1e-12, atol=1e-15)
    # rms_error is the mean over the scenarios that did not diverge: here scenario 0 alone.
    np.testing.assert_allclose(info.rms_error, info00.rms_error, rtol=1e-13)


def test_blocks_give_a_diverged_batch_the_gradient_of_steps(setup):
    """The policy "auto" takes for large batches: a diverged scenario still gives no gradient,
    not even NaN, and the mixed batch's cost and gradient are those of "steps".

    The "steps" run is the module's compiled gradient: "auto" takes "steps" at this batch."""
    from tuning.objective import checkpoint_policy

    base_cfg, base_obj, base_z0, _, _, base_value_and_grad = setup
    sim = base_cfg.simulation
    assert checkpoint_policy(sim.checkpoint, 2, sim.horizon, sim.dt) == "steps"
    results = {}
    for policy in ("steps", "blocks"):
        if policy == "steps":
            obj, z0, value_and_grad = base_obj, base_z0, base_value_and_grad
        else:
            simulation = {**OVERRIDES["simulation"], "checkpoint": policy}
            cfg = config.load(overrides={**OVERRIDES, "simulation": simulation})
            obj = Problem.of(cfg)
            z0 = obj.param.from_gains(pz.paper_gains("dob"))
            value_and_grad = jax.jit(jax.value_and_grad(obj.batch_loss, has_aux=True))
        mixed = diverging(sample(obj, 0), 1)
        (cost, info), g = value_and_grad(z0, mixed)
        assert int(info.diverged) == 1, policy
        results[policy] = float(cost), ravel_pytree(g)[0]
    (c_steps, g_steps), (c_blocks, g_blocks) = results["steps"], results["blocks"]
    assert np.all(np.isfinite(np.asarray(g_blocks)))
    assert c_blocks == pytest.approx(c_steps, rel=1e-14)
    np.testing.assert_allclose(g_blocks, g_steps, rtol=1e-12, atol=1e-15)


def test_all_diverged_batch(setup):
    cfg, _, z0, scenarios, loss, _ = setup
    both = diverging(diverging(scenarios, 0), 1)
    cost, info = loss(z0, both)
    assert int(info.diverged) == 2
    np.testing.assert_array_equal(info.per_scenario, [cfg.objective.divergence_penalty] * 2)
    assert np.all(np.isfinite(np.asarray(info.rms_error)))
    np.testing.assert_array_equal(info.rms_error, [0.0, 0.0])
    assert np.isfinite(float(cost))


# ----------------------------------------------------------------------------- checkpointing


def test_auto_checkpoint_policy_follows_the_memory_of_the_batch():
    from tuning.objective import (
        BLOCK_CARRY_BYTES,
        BLOCKS_MIN_BATCH,
        STEP_CARRY_BYTES,
        STEPS_BUDGET_BYTES,
        checkpoint_policy,
    )

    fits = STEPS_BUDGET_BYTES // STEP_CARRY_BYTES  # scenario-steps that fit
    assert checkpoint_policy("auto", 16, 5.0, 1e-3) == "steps"  # the default training batch
    assert checkpoint_policy("auto", BLOCKS_MIN_BATCH - 1, 1.0, 1e-3) == "steps"
    assert checkpoint_policy("auto", BLOCKS_MIN_BATCH, 1.0, 1e-3) == "blocks"
    assert checkpoint_policy("auto", 200, fits // 200 * 1e-3, 1e-3) == "steps"
    assert checkpoint_policy("auto", 200, (fits // 200 + 1) * 1e-3, 1e-3) == "segments"
    assert checkpoint_policy("auto", 1024, 20.0, 1e-3) == "blocks"  # 2000 blocks of 10 steps
    block_fits = STEPS_BUDGET_BYTES // BLOCK_CARRY_BYTES  # scenario-blocks that fit
    assert checkpoint_policy("auto", block_fits // 100, 1.0, 1e-3) == "blocks"  # 100 blocks
    assert checkpoint_policy("auto", block_fits // 100 + 1, 1.0, 1e-3) == "segments"
    for setting in (True, False, "steps", "segments", "blocks"):
        assert checkpoint_policy(setting, 1, 1.0, 1e-3) == setting


@functools.cache
def _gradient_temp_bytes(policy: str) -> int:
    """XLA's estimate of the temporaries of the tuner's value_and_grad under ``policy``: 8
    scenarios of 2000 steps, where the carries dominate (compiled once per policy)."""
    cfg = config.load(
        overrides={"simulation": {"horizon": 2.0, "checkpoint": policy}, "training": {"batch": 8}}
    )
    obj = Problem.of(cfg)
    z0 = obj.param.from_gains(pz.paper_gains("dob"))
    vg = jax.jit(jax.value_and_grad(lambda z, s: obj.batch_loss(z, s)[0]))
    return vg.lower(z0, sample(obj, 0)).compile().memory_analysis().temp_size_in_bytes


@pytest.mark.slow  # two gradient programs of 2000 steps compiled (16 s): in -m slow
@pytest.mark.xla_memory
def test_blocks_keep_a_fraction_of_the_carries_of_steps():
    """The "blocks" policy keeps one carry per block of BLOCK_STEPS steps, plus one block's
    residuals while it runs backward: XLA's estimate of the gradient's temporaries over 2000
    steps is within BLOCK_CARRY_BYTES a block, and a few times less than that of "steps"."""
    from dobjax.simulation import BLOCK_STEPS
    from tuning.objective import BLOCK_CARRY_BYTES

    temps = {policy: _gradient_temp_bytes(policy) for policy in ("steps", "blocks")}
    assert temps["blocks"] / (8 * 2000 / BLOCK_STEPS) <= BLOCK_CARRY_BYTES, temps
    assert temps["blocks"] < temps["steps"] / 4, temps


@pytest.mark.xla_memory
def test_step_carry_bytes_bounds_xla_s_estimate():
    """The "steps" policy's memory is what STEP_CARRY_BYTES says, per scenario and step."""
    from tuning.objective import STEP_CARRY_BYTES

    per_step = _gradient_temp_bytes("steps") / (8 * 2000)
    assert 0.5 * STEP_CARRY_BYTES < per_step <= STEP_CARRY_BYTES, per_step
