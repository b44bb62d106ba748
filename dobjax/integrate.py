"""Fixed-step explicit Runge-Kutta steps for pytree states (forward Euler, Heun, classical RK4).

A vector field here is ``f(t, y) -> (y_dot, aux)``: ``aux`` is whatever the closed loop wants to
record at ``(t, y)`` (the control, the estimates). A step is
``step(f, t, y, dt) -> (y_next, aux)`` with ``aux`` from the first stage, so recording the control
costs no extra evaluation. The measured orders (1, 2, 4) are tested in tests/test_integrate.py.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax

VectorField = Callable[[Any, Any], tuple[Any, Any]]


def _axpy(y, dt, *ks_and_weights):
    def combine(yi, *ki):
        out = yi
        for w, k in zip(ks_and_weights[1::2], ki, strict=True):
            out = out + (dt * w) * k
        return out

    return jax.tree.map(combine, y, *ks_and_weights[0::2])


def euler(f: VectorField, t, y, dt):
    """Forward Euler, order 1."""
    k1, aux = f(t, y)
    return _axpy(y, dt, k1, 1.0), aux


def heun(f: VectorField, t, y, dt):
    """Heun's method (explicit trapezoid), order 2."""
    k1, aux = f(t, y)
    k2, _ = f(t + dt, _axpy(y, dt, k1, 1.0))
    return _axpy(y, dt, k1, 0.5, k2, 0.5), aux


def rk4(f: VectorField, t, y, dt):
    """The classical fourth-order Runge-Kutta method."""
    k1, aux = f(t, y)
    k2, _ = f(t + 0.5 * dt, _axpy(y, dt, k1, 0.5))
    k3, _ = f(t + 0.5 * dt, _axpy(y, dt, k2, 0.5))
    k4, _ = f(t + dt, _axpy(y, dt, k3, 1.0))
    return _axpy(y, dt, k1, 1.0 / 6.0, k2, 1.0 / 3.0, k3, 1.0 / 3.0, k4, 1.0 / 6.0), aux


INTEGRATORS = {"euler": euler, "heun": heun, "rk4": rk4}
