"""Scenarios: reference trajectories, external disturbances and initial offsets (Section 5).

A :class:`Scenario` is a pytree of arrays, so a batch of scenarios is the same pytree with a
leading axis and ``jax.vmap`` runs them all. Per-axis arrays have one entry per position of the
plant (``dobjax.plants``), for the arm in the order ``(phi, l)``.

Reference, per axis: ``q_d(t) = offset + amplitude sin(2 pi frequency t + phase)``. The paper's is
``phi_d = pi/2 sin(2 pi t) + pi`` and ``l_d = 0.2 sin(2 pi t) + 1``.

Disturbance, per axis: ``d(t) = bias + sum_j amplitude_j sin(2 pi frequency_j t + phase_j)``.
The paper's is ``d1 = 25 sin(2 pi t) + 35 sin(20 pi t)`` and
``d2 = 25 sin(2 pi t) + 15 sin(20 pi t)``.

Other references and disturbances (docs/tasks.md): a :class:`Piecewise` reference, a piecewise
polynomial built by :func:`waypoints` (rest-to-rest minimum-jerk moves or a C2 spline through
waypoints) or :func:`sampled` (a recorded trajectory, interpolated by a C2 cubic spline), held at
its end values outside its times; and a :class:`DisturbanceSum` of today's bias plus sinusoids
and :class:`Steps`, :class:`Ramps` and :class:`Trace` terms (:func:`with_terms`). Every kind is
evaluated by :func:`reference_at` and :func:`disturbance_at`, piecewise by ``searchsorted`` over
fixed-size arrays, so a batch of them (the same sizes) vmaps.

The initial state is the reference's ``[q_d1(0), q_d1'(0), ..., q_dn(0), q_dn'(0)]`` plus
``initial_offset`` (zero in the paper's scenario: docs/conventions.md#not-given, start on the
reference).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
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


def reference_at(reference, t: ArrayLike) -> ReferenceSample:
    """Evaluates ``q_d``, ``q_d'`` and ``q_d''`` at time ``t`` (analytic derivatives), for a
    :class:`Reference` or a :class:`Piecewise` one."""
    if isinstance(reference, Piecewise):
        return _piecewise_at(reference, t)
    w = 2.0 * jnp.pi * jnp.asarray(reference.frequency)
    arg = w * t + reference.phase
    s, c = jnp.sin(arg), jnp.cos(arg)
    a = jnp.asarray(reference.amplitude)
    return ReferenceSample(q=reference.offset + a * s, dq=a * w * c, ddq=-a * w * w * s)


def disturbance_at(disturbance, t: ArrayLike) -> Array:
    """Evaluates the external disturbance ``d(t)``, shape (n,), of any kind: a
    :class:`Disturbance`, a :class:`DisturbanceSum`, or one of its terms."""
    if isinstance(disturbance, DisturbanceSum):
        return disturbance_at(disturbance.base, t) + terms_at(disturbance.terms, t)
    if isinstance(disturbance, Steps | Ramps | Trace):
        return terms_at((disturbance,), t)
    arg = 2.0 * jnp.pi * jnp.asarray(disturbance.frequency) * t + disturbance.phase
    return disturbance.bias + sum_last(disturbance.amplitude * jnp.sin(arg))


def initial_state(scenario: Scenario) -> Array:
    """The plant's state at t = 0: on the reference, plus the scenario's offset; shape (2n,)."""
    r = reference_at(scenario.reference, 0.0)
    x = jnp.stack([r.q, r.dq], axis=-1).reshape(-1)
    return x + scenario.initial_offset


def reference_axes(reference) -> int | None:
    """The number of axes of a reference of any kind (None for a scalar one)."""
    leaf = reference.offset if isinstance(reference, Reference) else reference.coeffs
    shape = jnp.shape(leaf)
    return shape[-1] if shape else None


# ----------------------------------------------------------------------------- piecewise references


class Piecewise(NamedTuple):
    """A piecewise-polynomial reference: on ``[times[i], times[i + 1]]``,
    ``q(t) = sum_k coeffs[i, k] (t - times[i])^k`` (degree 5 at most); before ``times[0]`` and
    after ``times[-1]`` it holds its end value, with zero velocity and acceleration.

    ``times`` (K,), increasing; ``coeffs`` (K - 1, 6, n). Built by :func:`waypoints` or
    :func:`sampled`; a batch is the same tuple with a leading axis (the same K).
    """

    times: ArrayLike
    coeffs: ArrayLike


def _horner(c, tau):
    """``sum_k c[k] tau^k`` over the first axis of ``c``."""
    out = c[-1]
    for k in range(c.shape[0] - 2, -1, -1):
        out = out * tau + c[k]
    return out


def _piecewise_at(ref: Piecewise, t) -> ReferenceSample:
    times, coeffs = jnp.asarray(ref.times), jnp.asarray(ref.coeffs)
    t = jnp.asarray(t, times.dtype)
    tc = jnp.clip(t, times[0], times[-1])
    i = jnp.clip(jnp.searchsorted(times, tc, side="right") - 1, 0, times.shape[0] - 2)
    tau = tc - times[i]
    c = coeffs[i]  # (6, n)
    deg = jnp.arange(c.shape[0], dtype=c.dtype)[:, None]
    c1 = (deg * c)[1:]
    c2 = (deg[:-1] * c1)[1:]
    inside = (t >= times[0]) & (t <= times[-1])
    zero = jnp.zeros_like(c[0])
    return ReferenceSample(
        q=_horner(c, tau),
        dq=jnp.where(inside, _horner(c1, tau), zero),
        ddq=jnp.where(inside, _horner(c2, tau), zero),
    )


def _is_concrete(*xs) -> bool:
    return not any(isinstance(x, jax.core.Tracer) for x in xs)


def _check_knots(times, values, what: str, least: int = 2) -> None:
    """Shapes, and (for concrete arrays) finite values and increasing times: ValueError."""
    if np.ndim(times) != 1 or np.ndim(values) != 2 or np.shape(values)[0] != np.shape(times)[0]:
        raise ValueError(
            f"{what}: times must have shape (K,) and values (K, n), got {np.shape(times)} and "
            f"{np.shape(values)}"
        )
    if np.shape(times)[0] < least:
        raise ValueError(f"{what}: needs at least {least} points, got {np.shape(times)[0]}")
    if _is_concrete(times, values):
        t, v = np.asarray(times, float), np.asarray(values, float)
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(v))):
            raise ValueError(f"{what}: times and values must be finite (no NaN or inf)")
        if not np.all(np.diff(t) > 0):
            i = int(np.argmax(~(np.diff(t) > 0)))
            raise ValueError(
                f"{what}: times must increase, but times[{i + 1}] = {t[i + 1]:g} follows "
                f"times[{i}] = {t[i]:g}"
            )


def _spline_moments(times, values, clamped: bool):
    """The second derivatives ``M`` (K, n) of the cubic spline through ``values`` at ``times``:
    zero end velocities (``clamped``) or zero end accelerations (natural)."""
    h = jnp.diff(times)
    y = values
    slope = jnp.diff(y, axis=0) / h[:, None]  # (K-1, n)
    zero = jnp.zeros((1,), times.dtype)
    if clamped:
        d = 2.0 * jnp.concatenate([h[:1], h[:-1] + h[1:], h[-1:]])
        du = jnp.concatenate([h, zero])
        dl = jnp.concatenate([zero, h])
        rhs = 6.0 * jnp.concatenate([slope[:1], slope[1:] - slope[:-1], -slope[-1:]], axis=0)
    else:
        one = jnp.ones((1,), times.dtype)
        d = jnp.concatenate([one, 2.0 * (h[:-1] + h[1:]), one])
        du = jnp.concatenate([zero, h[1:], zero])
        dl = jnp.concatenate([zero, h[:-1], zero])
        zrow = jnp.zeros_like(y[:1])
        rhs = jnp.concatenate([zrow, 6.0 * (slope[1:] - slope[:-1]), zrow], axis=0)
    return jax.lax.linalg.tridiagonal_solve(dl, d, du, rhs)


def _cubic_coeffs(times, values, m):
    """Power-basis coefficients (K - 1, 6, n) of the cubic spline with moments ``m``."""
    h = jnp.diff(times)[:, None]
    y0, y1, m0, m1 = values[:-1], values[1:], m[:-1], m[1:]
    c1 = (y1 - y0) / h - h * (2.0 * m0 + m1) / 6.0
    c3 = (m1 - m0) / (6.0 * h)
    z = jnp.zeros_like(y0)
    return jnp.stack([y0, c1, 0.5 * m0, c3, z, z], axis=1)


#: The profiles of :func:`waypoints`.
PROFILES = ("min_jerk", "spline")


def waypoints(times: ArrayLike, positions: ArrayLike, profile: str = "min_jerk") -> Piecewise:
    """A reference through ``positions`` (K, n) at ``times`` (K,), increasing.

    - ``"min_jerk"``: rest-to-rest moves, on each interval the quintic
      ``p_i + (p_{i+1} - p_i) (10 s^3 - 15 s^4 + 6 s^5)``, ``s = (t - t_i) / (t_{i+1} - t_i)``:
      zero velocity and acceleration at every waypoint;
    - ``"spline"``: the C2 cubic spline through them with zero velocity at the first and the
      last (so it starts and ends at rest, and holding the end is C1), not at rest between.

    Pure JAX: jit, vmap and grad (in the times and positions) go through it.
    """
    if profile not in PROFILES:
        raise ValueError(f"profile must be one of {list(PROFILES)}, got {profile!r}")
    _check_knots(times, positions, "waypoints")
    t = jnp.asarray(times)
    dtype = jnp.result_type(t, jnp.asarray(positions), float)
    t, p = t.astype(dtype), jnp.asarray(positions, dtype)
    if profile == "spline":
        return Piecewise(t, _cubic_coeffs(t, p, _spline_moments(t, p, clamped=True)))
    h = jnp.diff(t)[:, None]
    dp = jnp.diff(p, axis=0)
    z = jnp.zeros_like(dp)
    coeffs = jnp.stack([p[:-1], z, z, 10.0 * dp / h**3, -15.0 * dp / h**4, 6.0 * dp / h**5], 1)
    return Piecewise(t, coeffs)


def sampled(times: ArrayLike, q: ArrayLike) -> Piecewise:
    """A recorded trajectory ``q`` (K, n) at ``times`` (K,), increasing: the natural cubic
    spline through the samples (continuous q, q', q''; zero acceleration at both ends), its
    derivatives the interpolant's."""
    _check_knots(times, q, "sampled trajectory")
    t = jnp.asarray(times)
    dtype = jnp.result_type(t, jnp.asarray(q), float)
    t, y = t.astype(dtype), jnp.asarray(q, dtype)
    return Piecewise(t, _cubic_coeffs(t, y, _spline_moments(t, y, clamped=False)))


# ----------------------------------------------------------------------------- disturbance terms


class Steps(NamedTuple):
    """Steps: from ``times[s]`` on (t >= times[s]), ``values[s]`` is added; times (S,),
    values (S, n)."""

    times: ArrayLike
    values: ArrayLike


class Ramps(NamedTuple):
    """Ramps: 0 until ``start[r]``, rising linearly to ``values[r]`` at ``end[r]`` and held there;
    start, end (R,) with end > start, values (R, n)."""

    start: ArrayLike
    end: ArrayLike
    values: ArrayLike


class Trace(NamedTuple):
    """A sampled disturbance trace, interpolated linearly between its ``times`` (K,) and held at
    its end values outside them; values (K, n)."""

    times: ArrayLike
    values: ArrayLike


class DisturbanceSum(NamedTuple):
    """Today's bias plus sinusoids (``base``) and further terms (a tuple of :class:`Steps`,
    :class:`Ramps`, :class:`Trace`), all added. ``bias``, ``amplitude``, ``frequency`` and
    ``phase`` read the base's, so code written for a :class:`Disturbance` reads it too."""

    base: Disturbance
    terms: tuple

    @property
    def bias(self):
        return self.base.bias

    @property
    def amplitude(self):
        return self.base.amplitude

    @property
    def frequency(self):
        return self.base.frequency

    @property
    def phase(self):
        return self.base.phase


def with_terms(base, *terms) -> DisturbanceSum:
    """``base`` (a :class:`Disturbance` or a :class:`DisturbanceSum`) plus ``terms``."""
    if isinstance(base, DisturbanceSum):
        return DisturbanceSum(base.base, (*base.terms, *terms))
    for term in terms:
        if not isinstance(term, Steps | Ramps | Trace):
            raise ValueError(f"a disturbance term is Steps, Ramps or Trace, got {type(term)}")
    return DisturbanceSum(base, tuple(terms))


def steps(times: ArrayLike, values: ArrayLike) -> Steps:
    """:class:`Steps` (checked: shapes, finite values)."""
    _check_knots(times, values, "steps", least=1)
    return Steps(jnp.asarray(times, float), jnp.asarray(values, float))


def ramps(start: ArrayLike, end: ArrayLike, values: ArrayLike) -> Ramps:
    """:class:`Ramps` (checked: shapes, ``end > start``)."""
    _check_knots(start, values, "ramps", least=1)
    if np.shape(end) != np.shape(start):
        raise ValueError(f"ramps: start and end must have the same shape, got {np.shape(start)} "
                         f"and {np.shape(end)}")  # fmt: skip
    if _is_concrete(start, end) and not np.all(np.asarray(end) > np.asarray(start)):
        raise ValueError("ramps: every ramp must end after it starts (end > start)")
    return Ramps(jnp.asarray(start, float), jnp.asarray(end, float), jnp.asarray(values, float))


def trace(times: ArrayLike, values: ArrayLike) -> Trace:
    """:class:`Trace` (checked: shapes, finite values, increasing times, 2 points at least)."""
    _check_knots(times, values, "disturbance trace")
    return Trace(jnp.asarray(times, float), jnp.asarray(values, float))


def _term_at(term, t):
    if isinstance(term, Steps):
        on = (t >= jnp.asarray(term.times)).astype(jnp.asarray(term.values).dtype)
        return jnp.sum(on[:, None] * term.values, axis=0)
    if isinstance(term, Ramps):
        start, end = jnp.asarray(term.start), jnp.asarray(term.end)
        s = jnp.clip((t - start) / (end - start), 0.0, 1.0)
        return jnp.sum(s[:, None] * term.values, axis=0)
    values = jnp.asarray(term.values)
    return jax.vmap(lambda v: jnp.interp(t, jnp.asarray(term.times), v), in_axes=1)(values)


def terms_at(terms: tuple, t: ArrayLike) -> Array | float:
    """The sum of the disturbance terms at ``t`` (0.0 for none)."""
    out = 0.0
    for term in terms:
        out = out + _term_at(term, t)
    return out
