"""Tracking metrics (the numbers behind Section 5's claims), from a trajectory or a summary.

Every metric is a functional of the piecewise-cubic Hermite interpolant of the sampled signal
and its time derivative (tracking error ``e = q - q_d`` with ``e'``, control ``u`` with ``u'``;
see :mod:`dobjax.hermite`), so the metrics converge at the integrator's order instead of a
low-order quadrature's. :func:`summarize` reduces a :class:`~dobjax.simulation.Trajectory` to the
same :class:`~dobjax.simulation.Summary` that :func:`~dobjax.simulation.rollout_summary`
accumulates online, and :func:`from_summary` turns either into :class:`Metrics`. Errors are per
axis (the arm's phi [rad], l [m]); controls are ``[u1, ..., un]``.

The actuator's metrics, ``max_abs_control`` and ``saturated_fraction``, come from the
:class:`~dobjax.simulation.InputSummary` of ``rollout_summary(..., inputs=True)`` (or
:func:`input_summary` of a trajectory); without one they are ``None``. With a control period the
input is piecewise constant and :func:`summarize` takes ``control_period`` to integrate it
exactly, as ``rollout_summary`` does.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jax import Array

from dobjax.simulation import InputSummary, Summary, Trajectory, step_summary


class Metrics(NamedTuple):
    rms_error: Array  # (n,) RMS tracking error over the horizon
    rms_error_after_1s: Array  # (n,) RMS tracking error over t >= 1 s (after transients)
    mean_error_after_1s: Array  # (n,) time average of q - q_d over t >= 1 s (steady-state part)
    max_abs_error: Array  # (n,) largest |q - q_d|
    rms_control: Array  # (n,) RMS of u
    control_variation_per_s: Array  # (n,) total variation of u divided by the horizon
    diverged: Array  # () bool
    max_abs_control: Array | None = None  # (n,) peak |u| of the plant input (the peak torque)
    saturated_fraction: Array | None = None  # (n,) share of the horizon the input was at a limit


def tracking_error(traj: Trajectory) -> tuple[Array, Array]:
    """``e = q - q_d`` and ``e'`` per sample, each of shape (N+1, n)."""
    return traj.x[:, 0::2] - traj.reference.q, traj.x[:, 1::2] - traj.reference.dq


def summarize(
    traj: Trajectory, *, settle_time: float = 1.0, control_period: float | None = None
) -> Summary:
    """The :class:`Summary` of a trajectory (all steps at once); ``control_period`` as the
    rollout's: its held input is integrated exactly (``rollout_summary``'s docstring)."""
    t = traj.t
    e, de = tracking_error(traj)
    h = jnp.diff(t)[:, None]
    after = (t[:-1] >= settle_time - 1e-9 * t[-1]).astype(t.dtype)[:, None]
    terms = step_summary(
        h, e[:-1], de[:-1], e[1:], de[1:], traj.u[:-1], traj.u_dot[:-1], traj.u[1:],
        traj.u_dot[1:], after,
    )  # fmt: skip
    if control_period is not None:
        u0 = traj.u[:-1]
        jump = jnp.diff(traj.u, axis=0).at[-1].set(0.0)  # the jump at t = T is outside
        terms["sq_control"] = h * u0 * u0
        terms["control_variation"] = jnp.abs(jump)
        terms["sq_control_rate"] = jump * jump / control_period
    sums = {k: jnp.sum(v, axis=0) for k, v in terms.items() if k != "max_abs_error"}
    sums["settle_span"] = sums["settle_span"][0]
    return Summary(
        horizon=t[-1] - t[0],
        max_abs_error=jnp.max(terms["max_abs_error"], axis=0),
        diverged=traj.diverged,
        diverged_at=traj.diverged_at,
        **sums,
    )


def input_summary(
    traj: Trajectory, *, input_limit=None, control_period: float | None = None
) -> InputSummary:
    """The :class:`InputSummary` of a trajectory, as ``rollout_summary(..., inputs=True)``
    accumulates it: the peak of the held values with a period, else of the samples (the Hermite
    cubic's overshoot between samples is left out here), and the time at the limit (exact with
    a period, else the trapezoidal rule)."""
    h = jnp.diff(traj.t)[:, None]
    u = traj.u
    if input_limit is None:
        at = jnp.zeros_like(u)
    else:
        at = (jnp.abs(u) >= jnp.asarray(input_limit, u.dtype)[None, :]).astype(u.dtype)
    if control_period is not None:
        return InputSummary(jnp.max(jnp.abs(u[:-1]), axis=0), jnp.sum(h * at[:-1], axis=0))
    return InputSummary(jnp.max(jnp.abs(u), axis=0), jnp.sum(0.5 * h * (at[:-1] + at[1:]), axis=0))


def from_summary(s: Summary, inputs: InputSummary | None = None) -> Metrics:
    """:class:`Metrics` from a summary (and, for the actuator's metrics, an
    :class:`~dobjax.simulation.InputSummary`); "after 1 s" values are NaN if the horizon is
    shorter."""
    span = jnp.where(s.settle_span > 0, s.settle_span, jnp.nan)
    extra = {}
    if inputs is not None:
        extra = dict(
            max_abs_control=inputs.max_abs_control,
            saturated_fraction=inputs.saturated_time / s.horizon,
        )
    return Metrics(
        rms_error=jnp.sqrt(s.sq_error / s.horizon),
        rms_error_after_1s=jnp.sqrt(s.sq_error_after / span),
        mean_error_after_1s=s.error_after / span,
        max_abs_error=s.max_abs_error,
        rms_control=jnp.sqrt(s.sq_control / s.horizon),
        control_variation_per_s=s.control_variation / s.horizon,
        diverged=s.diverged,
        **extra,
    )


def compute_metrics(
    traj: Trajectory,
    *,
    settle_time: float = 1.0,
    input_limit=None,
    control_period: float | None = None,
    inputs: bool = False,
) -> Metrics:
    """All :class:`Metrics` of one trajectory (vmap it for a batch); the actuator's
    (:func:`input_summary`) with ``inputs=True``, as ``rollout_summary`` gives them."""
    s = summarize(traj, settle_time=settle_time, control_period=control_period)
    if not inputs:
        return from_summary(s)
    ins = input_summary(traj, input_limit=input_limit, control_period=control_period)
    return from_summary(s, ins)
