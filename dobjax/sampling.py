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
from dobjax.scenario import Disturbance, DisturbanceSum, Scenario, Steps, waypoints


class Range(NamedTuple):
    """A scalar range: uniform on ``[low, high]``, or log-uniform if ``log``; fixed if equal."""

    low: float
    high: float
    log: bool = False


def fixed(value: float) -> Range:
    return Range(value, value, False)


class WaypointTask(NamedTuple):
    """The nominal waypoints of a task, which :class:`TaskJitter` moves and rebuilds."""

    times: tuple  # (K,)
    positions: tuple  # (K, n)
    profile: str  # dobjax.scenario.PROFILES


class TaskJitter(NamedTuple):
    """How a task is jittered (docs/tasks.md): ``waypoint_time`` is added to every waypoint's
    time but the first, ``waypoint_position`` to every waypoint's position (each axis), the
    reference rebuilt from them (``waypoints``, the centre's nominal ones; None: the reference
    is not jittered); ``step_time`` is added to every step's time and ``step_value_scale``
    multiplies every step's value (each axis) of the centre's :class:`~dobjax.scenario.Steps`
    terms. Each draw is independent; fixed ranges at 0 (and the scale at 1) leave the task as
    it is."""

    waypoint_time: Range
    waypoint_position: Range
    step_time: Range
    step_value_scale: Range
    waypoints: WaypointTask | None = None


class ScenarioDistribution(NamedTuple):
    """Independent draws around ``centre``; disturbance amplitudes and frequencies are scaled.

    - ``params``: one range per plant parameter (the plant's parameter NamedTuple, e.g.
      :class:`~dobjax.plant.ArmParams`, holding ranges).
    - ``amplitude_scale`` / ``frequency_scale``: one factor per axis and harmonic multiplying the
      centre's disturbance amplitudes and frequencies.
    - ``phase``: each harmonic's phase [rad]; ``bias``: constant disturbance per axis.
    - ``initial_offset``: per state component (the arm's ``[phi, phi', l, l']``), added to the
      start.
    - ``task``: the jitter of the centre's task (:class:`TaskJitter`); the centre's reference and
      disturbance terms are otherwise the same in every draw.
    """

    centre: Scenario
    params: ArmParams  # any NamedTuple of ranges, one per parameter of the plant
    amplitude_scale: Range
    frequency_scale: Range
    phase: Range
    bias: Range
    initial_offset: tuple[Range, ...]  # (2n,)
    task: TaskJitter | None = None  # the jitter of the centre's task; None: none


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
    if isinstance(c.disturbance, DisturbanceSum):
        terms = jax.tree.map(lambda a: jnp.broadcast_to(a, (n, *jnp.shape(a))), c.disturbance.terms)
        disturbance = DisturbanceSum(disturbance, terms)
    if dist.task is not None:
        # a key of its own: the draws above are those of a distribution without a task
        reference, disturbance = _jitter_task(
            dist.task, jax.random.fold_in(key, TASK_STREAM), n, reference, disturbance, dtype
        )
    return Scenario(params, reference, disturbance, offset)


#: The stream of :func:`sample_scenarios`'s key that jitters the task.
TASK_STREAM = 7


def _jitter_task(task: TaskJitter, key: Array, n: int, reference, disturbance, dtype):
    """The batch's reference and disturbance with the task jittered (:class:`TaskJitter`)."""
    keys = jax.random.split(key, 4)
    if task.waypoints is not None:
        t0 = jnp.asarray(task.waypoints.times, dtype)
        p0 = jnp.asarray(task.waypoints.positions, dtype)
        dt = _draw(keys[0], task.waypoint_time, (n, t0.shape[0]), dtype).at[:, 0].set(0.0)
        dp = _draw(keys[1], task.waypoint_position, (n, *p0.shape), dtype)
        profile = task.waypoints.profile
        reference = jax.vmap(lambda t, p: waypoints(t, p, profile))(t0[None] + dt, p0[None] + dp)
    if isinstance(disturbance, DisturbanceSum):
        terms = []
        for i, term in enumerate(disturbance.terms):
            if isinstance(term, Steps):
                k1, k2 = jax.random.split(jax.random.fold_in(keys[2], i))
                times = term.times + _draw(k1, task.step_time, jnp.shape(term.times), dtype)
                scale = _draw(k2, task.step_value_scale, jnp.shape(term.values), dtype)
                term = Steps(times, term.values * scale)
            terms.append(term)
        disturbance = DisturbanceSum(disturbance.base, tuple(terms))
    return reference, disturbance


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


# ------------------------------------------------------------------ the box in unit coordinates


