"""Fixed-step explicit Runge-Kutta steps for pytree states (forward Euler, Heun, classical RK4).

A vector field here is ``f(t, y) -> (y_dot, aux)``: ``aux`` is whatever the closed loop wants to
record at ``(t, y)`` (the control, the estimates). A step is
``step(f, t, y, dt, f_rest=None) -> (y_next, aux)`` with ``aux`` from the first stage, so
recording costs no extra evaluation; ``f_rest(t, y) -> y_dot``, if given, serves the later
stages (a cheaper field that does not build ``aux``). The measured orders (1, 2, 4) are tested
in tests/test_integrate.py.

:func:`explicit_rk_rolled` is the same step with the stages after the first in one
``lax.scan``: the field is traced and compiled once for them instead of once per stage, for a
plant whose dynamics are a large program (the rigid-body chain, :mod:`dobjax.plants.rigid_body`);
it equals :func:`explicit_rk` to rounding.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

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


def explicit_rk_rolled(tableau: Tableau, first, rest, t, y, dt, xs):
    """One step of ``tableau`` as :func:`explicit_rk`, the stages after the first in one
    ``lax.scan``.

    ``first(t, y) -> (y_dot, aux)`` is stage 0; ``rest(t, y, x) -> y_dot`` every later stage,
    ``x`` that stage's slice of ``xs`` (a pytree whose leaves have one row per later stage: the
    inputs at its node). Stage ``i`` adds ``(dt a_ij) k_j`` over every earlier ``j``, the zero
    coefficients included (they add zero), so the result equals :func:`explicit_rk`'s to
    rounding (the products are the same; only the order of the additions of zero differs).
    """
    s = len(tableau.nodes)
    k0, aux = first(t, y)
    if s == 1:
        return _combine(y, dt, [k0], list(tableau.b)), aux
    dtype = jnp.result_type(*jax.tree.leaves(y))
    # rows 1..s-1 of a, padded with zeros to the s - 1 earlier stages each may combine
    a = jnp.asarray([[*row, *([0.0] * (s - 1 - len(row)))] for row in tableau.a[1:]], dtype)
    nodes = jnp.asarray(tableau.nodes[1:], dtype)
    # the stages' slopes, k_0 set, one row per stage
    ks0 = jax.tree.map(lambda k: jnp.zeros((s, *jnp.shape(k)), jnp.result_type(k)).at[0].set(k), k0)

    def stage(ks, inp):
        i, a_i, c_i, x = inp

        def node(yl, kl):
            out = yl
            for j in range(s - 1):
                out = out + (dt * a_i[j]) * kl[j]
            return out

        yi = jax.tree.map(node, y, ks)
        ki = rest(t + c_i * dt, yi, x)
        return jax.tree.map(lambda kl, kn: kl.at[i].set(kn), ks, ki), None

    index = jnp.arange(1, s)
    ks, _ = jax.lax.scan(stage, ks0, (index, a, nodes, xs))
    return _combine(y, dt, [jax.tree.map(lambda kl, j=j: kl[j], ks) for j in range(s)],
                    list(tableau.b)), aux  # fmt: skip
