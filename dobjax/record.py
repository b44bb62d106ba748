"""What a simulation records: folds over the closed loop's samples (:func:`dobjax.simulate`).

A record is an object with three methods, the fold the scan runs once per step:

- ``init(run) -> acc``: the accumulator before the first sample (``run`` is the :class:`Run`);
- ``update(run, acc, k, t, x, sample) -> (acc, out)``: at the sample of step ``k`` (``t = k dt``,
  plant state ``x``, the :class:`Sample` of control, its time derivative, estimates and
  reference); ``out`` is stacked over the steps (the scan's ``ys``);
- ``finish(run, acc, outs, final, end) -> result``: the result, from the last accumulator, the
  stacked outputs of steps ``0..N-1``, the output at ``t = N dt`` and the :class:`End` (the
  closed loop's end state and its divergence flags).

``samples`` says whether ``update`` needs the sample at all (:class:`SaveFinal` does not: the
rollout then builds none, the same work as a plain ODE solve). Four come with the package:
:class:`SaveTrajectory` (the sampled :class:`Trajectory`), :class:`SaveSummary` (running
integrals, a :class:`Summary` whose memory does not grow with the horizon), :class:`SaveInputs`
(the plant input's peak and time at the limit, an :class:`InputSummary`) and :class:`SaveFinal`
(the :class:`FinalState`). A dict of records records each of them (a dict of results).

The integrals are those of the piecewise-cubic Hermite interpolant of each signal and its time
derivative (:mod:`dobjax.hermite`), so the metrics converge at the integrator's order.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from dobjax import hermite
from dobjax.controllers.base import split_axes
from dobjax.scenario import ReferenceSample


class Run(NamedTuple):
    """The static facts of one simulation that a record may read."""

    steps: int  # N
    dt: float  # [s]
    horizon: float  # [s], N dt
    dof: int  # positions of the plant (n)
    period_steps: int | None  # steps per control period; None: the continuous-time loop
    input_limit: Array | None  # (n,) the actuator's bound, or None
    dtype: Any


class Sample(NamedTuple):
    """What the loop gives a record at the start of each step (and at ``t = N dt``)."""

    u: Array  # (n,) plant input (after the actuator's limit)
    u_dot: Array  # (n,) its time derivative along the flow (0 for a held input)
    estimate: Any  # the controller's estimates
    reference: ReferenceSample  # fields (n,)


class End(NamedTuple):
    """Where the simulation ended."""

    x: Array  # (2n,) plant state at t = N dt (frozen at the divergence if it diverged)
    controller_state: Any
    diverged: Array  # () bool: non-finite, or out of the plant's valid region
    diverged_at: Array  # () time of divergence, +inf if none


class Trajectory(NamedTuple):
    """A rollout sampled at ``N + 1`` instants ``t = 0, dt, ..., N dt``."""

    t: Array  # (N+1,)
    x: Array  # (N+1, 2n) plant state (the arm's [phi, phi', l, l'])
    reference: ReferenceSample  # fields (N+1, n)
    u: Array  # (N+1, n) plant input
    u_dot: Array  # (N+1, n) its time derivative along the closed-loop flow
    estimate: Any  # controller estimates, leading axis N+1
    diverged: Array  # () bool: the state became non-finite or left the plant's valid region
    diverged_at: Array  # () time of divergence, +inf if it never diverged


class FinalState(NamedTuple):
    """Where a rollout ends: the closed loop's state at ``t = N dt`` and its divergence flag."""

    x: Array  # (2n,) plant state (frozen at the divergence if it diverged)
    controller_state: Any  # the controller's state (observer states, estimates)
    diverged: Array  # () bool
    diverged_at: Array  # () time of divergence, +inf if it never diverged


class Summary(NamedTuple):
    """Running integrals of one rollout over the Hermite-cubic interpolant (``dobjax.hermite``).

    ``dobjax.metrics.summarize`` computes the same from a :class:`Trajectory`.
    """

    horizon: Array  # () T
    settle_span: Array  # () length of the interval t >= settle_time
    sq_error: Array  # (n,) integral of e^2 over [0, T]
    sq_error_after: Array  # (n,) integral of e^2 over t >= settle_time
    error_after: Array  # (n,) integral of e over t >= settle_time
    max_abs_error: Array  # (n,)
    sq_control: Array  # (n,) integral of u^2
    control_variation: Array  # (n,) integral of |u'|
    sq_control_rate: Array  # (n,) integral of u'^2
    diverged: Array  # () bool
    diverged_at: Array  # () time of divergence, +inf if none


