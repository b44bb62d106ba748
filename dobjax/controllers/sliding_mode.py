"""Sliding-mode control with a boundary layer (Section 4.3).

The paper omits the "standard design"; the one used here (Slotine and Li, Ch. 7), per axis:

    S      = e' + lambda e,                 e = q - q_d
    S'     = -kappa sat(S / (lambda b))     (the reaching law of Section 4.3)
    q''    = q_d'' - lambda e' - kappa sat(S / (lambda b))
    u      = b_n(x)^{-1} (q'' - f_n(x))     (inverse of the nominal model)

``b`` is the boundary-layer width in position (phi_b, l_b): inside the layer ``|S| <= lambda b``
the law is linear, so the steady tracking error is bounded by about ``b``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jax.typing import ArrayLike

from dobjax.controllers.base import Controller, ControlOutput, split_axes, stateless_init
from dobjax.plants.arm import ARM
from dobjax.plants.base import Plant


class SlidingModeGains(NamedTuple):
    lam: ArrayLike  # (n,) sliding-surface slopes [lambda_1, lambda_2]
    kappa: ArrayLike  # (n,) switching gains [kappa_1, kappa_2]
    boundary: ArrayLike  # (n,) boundary-layer widths [phi_b, l_b]


def sliding_surface(gains: SlidingModeGains, x, r):
    """``S = e' + lambda e`` per axis, shape (n,)."""
    q, dq = split_axes(x)
    return (dq - r.dq) + gains.lam * (q - r.q)


def sliding_mode(model, *, plant: Plant = ARM) -> Controller:
    """Builds the boundary-layer sliding-mode controller for the nominal ``model`` of ``plant``."""

    def step(gains, state, t, x, r):
        del t
        _q, dq = split_axes(x)
        s = sliding_surface(gains, x, r)
        sat = jnp.clip(s / (gains.lam * gains.boundary), -1.0, 1.0)
        v = r.ddq - gains.lam * (dq - r.dq) - gains.kappa * sat
        return ControlOutput(u=plant.inverse(model, x, v), state_dot=state, estimate=())

    return Controller(stateless_init, step)