class Unit(NamedTuple):
    """A point of a distribution's box in unit coordinates: every drawn quantity in ``[0, 1]``
    (linear in the value for a uniform :class:`Range`, in its log for a log-uniform one).

    The fields are those :func:`sample_scenarios` draws, with their shapes (a leading batch axis
    on every leaf for a batch): ``params`` (the plant's parameter NamedTuple, one scalar each),
    ``bias`` (n,), ``amplitude_scale``, ``frequency_scale`` and ``phase`` (n, J),
    ``initial_offset`` (2n,). A fixed :class:`Range` has no freedom: :func:`scenario_at` ignores
    its coordinate (it has zero gradient) and :func:`unit_of` returns 0 for it.
    """

    params: ArmParams  # any NamedTuple of scalars, one per parameter of the plant
    bias: Array
    amplitude_scale: Array
    frequency_scale: Array
    phase: Array
    initial_offset: Array


def _value(r: Range, u: Array, dtype) -> Array:
    """The value at unit coordinate ``u``: the formula of :func:`_draw`, so that a draw is
    exactly ``_value`` of its uniform variate."""
    if r.log:
        lo, hi = jnp.log(jnp.asarray(r.low, dtype)), jnp.log(jnp.asarray(r.high, dtype))
        return jnp.exp(lo + (hi - lo) * u)
    return r.low + (r.high - r.low) * u


def _unit(r: Range, v: Array, dtype) -> Array:
    """The inverse of :func:`_value` (0 for a fixed range)."""
    v = jnp.asarray(v, dtype)
    if r.low == r.high:
        return jnp.zeros_like(v)
    if r.log:
        lo, hi = jnp.log(jnp.asarray(r.low, dtype)), jnp.log(jnp.asarray(r.high, dtype))
        return (jnp.log(v) - lo) / (hi - lo)
    return (v - r.low) / (r.high - r.low)


def _dtype(dist: ScenarioDistribution):
    return jnp.asarray(dist.centre.disturbance.amplitude).dtype


def _scale_of(value: Array, centre: Array) -> Array:
    """``value / centre`` where the centre is nonzero, else 1 (any scale gives the same 0)."""
    nz = centre != 0
    return jnp.where(nz, value / jnp.where(nz, centre, 1.0), 1.0)


def scenario_at(dist: ScenarioDistribution, u: Unit) -> Scenario:
    """The scenario at unit coordinates ``u`` (one point, no batch axis; ``jax.vmap`` it for a
    batch). Differentiable in ``u``; the reference is the centre's."""
    c, dtype = dist.centre, _dtype(dist)
    amp0 = jnp.asarray(c.disturbance.amplitude, dtype)
    freq0 = jnp.asarray(c.disturbance.frequency, dtype)
    params = type(dist.params)(
        *(_value(r, v, dtype) for r, v in zip(dist.params, u.params, strict=True))
    )
    disturbance = Disturbance(
        bias=_value(dist.bias, u.bias, dtype),
        amplitude=amp0 * _value(dist.amplitude_scale, u.amplitude_scale, dtype),
        frequency=freq0 * _value(dist.frequency_scale, u.frequency_scale, dtype),
        phase=_value(dist.phase, u.phase, dtype),
    )
    if isinstance(c.disturbance, DisturbanceSum):  # the task's terms, nominal (not in the box)
        disturbance = DisturbanceSum(disturbance, c.disturbance.terms)
    u_off = jnp.asarray(u.initial_offset)
    offset = jnp.stack(
        [_value(r, u_off[k], dtype) for k, r in enumerate(dist.initial_offset)], axis=-1
    )
    return Scenario(params, c.reference, disturbance, offset)


def unit_of(dist: ScenarioDistribution, scenario: Scenario) -> Unit:
    """The unit coordinates of ``scenario`` (one, no batch axis): the inverse of
    :func:`scenario_at` for a scenario inside the box (:func:`inside`); outside it the
    coordinates leave ``[0, 1]``."""
    c, dtype = dist.centre, _dtype(dist)
    d = scenario.disturbance
    amp0 = jnp.asarray(c.disturbance.amplitude, dtype)
    freq0 = jnp.asarray(c.disturbance.frequency, dtype)
    params = type(dist.params)(
        *(_unit(r, v, dtype) for r, v in zip(dist.params, scenario.params, strict=True))
    )
    off = jnp.asarray(scenario.initial_offset, dtype)
    return Unit(
        params=params,
        bias=_unit(dist.bias, d.bias, dtype),
        amplitude_scale=_unit(dist.amplitude_scale, _scale_of(jnp.asarray(d.amplitude), amp0),
                              dtype),
        frequency_scale=_unit(dist.frequency_scale, _scale_of(jnp.asarray(d.frequency), freq0),
                              dtype),
        phase=_unit(dist.phase, d.phase, dtype),
        initial_offset=jnp.stack(
            [_unit(r, off[k], dtype) for k, r in enumerate(dist.initial_offset)], axis=-1
        ),
    )  # fmt: skip


