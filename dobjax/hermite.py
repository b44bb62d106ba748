"""Functionals of piecewise-cubic Hermite interpolants, one step at a time.

Between two samples ``(p0, m0)`` and ``(p1, m1)`` (value and time derivative) a step of length
``h`` holds the cubic ``p(s) = a0 + a1 s + a2 s^2 + a3 s^3``, ``s in [0, 1]``, that matches
both. It agrees with a smooth signal to O(h^4), the order of RK4, so integrals, maxima and total
variations taken from it converge at the integrator's order. Every function here works per step
and broadcasts over leading axes, so a whole trajectory (steps on axis 0) and an online
accumulation inside ``lax.scan`` (one step at a time) use the same code.
"""

from __future__ import annotations

import itertools

import jax.numpy as jnp
import numpy as np
from jax import Array

# 4-point Gauss-Legendre rule on [0, 1]: exact for polynomials of degree 7 (a squared cubic is 6).
_GL_X, _GL_W = np.polynomial.legendre.leggauss(4)
GL_NODES = tuple(float(s) for s in 0.5 * (_GL_X + 1.0))  # Python floats: weakly typed
GL_WEIGHTS = tuple(float(w) for w in 0.5 * _GL_W)


def cubic(h, p0, m0, p1, m1) -> tuple[Array, Array, Array, Array]:
    """Monomial coefficients ``(a0, a1, a2, a3)`` in ``s = (t - t0) / h``."""
    m0, m1 = h * m0, h * m1
    return p0, m0, -3.0 * p0 - 2.0 * m0 + 3.0 * p1 - m1, 2.0 * p0 + m0 - 2.0 * p1 + m1


def evaluate(c, s):
    a0, a1, a2, a3 = c
    return a0 + s * (a1 + s * (a2 + s * a3))


def integral_of_power(h, c, power: int) -> Array:
    """``integral of p(t)^power dt`` over the step, in closed form for powers 1 and 2.

    Higher powers use the 4-point Gauss-Legendre rule (exact up to degree 7, so power 2 too).
    """
    a0, a1, a2, a3 = c
    if power == 1:
        return h * (a0 + a1 / 2.0 + a2 / 3.0 + a3 / 4.0)
    if power == 2:
        return h * (
            a0 * (a0 + a1 + (2.0 / 3.0) * a2 + 0.5 * a3)
            + a1 * ((1.0 / 3.0) * a1 + 0.5 * a2 + 0.4 * a3)
            + a2 * (0.2 * a2 + (1.0 / 3.0) * a3)
            + (1.0 / 7.0) * a3 * a3
        )
    return h * sum(w * evaluate(c, s) ** power for s, w in zip(GL_NODES, GL_WEIGHTS, strict=True))


def turning_points(c) -> tuple[Array, Array]:
    """The roots of ``p'(s)``, clipped into [0, 1]; 0 where there is none."""
    _, a1, a2, a3 = c
    a, b = 3.0 * a3, 2.0 * a2
    disc = b * b - 4.0 * a * a1
    # sqrt only where disc > 0: sqrt(max(disc, 0)) has an infinite derivative wherever disc <= 0
    # (no turning point), and 0 * inf made every reverse-mode gradient of these metrics NaN
    real = disc > 0.0
    sq = jnp.where(real, jnp.sqrt(jnp.where(real, disc, 1.0)), 0.0)
    q = -0.5 * (b + jnp.where(b >= 0.0, sq, -sq))
    safe_a = jnp.where(a == 0.0, 1.0, a)
    safe_q = jnp.where(q == 0.0, 1.0, q)
    r1 = jnp.where((a != 0.0) & (disc >= 0.0), q / safe_a, 0.0)
    r2 = jnp.where((q != 0.0) & (disc >= 0.0), a1 / safe_q, 0.0)
    return jnp.clip(r1, 0.0, 1.0), jnp.clip(r2, 0.0, 1.0)


def max_abs(c) -> Array:
    """``max |p(s)|`` over the step (at its ends or its turning points)."""
    r1, r2 = turning_points(c)
    values = [jnp.abs(evaluate(c, s)) for s in (0.0, 1.0, r1, r2)]
    return jnp.maximum(jnp.maximum(values[0], values[1]), jnp.maximum(values[2], values[3]))


def total_variation(c) -> Array:
    """``integral of |p'(t)| dt`` over the step: exact, the cubic is monotone between turns."""
    r1, r2 = turning_points(c)
    points = [evaluate(c, s) for s in (0.0, jnp.minimum(r1, r2), jnp.maximum(r1, r2), 1.0)]
    return sum(jnp.abs(b - a) for a, b in itertools.pairwise(points))
