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

The rollouts are those the config describes (:class:`tuning.problem.Problem`, which builds the
objective of a config from these pieces): the sampled-data controller of
``simulation.control_period`` / ``control_delay``, the saturation of ``actuator.limit``, and,
with ``training.measurement_noise``, noisy measurements. The noise is drawn with the batch
(:class:`NoisyBatch`, from the batch's key) and is part of it: the tuner's fixed training batch
carries the same draws to every step (common random numbers), so the cost stays a
deterministic, piecewise-smooth function of the gains.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from dobjax.sampling import sample_noise_at
from dobjax.scenario import MeasurementNoise, Scenario
from dobjax.simulation import Summary
from tuning.checkpointing import (  # noqa: F401 - read from here by the bench and the tests
    BLOCK_CARRY_BYTES,
    BLOCKS_MIN_BATCH,
    STEP_CARRY_BYTES,
    STEPS_BUDGET_BYTES,
    checkpoint_policy,
)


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
