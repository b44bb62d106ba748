"""Computed-torque control on the nominal model, without any observer (Section 3.2).

``u = b_n(x)^{-1} (q_d'' - k_v e' - k_p e - f_n(x))``: exact linearisation of the nominal model
``q'' = b_n u + f_n`` (for any plant: its nominal inverse, ``dobjax.plants``); on the true plant
the mismatch and the disturbance remain as ``delta``.
"""

from __future__ import annotations

from typing import NamedTuple

from jax.typing import ArrayLike

from dobjax.controllers.base import (
    Controller,
    ControlOutput,
    pd_acceleration,
    split_axes,
    stateless_init,
)
from dobjax.plants.arm import ARM
from dobjax.plants.base import Plant


class ComputedTorqueGains(NamedTuple):
    k: ArrayLike  # (2n,) [k1, k2, ...]: velocity and position gains of each axis in turn


def computed_torque(model, *, plant: Plant = ARM) -> Controller:
    """Builds the computed-torque controller for the nominal ``model`` of ``plant``."""

    def step(gains, state, t, x, r):
        del t
        q, dq = split_axes(x)
        v = pd_acceleration(gains.k, q, dq, r)
        return ControlOutput(u=plant.inverse(model, x, v), state_dot=state, estimate=())

    return Controller(stateless_init, step)