def unit_shape(dist: ScenarioDistribution) -> Unit:
    """A :class:`Unit` of zeros with the distribution's shapes (the box's lower corner)."""
    c, dtype = dist.centre, _dtype(dist)
    amp = jnp.asarray(c.disturbance.amplitude, dtype)
    z = jnp.zeros((), dtype)
    return Unit(
        params=type(dist.params)(*(z for _ in dist.params)),
        bias=jnp.zeros(amp.shape[:1], dtype),
        amplitude_scale=jnp.zeros(amp.shape, dtype),
        frequency_scale=jnp.zeros(amp.shape, dtype),
        phase=jnp.zeros(amp.shape, dtype),
        initial_offset=jnp.zeros((len(dist.initial_offset),), dtype),
    )


def free(dist: ScenarioDistribution) -> Unit:
    """A :class:`Unit` of booleans: True where the coordinate has freedom (its range is not
    fixed)."""
    shape = unit_shape(dist)

    def mask(r: Range, like):
        return jnp.full(jnp.shape(like), r.low != r.high)

    return Unit(
        params=type(dist.params)(
            *(mask(r, v) for r, v in zip(dist.params, shape.params, strict=True))
        ),
        bias=mask(dist.bias, shape.bias),
        amplitude_scale=mask(dist.amplitude_scale, shape.amplitude_scale),
        frequency_scale=mask(dist.frequency_scale, shape.frequency_scale),
        phase=mask(dist.phase, shape.phase),
        initial_offset=jnp.asarray([r.low != r.high for r in dist.initial_offset]),
    )


def sample_units(dist: ScenarioDistribution, key: Array, n: int) -> Unit:
    """The uniform variates behind :func:`sample_scenarios` ``(dist, key, n)``: the same keys
    and shapes, so that its draws are ``jax.vmap(scenario_at)`` of these (a leading axis of size
    ``n`` on every leaf). Fixed ranges draw too (their coordinates have no effect)."""
    shape, dtype = unit_shape(dist), _dtype(dist)
    keys = jax.random.split(key, 6)
    pkeys = jax.random.split(keys[0], len(dist.params))
    okeys = jax.random.split(keys[5], len(dist.initial_offset))
    return Unit(
        params=type(dist.params)(*(jax.random.uniform(k, (n,), dtype) for k in pkeys)),
        bias=jax.random.uniform(keys[1], (n, *shape.bias.shape), dtype),
        amplitude_scale=jax.random.uniform(keys[2], (n, *shape.amplitude_scale.shape), dtype),
        frequency_scale=jax.random.uniform(keys[3], (n, *shape.frequency_scale.shape), dtype),
        phase=jax.random.uniform(keys[4], (n, *shape.phase.shape), dtype),
        initial_offset=jnp.stack([jax.random.uniform(k, (n,), dtype) for k in okeys], axis=-1),
    )


#: How far (relative to the range's magnitude) a value may lie beyond its range and still count
#: as inside: the rounding of :func:`scenario_at` at a bound, never a real excursion.
INSIDE_RTOL = 1e-12


def inside(dist: ScenarioDistribution, scenario: Scenario) -> Array:
    """Whether ``scenario`` (one, no batch axis) lies in the distribution's box: every drawn
    quantity within its range (to :data:`INSIDE_RTOL`), and the reference the centre's. A
    boolean JAX scalar."""
    lo_s = scenario_at(dist, unit_shape(dist))
    hi_s = scenario_at(dist, jax.tree.map(jnp.ones_like, unit_shape(dist)))
    drawn = (scenario.params, scenario.disturbance, scenario.initial_offset)
    lows = (lo_s.params, lo_s.disturbance, lo_s.initial_offset)
    highs = (hi_s.params, hi_s.disturbance, hi_s.initial_offset)

    def within(v, a, b):
        v, a, b = jnp.asarray(v), jnp.asarray(a), jnp.asarray(b)
        lo, hi = jnp.minimum(a, b), jnp.maximum(a, b)
        tol = INSIDE_RTOL * jnp.maximum(jnp.abs(lo), jnp.abs(hi))
        return jnp.all((v >= lo - tol) & (v <= hi + tol))

    ok = jax.tree.leaves(jax.tree.map(within, drawn, lows, highs))
    ref = jax.tree.leaves(
        jax.tree.map(
            lambda v, c: jnp.array_equal(jnp.asarray(v), jnp.asarray(c)),
            scenario.reference, dist.centre.reference,
        )
    )  # fmt: skip
    return jnp.all(jnp.stack([*ok, *ref]))
