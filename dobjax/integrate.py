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
from typing import Any, NamedTuple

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


class Tableau(NamedTuple):
    """An explicit Runge-Kutta method: stage nodes ``c``, coefficients ``a`` and weights ``b``."""

    nodes: tuple[float, ...]
    a: tuple[tuple[float, ...], ...]  # a[i] combines stages 0..i-1 into stage i
    b: tuple[float, ...]


#: The same three methods as tableaus, for :func:`explicit_rk`.
TABLEAUS = {
    "euler": Tableau((0.0,), ((),), (1.0,)),
    "heun": Tableau((0.0, 1.0), ((), (1.0,)), (0.5, 0.5)),
    "rk4": Tableau(
        (0.0, 0.5, 0.5, 1.0),
        ((), (0.5,), (0.0, 0.5), (0.0, 0.0, 1.0)),
        (1 / 6, 1 / 3, 1 / 3, 1 / 6),
    ),
}


def explicit_rk(tableau: Tableau, f, t, y, dt):
    """One step of ``tableau`` for a field ``f(i, t, y) -> (y_dot, aux)`` told its stage ``i``.

    The stage index lets the caller hand each stage inputs it computed once (the rollout gives
    the reference and disturbance at each node) and build ``aux`` only at stage 0. The
    arithmetic is that of :func:`euler`, :func:`heun` and :func:`rk4` (zero coefficients are
    skipped), so both forms give the same numbers.
    """
    ks, aux = [], None
    for i, (c, a) in enumerate(zip(tableau.nodes, tableau.a, strict=True)):
        pairs = [(w, k) for w, k in zip(a, ks, strict=False) if w != 0.0]
        yi = _combine(y, dt, [k for _, k in pairs], [w for w, _ in pairs]) if pairs else y
        k_i, aux_i = f(i, t + c * dt if c else t, yi)
        if i == 0:
            aux = aux_i
        ks.append(k_i)
    return _combine(y, dt, ks, list(tableau.b)), aux
