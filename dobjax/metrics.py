"""Tracking metrics (the numbers behind Section 5's claims), from a trajectory or a summary.

Every metric is a functional of the piecewise-cubic Hermite interpolant of the sampled signal
and its time derivative (tracking error ``e = q - q_d`` with ``e'``, control ``u`` with ``u'``;
see :mod:`dobjax.hermite`), so the metrics converge at the integrator's order instead of a
low-order quadrature's. :func:`summarize` reduces a :class:`~dobjax.simulation.Trajectory` to the
same :class:`~dobjax.simulation.Summary` that :func:`~dobjax.simulation.rollout_summary`
accumulates online, and :func:`from_summary` turns either into :class:`Metrics`. Errors are per
axis (the arm's phi [rad], l [m]); controls are ``[u1, ..., un]``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jax import Array

from dobjax.simulation import Summary, Trajectory, step_summary


class Metrics(NamedTuple):
    rms_error: Array  # (n,) RMS tracking error over the horizon
    rms_error_after_1s: Array  # (n,) RMS tracking error over t >= 1 s (after transients)
    mean_error_after_1s: Array  # (n,) time average of q - q_d over t >= 1 s (steady-state part)
    max_abs_error: Array  # (n,) largest |q - q_d|
    rms_control: Array  # (n,) RMS of u
    control_variation_per_s: Array  # (n,) total variation of u divided by the horizon
    diverged: Array  # () bool


def tracking_error(traj: Trajectory) -> tuple[Array, Array]:
    """``e = q - q_d`` and ``e'`` per sample, each of shape (N+1, n)."""
    return traj.x[:, 0::2] - traj.reference.q, traj.x[:, 1::2] - traj.reference.dq


def summarize(traj: Trajectory, *, settle_time: float = 1.0) -> Summary:
    """The :class:`Summary` of a trajectory (all steps at once)."""
    t = traj.t
    e, de = tracking_error(traj)
    h = jnp.diff(t)[:, None]
    after = (t[:-1] >= settle_time - 1e-9 * t[-1]).astype(t.dtype)[:, None]
    terms = step_summary(
        h, e[:-1], de[:-1], e[1:], de[1:], traj.u[:-1], traj.u_dot[:-1], traj.u[1:],
        traj.u_dot[1:], after,
    )  # fmt: skip
    sums = {k: jnp.sum(v, axis=0) for k, v in terms.items() if k != "max_abs_error"}
    sums["settle_span"] = sums["settle_span"][0]
    return Summary(
        horizon=t[-1] - t[0],
        max_abs_error=jnp.max(terms["max_abs_error"], axis=0),
        diverged=traj.diverged,
        diverged_at=traj.diverged_at,
        **sums,
    )


def from_summary(s: Summary) -> Metrics:
    """:class:`Metrics` from a summary; "after 1 s" values are NaN if the horizon is shorter."""
    span = jnp.where(s.settle_span > 0, s.settle_span, jnp.nan)
    return Metrics(
        rms_error=jnp.sqrt(s.sq_error / s.horizon),
        rms_error_after_1s=jnp.sqrt(s.sq_error_after / span),
        mean_error_after_1s=s.error_after / span,
        max_abs_error=s.max_abs_error,
        rms_control=jnp.sqrt(s.sq_control / s.horizon),
        control_variation_per_s=s.control_variation / s.horizon,
        diverged=s.diverged,
    )


def compute_metrics(traj: Trajectory, *, settle_time: float = 1.0) -> Metrics:
    """All :class:`Metrics` of one trajectory (vmap it for a batch)."""
    return from_summary(summarize(traj, settle_time=settle_time))
