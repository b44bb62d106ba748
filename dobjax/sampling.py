"""Distributions of scenarios: plant parameters, disturbances, initial offsets, drawn from a key.

A :class:`ScenarioDistribution` is a pytree of :class:`Range` leaves around a centre scenario
(by default the paper's, Section 5). :func:`sample_scenarios` draws a batch: the returned
:class:`~dobjax.scenario.Scenario` has a leading axis of size ``n`` on every leaf, ready for
``jax.vmap``. The same key gives the same draws on every machine and device count.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from dobjax.plant import ArmParams
from dobjax.scenario import Disturbance, Scenario


class Range(NamedTuple):
    """A scalar range: uniform on ``[low, high]``, or log-uniform if ``log``; fixed if equal."""

    low: float
    high: float
    log: bool = False


def fixed(value: float) -> Range:
    return Range(value, value, False)


class ScenarioDistribution(NamedTuple):
    """Independent draws around ``centre``; disturbance amplitudes and frequencies are scaled.

    - ``params``: one range per plant parameter (the plant's parameter NamedTuple, e.g.
      :class:`~dobjax.plant.ArmParams`, holding ranges).
    - ``amplitude_scale`` / ``frequency_scale``: one factor per axis and harmonic multiplying the
      centre's disturbance amplitudes and frequencies.
    - ``phase``: each harmonic's phase [rad]; ``bias``: constant disturbance per axis.
    - ``initial_offset``: per state component (the arm's ``[phi, phi', l, l']``), added to the
      start.
    """

    centre: Scenario
    params: ArmParams  # any NamedTuple of ranges, one per parameter of the plant
    amplitude_scale: Range
    frequency_scale: Range
    phase: Range
    bias: Range
    initial_offset: tuple[Range, ...]  # (2n,)


def _draw(key: Array, r: Range, shape, dtype) -> Array:
    u = jax.random.uniform(key, shape, dtype)
    if r.log:
        lo, hi = jnp.log(jnp.asarray(r.low, dtype)), jnp.log(jnp.asarray(r.high, dtype))
        return jnp.exp(lo + (hi - lo) * u)
    return r.low + (r.high - r.low) * u


def sample_scenarios(dist: ScenarioDistribution, key: Array, n: int) -> Scenario:
    """Draws ``n`` scenarios; every leaf of the result has a leading axis of size ``n``."""
    c = dist.centre
    dtype = jnp.asarray(c.disturbance.amplitude).dtype
    keys = jax.random.split(key, 6)
    pkeys = jax.random.split(keys[0], len(dist.params))
    params = type(dist.params)(
        *(_draw(k, r, (n,), dtype) for k, r in zip(pkeys, dist.params, strict=True))
    )
    amp0 = jnp.asarray(c.disturbance.amplitude, dtype)
    freq0 = jnp.asarray(c.disturbance.frequency, dtype)
    shape = (n, *amp0.shape)
    disturbance = Disturbance(
        bias=_draw(keys[1], dist.bias, (n, amp0.shape[0]), dtype),
        amplitude=amp0[None] * _draw(keys[2], dist.amplitude_scale, shape, dtype),
        frequency=freq0[None] * _draw(keys[3], dist.frequency_scale, shape, dtype),
        phase=_draw(keys[4], dist.phase, shape, dtype),
    )
    okeys = jax.random.split(keys[5], len(dist.initial_offset))
    offset = jnp.stack(
        [_draw(k, r, (n,), dtype) for k, r in zip(okeys, dist.initial_offset, strict=True)],
        axis=-1,
    )
    reference = jax.tree.map(lambda a: jnp.broadcast_to(a, (n, *jnp.shape(a))), c.reference)
    return Scenario(params, reference, disturbance, offset)


# ------------------------------------------------------------------ per-index draws, for evaluation


class NoiseDistribution(NamedTuple):
    """Measurement noise: the standard deviation of each state component (the arm's
    ``[phi, phi', l, l']``) seen by the controller, one :class:`Range` each (drawn once per
    scenario)."""

    std: tuple[Range, ...]  # (2n,)


def scenario_key(key: Array, index: ArrayLike) -> Array:
    """The key of scenario ``index``: ``fold_in(key, index)``."""
    return jax.random.fold_in(key, index)


def sample_scenarios_at(dist: ScenarioDistribution, key: Array, indices: ArrayLike) -> Scenario:
    """Scenarios ``indices`` (any integers, shape (n,)), scenario ``i`` drawn from
    :func:`scenario_key` ``(key, i)`` alone.

    Unlike :func:`sample_scenarios`, a scenario does not depend on how many are drawn, nor on
    how they are split into chunks or devices: scenario 7 of a million is scenario 7 of ten.
    """

    def one(i):
        s = sample_scenarios(dist, scenario_key(key, i), 1)
        return jax.tree.map(lambda a: a[0], s)

    return jax.vmap(one)(jnp.asarray(indices))


def sample_noise_at(
    noise: NoiseDistribution, key: Array, indices: ArrayLike
) -> tuple[Array, Array]:
    """Measurement noise of scenarios ``indices``: its standard deviation ``(n, 2 dof)`` and the raw
    PRNG key ``(n, 2)`` of its samples, both from :func:`scenario_key` ``(key, i)`` (independent
    of the scenario's own draws)."""
    dtype = jnp.zeros(()).dtype  # float64 under jax_enable_x64

    def one(i):
        k = scenario_key(key, i)
        skeys = jax.random.split(jax.random.fold_in(k, 1), len(noise.std))
        std = jnp.stack([_draw(sk, r, (), dtype) for sk, r in zip(skeys, noise.std, strict=True)])
        return std, jax.random.fold_in(k, 2)

    return jax.vmap(one)(jnp.asarray(indices))
