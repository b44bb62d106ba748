"""Tracking metrics of one trajectory (the numbers behind Section 5's claims).

Every metric is a functional of the piecewise-cubic Hermite interpolant of the sampled signal
and its time derivative (tracking error ``e = q - q_d`` with ``e'``, control ``u`` with ``u'``).
That interpolant matches the trajectory to O(dt^4), the order of RK4, so the metrics converge
with the integrator instead of with a low-order quadrature: RMS values integrate the cubic's
square exactly (4-point Gauss-Legendre per step), maxima and total variation use the cubic's
exact turning points. Errors are per axis (phi [rad], l [m]); controls are ``[u1, u2]``.
"""

from __future__ import annotations

import itertools
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jax import Array

from dobjax.simulation import Trajectory

# 4-point Gauss-Legendre rule on [0, 1]: exact for polynomials of degree 7 (a squared cubic is 6).
_GL_X, _GL_W = np.polynomial.legendre.leggauss(4)
_GL_S = 0.5 * (_GL_X + 1.0)
_GL_W = 0.5 * _GL_W


class Metrics(NamedTuple):
    rms_error: Array  # (2,) RMS tracking error over the horizon
    rms_error_after_1s: Array  # (2,) RMS tracking error over t >= 1 s (after transients)
    mean_error_after_1s: Array  # (2,) time average of q - q_d over t >= 1 s (steady-state part)
    max_abs_error: Array  # (2,) largest |q - q_d|
    rms_control: Array  # (2,) RMS of u
    control_variation_per_s: Array  # (2,) total variation of u divided by the horizon
    diverged: Array  # () bool


def tracking_error(traj: Trajectory) -> tuple[Array, Array]:
    """``e = q - q_d`` and ``e'`` per sample, each of shape (N+1, 2)."""
    e = jnp.stack([traj.x[:, 0], traj.x[:, 2]], axis=-1) - traj.reference.q
    de = jnp.stack([traj.x[:, 1], traj.x[:, 3]], axis=-1) - traj.reference.dq
    return e, de


def _cubic(t: Array, y: Array, dy: Array) -> Array:
    """Monomial coefficients ``(a0, a1, a2, a3)`` in s in [0, 1] per step; each (N, k)."""
    h = jnp.diff(t)[:, None]
    p0, p1, m0, m1 = y[:-1], y[1:], h * dy[:-1], h * dy[1:]
    return p0, m0, -3.0 * p0 - 2.0 * m0 + 3.0 * p1 - m1, 2.0 * p0 + m0 - 2.0 * p1 + m1


def _eval(c, s):
    a0, a1, a2, a3 = c
    return a0 + s * (a1 + s * (a2 + s * a3))


def _turning_points(c) -> tuple[Array, Array]:
    """The roots of the cubic's derivative, clipped into [0, 1] (0 where there is none)."""
    _, a1, a2, a3 = c
    a, b = 3.0 * a3, 2.0 * a2
    disc = b * b - 4.0 * a * a1
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    q = -0.5 * (b + jnp.where(b >= 0.0, sq, -sq))
    safe_a = jnp.where(a == 0.0, 1.0, a)
    safe_q = jnp.where(q == 0.0, 1.0, q)
    r1 = jnp.where((a != 0.0) & (disc >= 0.0), q / safe_a, 0.0)
    r2 = jnp.where((q != 0.0) & (disc >= 0.0), a1 / safe_q, 0.0)
    return jnp.clip(r1, 0.0, 1.0), jnp.clip(r2, 0.0, 1.0)


def _time_average(t: Array, c, weight: Array, power: int) -> Array:
    """Time average of the cubic to the given power over the steps where ``weight`` is 1."""
    h = jnp.diff(t)
    per_step = sum(w * _eval(c, s) ** power for s, w in zip(_GL_S, _GL_W, strict=True))
    return jnp.sum((weight * h)[:, None] * per_step, axis=0) / jnp.sum(weight * h)


def _max_abs(c) -> Array:
    r1, r2 = _turning_points(c)
    cands = jnp.stack([_eval(c, s) for s in (0.0, 1.0, r1, r2)])
    return jnp.max(jnp.abs(cands), axis=(0, 1))


def _total_variation(c) -> Array:
    r1, r2 = _turning_points(c)
    lo, hi = jnp.minimum(r1, r2), jnp.maximum(r1, r2)
    pts = [_eval(c, s) for s in (0.0, lo, hi, 1.0)]
    return jnp.sum(sum(jnp.abs(b - a) for a, b in itertools.pairwise(pts)), axis=0)


def compute_metrics(traj: Trajectory, *, settle_time: float = 1.0) -> Metrics:
    """All :class:`Metrics` of one trajectory (vmap it for a batch)."""
    t = traj.t
    e, de = tracking_error(traj)
    ce, cu = _cubic(t, e, de), _cubic(t, traj.u, traj.u_dot)
    everywhere = jnp.ones_like(t[1:])
    after = (t[:-1] >= settle_time - 1e-9 * t[-1]).astype(t.dtype)
    horizon = t[-1] - t[0]
    return Metrics(
        rms_error=jnp.sqrt(_time_average(t, ce, everywhere, 2)),
        rms_error_after_1s=jnp.sqrt(_time_average(t, ce, after, 2)),
        mean_error_after_1s=_time_average(t, ce, after, 1),
        max_abs_error=_max_abs(ce),
        rms_control=jnp.sqrt(_time_average(t, cu, everywhere, 2)),
        control_variation_per_s=_total_variation(cu) / horizon,
        diverged=traj.diverged,
    )
