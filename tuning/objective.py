"""The tuning objective: a tracking cost over a batch of scenarios, aggregated across the batch.

Per scenario, over the horizon T (the :class:`~dobjax.record.Summary` of :func:`dobjax.simulate`):

    J = (1/T) [ w_phi int e_phi^2 + w_l int e_l^2
                + control_weight int |u|^2 + smoothness_weight int |u'|^2 ] dt

with per-axis weights ``w`` that make rad and m comparable (by default 1 m^2/rad^2 and 1: the arm
is about 1 m long, so the cost is the mean squared tip displacement for small errors).
Across the batch: the mean, the CVaR at level alpha (the mean of the
worst ``1 - alpha`` fraction) or the worst case. A diverged scenario is never averaged in
silently: its cost is replaced by the constant ``divergence_penalty`` (no gradient flows from
it), the loss reports how many diverged, and the tuner rejects any step that makes more of them
diverge.

The rollouts are those the config describes: the sampled-data controller of
``simulation.control_period`` / ``control_delay``, the saturation of ``actuator.limit``, and,
with ``training.measurement_noise``, noisy measurements. The noise is drawn with the batch
(:class:`NoisyBatch`, from the batch's key) and is part of it: the tuner's fixed training batch
carries the same draws to every step (common random numbers), so the cost stays a
deterministic, piecewise-smooth function of the gains.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from dobjax.controllers import base
from dobjax.metrics import from_summary
from dobjax.sampling import ScenarioDistribution, sample_noise_at, sample_scenarios
from dobjax.scenario import MeasurementNoise, Scenario
from dobjax.simulation import Checkpoint, SaveInputs, SaveSummary, Summary, simulate
from tuning import config as cfglib
from tuning import goals, registry
from tuning import loop as tloop
from tuning import parameterisation as pz
from tuning.checkpointing import (  # noqa: F401 - read from here by the bench and the tests
    BLOCK_CARRY_BYTES,
    BLOCKS_MIN_BATCH,
    STEP_CARRY_BYTES,
    STEPS_BUDGET_BYTES,
    checkpoint_policy,
)
from tuning.schema import Config
from tuning.sharding import spread_batch


class LossInfo(NamedTuple):
    per_scenario: Array  # (B,) J of each scenario
    diverged: Array  # () number of diverged scenarios in the batch
    rms_error: Array  # (2,) per-axis RMS tracking error, mean over the non-diverged scenarios


def scenario_cost(s: Summary, error_weights, control_weight: float, smoothness_weight: float):
    w = jnp.asarray(error_weights, s.sq_error.dtype)
    J = jnp.sum(w * s.sq_error)
    if control_weight:
        J = J + control_weight * jnp.sum(s.sq_control)
    if smoothness_weight:
        J = J + smoothness_weight * jnp.sum(s.sq_control_rate)
    return J / s.horizon


def aggregate(J: Array, how: str, alpha: float = 0.9) -> Array:
    """``mean``, ``cvar`` (mean of the worst ``ceil((1 - alpha) B)``) or ``max`` of ``J``."""
    if how == "mean":
        return jnp.mean(J)
    if how == "max":
        return jnp.max(J)
    if how == "cvar":
        # round first: (1 - 0.7) * 10 is 3.0000000000000004 in floating point
        k = max(1, math.ceil(round((1.0 - alpha) * J.shape[0], 9)))
        return jnp.mean(jax.lax.top_k(J, k)[0])
    raise ValueError(f"unknown aggregate {how!r}")


def controller_for(name: str, plant: str = "arm", input_limit=None) -> base.Controller:
    """The controller of that name on the plant of that name, designed on its nominal model
    (the paper's, for the arm); ``input_limit`` for its anti-windup
    (:func:`tuning.config.observer_limit`)."""
    return registry.controller(name, plant=plant, input_limit=input_limit)


#: The measurement noise of a batch drawn from ``key`` comes from ``fold_in(key, NOISE_STREAM)``
#: (scenario ``i``'s from ``fold_in`` of that and ``i``: :func:`dobjax.sampling.sample_noise_at`).
NOISE_STREAM = 3


class NoisyBatch(NamedTuple):
    """A batch of scenarios with the measurement noise of each (a leading batch axis on both)."""

    scenarios: Scenario
    noise: MeasurementNoise


def sample_noise(noise_dist, key, n: int) -> MeasurementNoise:
    """The measurement noise of the ``n`` scenarios of the batch drawn from ``key``."""
    std, nkey = sample_noise_at(noise_dist, jax.random.fold_in(key, NOISE_STREAM), jnp.arange(n))
    return MeasurementNoise(std, nkey)


class Objective(NamedTuple):
    """``loss(z, key) -> (cost, LossInfo)`` and what it was built from."""

    loss: Any
    batch_loss: Any  # loss(z, scenarios) on a given batch
    sample: Any  # key -> batch of scenarios
    param: pz.Parameterisation
    #: ``goal_loss(z, scenarios) -> (cost, LossInfo, c)`` with the config's goals' constraints
    #: from the same rollout (:mod:`tuning.goals`); None without goals
    goal_loss: Any = None


def make_objective(cfg: Config, dist: ScenarioDistribution, *, batch: int | None = None):
    """The objective of a validated config (see :mod:`tuning.config`)."""
    loop = tloop.closed_loop(cfg)
    param = pz.for_controller(cfg.controller, cfg.plant)
    sim, obj = cfg.simulation, cfg.objective
    batch = cfg.training.batch if batch is None else batch
    noise_dist = cfglib.training_noise_distribution(cfg)

    goal_list = cfg.parsed["goals"]
    record = SaveSummary()
    if goal_list:  # the metrics of the goals: the input's peak and time at the limit too
        record = {"summary": SaveSummary(), "inputs": SaveInputs()}

    def summary(gains, scenario, checkpoint, noise, record):
        return simulate(
            tloop.with_noise(loop, noise), gains, scenario, horizon=sim.horizon, dt=sim.dt,
            record=record, adjoint=Checkpoint.of(checkpoint),
        )  # fmt: skip

    def rollouts(z, scenarios, record):
        """The batch's cost, its :class:`LossInfo` and the rollouts' records."""
        scenarios = spread_batch(scenarios)
        noise = None
        if isinstance(scenarios, NoisyBatch):
            scenarios, noise = scenarios
        gains = param.to_gains(z)
        # One copy of the gains per scenario: in reverse mode each scenario then carries its
        # own gain cotangent through the scan, and the batch is summed once at the end instead
        # of at every step (value_and_grad 1.63 s -> 1.17 s at batch 1024, 1 s; README).
        n = jax.tree.leaves(scenarios)[0].shape[0]
        gains = jax.tree.map(lambda a: jnp.broadcast_to(a, (n, *jnp.shape(a))), gains)
        checkpoint = checkpoint_policy(sim.checkpoint, n, sim.horizon, sim.dt)
        if noise is None:
            out = jax.vmap(lambda g, sc: summary(g, sc, checkpoint, None, record))(gains, scenarios)
        else:
            out = jax.vmap(lambda g, sc, nz: summary(g, sc, checkpoint, nz, record))(
                gains, scenarios, noise
            )
        s = out["summary"] if isinstance(out, dict) else out
        J = jax.vmap(
            lambda si: scenario_cost(si, obj.error_weights, obj.control_weight,
                                     obj.smoothness_weight)
        )(s)  # fmt: skip
        # A diverged scenario costs the constant penalty and gives no gradient: its cost as
        # simulated (state frozen at the divergence) can be astronomically large and would
        # swamp the direction of every other scenario.
        J = jnp.where(s.diverged, jnp.asarray(obj.divergence_penalty, J.dtype), J)
        cost = aggregate(J, obj.aggregate, obj.cvar_alpha)
        ok = (~s.diverged).astype(J.dtype)[:, None]
        rms = jnp.sum(ok * jnp.sqrt(s.sq_error / s.horizon[:, None]), axis=0) / jnp.maximum(
            jnp.sum(ok), 1.0
        )
        return cost, LossInfo(J, jnp.sum(s.diverged), rms), out

    def batch_loss(z, scenarios):
        cost, info, _ = rollouts(z, scenarios, SaveSummary())
        return cost, info

    goal_loss = None
    if goal_list:

        def goal_loss(z, scenarios):
            """``(cost, LossInfo, c)`` from one rollout of the batch: ``c`` the goals'
            constraints ``1 - stat / bound`` (:func:`tuning.goals.values`)."""
            cost, info, out = rollouts(z, scenarios, record)
            m = jax.vmap(from_summary)(out["summary"], out["inputs"])
            return cost, info, goals.values(goal_list, m, ~out["summary"].diverged)

    def sample(key):
        scenarios = sample_scenarios(dist, key, batch)
        if noise_dist is None:
            return scenarios
        return NoisyBatch(scenarios, sample_noise(noise_dist, key, batch))

    def loss(z, key):
        return batch_loss(z, sample(key))

    return Objective(loss, batch_loss, sample, param, goal_loss)
