"""Fixed-step explicit Runge-Kutta steps for pytree states (forward Euler, Heun, classical RK4).

A vector field here is ``f(t, y) -> (y_dot, aux)``: ``aux`` is whatever the closed loop wants to
record at ``(t, y)`` (the control, the estimates). A step is
``step(f, t, y, dt, f_rest=None) -> (y_next, aux)`` with ``aux`` from the first stage, so
recording costs no extra evaluation; ``f_rest(t, y) -> y_dot``, if given, serves the later
stages (a cheaper field that does not build ``aux``). The measured orders (1, 2, 4) are tested
in tests/test_integrate.py.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax

VectorField = Callable[[Any, Any], tuple[Any, Any]]


def _combine(y, dt, ks, weights):
    def one(yi, *ki):
        out = yi
        for w, k in zip(weights, ki, strict=True):
            out = out + (dt * w) * k
        return out

    return jax.tree.map(one, y, *ks)


def _rest(f, f_rest):
    return f_rest if f_rest is not None else (lambda t, y: f(t, y)[0])


def euler(f: VectorField, t, y, dt, f_rest=None):
    """Forward Euler, order 1."""
    k1, aux = f(t, y)
    return _combine(y, dt, [k1], [1.0]), aux


def heun(f: VectorField, t, y, dt, f_rest=None):
    """Heun's method (explicit trapezoid), order 2."""
    g = _rest(f, f_rest)
    k1, aux = f(t, y)
    k2 = g(t + dt, _combine(y, dt, [k1], [1.0]))
    return _combine(y, dt, [k1, k2], [0.5, 0.5]), aux


def rk4(f: VectorField, t, y, dt, f_rest=None):
    """The classical fourth-order Runge-Kutta method."""
    g = _rest(f, f_rest)
    k1, aux = f(t, y)
    k2 = g(t + 0.5 * dt, _combine(y, dt, [k1], [0.5]))
    k3 = g(t + 0.5 * dt, _combine(y, dt, [k2], [0.5]))
    k4 = g(t + dt, _combine(y, dt, [k3], [1.0]))
    return _combine(y, dt, [k1, k2, k3, k4], [1 / 6, 1 / 3, 1 / 3, 1 / 6]), aux


INTEGRATORS = {"euler": euler, "heun": heun, "rk4": rk4}
