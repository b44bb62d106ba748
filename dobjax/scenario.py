"""Scenarios: reference trajectories, external disturbances and initial offsets (Section 5).

A :class:`Scenario` is a pytree of arrays, so a batch of scenarios is the same pytree with a
leading axis and ``jax.vmap`` runs them all. Per-axis arrays have one entry per position of the
plant (``dobjax.plants``), for the arm in the order ``(phi, l)``.

Reference, per axis: ``q_d(t) = offset + amplitude sin(2 pi frequency t + phase)``. The paper's is
``phi_d = pi/2 sin(2 pi t) + pi`` and ``l_d = 0.2 sin(2 pi t) + 1``.

Disturbance, per axis: ``d(t) = bias + sum_j amplitude_j sin(2 pi frequency_j t + phase_j)``.
The paper's is ``d1 = 25 sin(2 pi t) + 35 sin(20 pi t)`` and
``d2 = 25 sin(2 pi t) + 15 sin(20 pi t)``.

The initial state is the reference's ``[q_d1(0), q_d1'(0), ..., q_dn(0), q_dn'(0)]`` plus
``initial_offset`` (zero in the paper's scenario: docs/conventions.md#not-given, start on the
reference).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from dobjax.fastmath import sum_last
from dobjax.plant import ArmParams


class Reference(NamedTuple):
    """Sinusoidal reference per axis; every field has shape (n,)."""

    offset: ArrayLike
    amplitude: ArrayLike
    frequency: ArrayLike  # [Hz]
    phase: ArrayLike  # [rad]


class Disturbance(NamedTuple):
    """Sum of sinusoids per axis; ``bias`` (n,), the others (n, J) for J harmonics."""

    bias: ArrayLike
    amplitude: ArrayLike
    frequency: ArrayLike  # [Hz]
    phase: ArrayLike  # [rad]


class Scenario(NamedTuple):
    """One closed-loop experiment: the true plant, what it must track, what disturbs it."""

    params: ArmParams  # the true plant's parameters (any pytree for another plant)
    reference: Reference
    disturbance: Disturbance
    initial_offset: ArrayLike  # (2n,) added to [q_d1(0), q_d1'(0), ...]: the arm's phi, then l


class MeasurementNoise(NamedTuple):
    """Gaussian measurement noise on the state the controller sees (one draw per step).

    ``key`` is raw PRNG key data (``jax.random.PRNGKey(seed)``, shape (2,)), so a batch of noises
    is the same pytree with a leading axis, like a batch of scenarios.
    """

    std: ArrayLike  # (2n,) standard deviation per state component (the arm's [phi, phi', l, l'])
    key: Array  # (2,) uint32


class ReferenceSample(NamedTuple):
    """The reference and its first two derivatives at one instant; each (n,)."""

    q: Array
    dq: Array
    ddq: Array


def reference_at(reference: Reference, t: ArrayLike) -> ReferenceSample:
    """Evaluates ``q_d``, ``q_d'`` and ``q_d''`` at time ``t`` (analytic derivatives)."""
    w = 2.0 * jnp.pi * jnp.asarray(reference.frequency)
    arg = w * t + reference.phase
    s, c = jnp.sin(arg), jnp.cos(arg)
    a = jnp.asarray(reference.amplitude)
    return ReferenceSample(q=reference.offset + a * s, dq=a * w * c, ddq=-a * w * w * s)


def disturbance_at(disturbance: Disturbance, t: ArrayLike) -> Array:
    """Evaluates the external disturbance ``d(t)``, shape (n,)."""
    arg = 2.0 * jnp.pi * jnp.asarray(disturbance.frequency) * t + disturbance.phase
    return disturbance.bias + sum_last(disturbance.amplitude * jnp.sin(arg))


def initial_state(scenario: Scenario) -> Array:
    """The plant's state at t = 0: on the reference, plus the scenario's offset; shape (2n,)."""
    r = reference_at(scenario.reference, 0.0)
    x = jnp.stack([r.q, r.dq], axis=-1).reshape(-1)
    return x + scenario.initial_offset