class InputSummary(NamedTuple):
    """What a rollout's plant input did (:class:`SaveInputs`); kept apart from :class:`Summary`,
    whose fields the recorded regression data fix."""

    max_abs_control: Array  # (n,) largest |u| of the plant input
    saturated_time: Array  # (n,) time the input spent at its limit (0 without a limit)


def step_summary(h, e0, de0, e1, de1, u0, du0, u1, du1, after):
    """One step's contributions to a :class:`Summary` (``after``: 1 if the step counts as
    t >= settle_time, else 0). Broadcasts over leading axes (axis 0 = steps for a trajectory)."""
    ce = hermite.cubic(h, e0, de0, e1, de1)
    cu = hermite.cubic(h, u0, du0, u1, du1)
    sq_e = hermite.integral_of_power(h, ce, 2)
    return dict(
        sq_error=sq_e,
        sq_error_after=after * sq_e,
        error_after=after * hermite.integral_of_power(h, ce, 1),
        max_abs_error=hermite.max_abs(ce),
        sq_control=hermite.integral_of_power(h, cu, 2),
        control_variation=hermite.total_variation(cu),
        sq_control_rate=0.5 * h * (du0**2 + du1**2),
        settle_span=after * h,
    )


def _errors(x, r: ReferenceSample):
    q, dq = split_axes(x)
    return q - r.q, dq - r.dq


def _fold(sums: dict, terms: dict, use, peaks: tuple[str, ...]) -> dict:
    """``sums`` plus ``use`` times each term, or the larger of the two for the ``peaks``."""
    return {
        key: jnp.maximum(sums[key], use * v) if key in peaks else sums[key] + use * v
        for key, v in terms.items()
        if key in sums
    }


@dataclass(frozen=True)
class SaveTrajectory:
    """Record every sample: a :class:`Trajectory` of ``N + 1`` instants."""

    samples = True

    def init(self, run: Run):
        return ()

    def update(self, run: Run, acc, k, t, x, sample: Sample):
        return acc, (x, sample)

    def finish(self, run: Run, acc, outs, final, end: End) -> Trajectory:
        def append(seq, last):
            return jax.tree.map(lambda s, v: jnp.concatenate([s, v[None]], axis=0), seq, last)

        xs, samples = outs
        x_final, sample_final = final
        x = append(xs, x_final)
        sample = append(samples, sample_final)
        t = jnp.arange(run.steps + 1, dtype=x.dtype) * jnp.asarray(run.dt, x.dtype)
        return Trajectory(
            t, x, sample.reference, sample.u, sample.u_dot, sample.estimate, end.diverged,
            end.diverged_at,
        )  # fmt: skip


@dataclass(frozen=True)
class SaveFinal:
    """Record nothing along the way: the :class:`FinalState` only."""

    samples = False

    def init(self, run: Run):
        return ()

    def update(self, run: Run, acc, k, t, x, sample):
        return acc, ()

    def finish(self, run: Run, acc, outs, final, end: End) -> FinalState:
        return FinalState(end.x, end.controller_state, end.diverged, end.diverged_at)


@dataclass(frozen=True)
class SaveSummary:
    """Record the running integrals of a :class:`Summary`; ``settle_time`` starts the "after
    transients" interval.

    ``sq_control_rate`` uses the trapezoidal rule (it needs ``u''``, which is not recorded). With
    a sampled-data controller the input is piecewise constant (ZOH) and its integrals are exact:
    ``sq_control`` sums ``dt u^2`` of each held value, ``control_variation`` sums the jumps at the
    sample instants inside ``(0, T)``, and ``sq_control_rate`` is the discrete rate's
    ``sum (delta u / T_s)^2 T_s`` over those jumps (``T_s`` the period). The error integrals keep
    the Hermite cubics of ``e`` (the plant state stays smooth).
    """

    settle_time: float = 1.0
    samples = True

    def init(self, run: Run):
        z = jnp.zeros(run.dof, run.dtype)
        keys = ("sq_error", "sq_error_after", "error_after", "max_abs_error", "sq_control",
                "control_variation", "sq_control_rate")  # fmt: skip
        return (z, z, z, z), {key: z for key in keys}

    def update(self, run: Run, acc, k, t, x, sample: Sample):
        prev, sums = acc
        h = run.dt
        e, de = _errors(x, sample.reference)
        cur = (e, de, sample.u, sample.u_dot)
        after = (t - h >= self.settle_time - 1e-9 * run.horizon).astype(t.dtype)
        terms = step_summary(h, *prev[:2], *cur[:2], *prev[2:], *cur[2:], after)
        if run.period_steps is not None:
            u0, u1 = prev[2], cur[2]
            inside = (k < run.steps).astype(t.dtype)  # a jump at t = T is outside the horizon
            jump = u1 - u0
            terms["sq_control"] = h * u0 * u0
            terms["control_variation"] = inside * jnp.abs(jump)
            terms["sq_control_rate"] = inside * jump * jump / (run.period_steps * h)
        use = (k > 0).astype(t.dtype)
        return (cur, _fold(sums, terms, use, ("max_abs_error",))), ()

    def finish(self, run: Run, acc, outs, final, end: End) -> Summary:
        _, sums = acc
        dtype = end.diverged_at.dtype
        return Summary(
            horizon=jnp.asarray(run.steps * run.dt, dtype),
            settle_span=_settle_span(run.steps, run.dt, self.settle_time, run.horizon, dtype),
            diverged=end.diverged,
            diverged_at=end.diverged_at,
            **sums,
        )


