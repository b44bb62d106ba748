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


class Tableau(NamedTuple):
    """An explicit Runge-Kutta method: stage nodes ``c``, coefficients ``a`` and weights ``b``."""

    nodes: tuple[float, ...]
    a: tuple[tuple[float, ...], ...]  # a[i] combines stages 0..i-1 into stage i
    b: tuple[float, ...]


#: The three methods of this module as tableaus (:func:`euler`, :func:`heun` and :func:`rk4`
#: are :func:`explicit_rk` of these).
TABLEAUS = {
    "euler": Tableau((0.0,), ((),), (1.0,)),
    "heun": Tableau((0.0, 1.0), ((), (1.0,)), (0.5, 0.5)),
    "rk4": Tableau(
        (0.0, 0.5, 0.5, 1.0),
        ((), (0.5,), (0.0, 0.5), (0.0, 0.0, 1.0)),
        (1 / 6, 1 / 3, 1 / 3, 1 / 6),
    ),
}


def _stepper(tableau: Tableau, doc: str):
    def step(f: VectorField, t, y, dt, f_rest=None):
        def stage(i, t_, y_):
            if i == 0 or f_rest is None:
                return f(t_, y_)
            return f_rest(t_, y_), None

        return explicit_rk(tableau, stage, t, y, dt)

    step.__doc__ = doc
    return step


euler = _stepper(TABLEAUS["euler"], "Forward Euler, order 1.")
heun = _stepper(TABLEAUS["heun"], "Heun's method (explicit trapezoid), order 2.")
rk4 = _stepper(TABLEAUS["rk4"], "The classical fourth-order Runge-Kutta method.")


INTEGRATORS = {"euler": euler, "heun": heun, "rk4": rk4}


def explicit_rk(tableau: Tableau, f, t, y, dt):
    """One step of ``tableau`` for a field ``f(i, t, y) -> (y_dot, aux)`` told its stage ``i``.

    The stage index lets the caller hand each stage inputs it computed once (the rollout gives
    the reference and disturbance at each node) and build ``aux`` only at stage 0; zero
    coefficients are skipped.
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