@dataclass(frozen=True)
class SaveInputs:
    """Record what the plant input did: an :class:`InputSummary`.

    The largest ``|u|`` is the Hermite cubic's maximum (at most the actuator's limit) in the
    continuous loop, the largest held value with a sampled-data controller; the time at the
    limit is the trapezoidal rule on the indicator ``|u| >= limit`` of the samples in the
    continuous loop, exact with a period.
    """

    samples = True

    def init(self, run: Run):
        z = jnp.zeros(run.dof, run.dtype)
        return (z, z), {"max_abs_control": z, "saturated_time": z}

    def update(self, run: Run, acc, k, t, x, sample: Sample):
        (u0, du0), sums = acc
        h, limit = run.dt, run.input_limit

        def at_limit(u):
            if limit is None:
                return jnp.zeros_like(u)
            return (jnp.abs(u) >= limit.astype(u.dtype)).astype(u.dtype)

        if run.period_steps is not None:
            terms = {"max_abs_control": jnp.abs(u0), "saturated_time": h * at_limit(u0)}
        else:
            peak = hermite.max_abs(hermite.cubic(h, u0, du0, sample.u, sample.u_dot))
            terms = {
                "max_abs_control": peak if limit is None else jnp.minimum(peak, limit),
                "saturated_time": 0.5 * h * (at_limit(u0) + at_limit(sample.u)),
            }
        use = (k > 0).astype(t.dtype)
        return ((sample.u, sample.u_dot), _fold(sums, terms, use, ("max_abs_control",))), ()

    def finish(self, run: Run, acc, outs, final, end: End) -> InputSummary:
        return InputSummary(**acc[1])


class Several:
    """A dict of records as one record: a dict of their results."""

    def __init__(self, records: dict):
        self.records = dict(records)
        self.samples = any(r.samples for r in self.records.values())

    def init(self, run: Run):
        return {k: r.init(run) for k, r in self.records.items()}

    def update(self, run: Run, acc, k, t, x, sample):
        pairs = {n: r.update(run, acc[n], k, t, x, sample) for n, r in self.records.items()}
        return {n: p[0] for n, p in pairs.items()}, {n: p[1] for n, p in pairs.items()}

    def finish(self, run: Run, acc, outs, final, end: End) -> dict:
        return {
            n: r.finish(run, acc[n], outs[n], None if final is None else final[n], end)
            for n, r in self.records.items()
        }


def as_record(record):
    """A record, or a dict of records as one (:class:`Several`)."""
    if isinstance(record, dict):
        return Several(record)
    for method in ("init", "update", "finish"):
        if not callable(getattr(record, method, None)):
            raise TypeError(
                f"record must have init, update and finish (dobjax.record), got "
                f"{type(record).__name__}"
            )
    return record


def _settle_span(n, dt, settle_time, horizon, dtype):
    """``settle_span`` of :class:`SaveSummary`, known before the rollout: the sum, in order
    and in ``dtype``, of ``h`` over the steps ``k = 1..n`` whose start ``t_k - h`` is after
    ``settle_time``, with ``t_k`` as the scan computes it (not a carry of the scan, so the
    scan's fixed points need not find out that it depends on nothing)."""
    dtype = np.dtype(dtype)
    h = np.asarray(dt, dtype)
    t = np.arange(1, n + 1, dtype=dtype) * h
    after = (t - h >= np.asarray(settle_time - 1e-9 * horizon, dtype)).astype(dtype)
    return jnp.asarray(np.cumsum(after * h, dtype=dtype)[-1] if n else 0.0, dtype)
