"""Computed-torque control on the nominal model, without any observer (Section 3.2).

``u = b_n(x)^{-1} (q_d'' - k_v e' - k_p e - f_n(x))``: exact linearisation of the nominal model
``q'' = b_n u + f_n``; on the true plant the mismatch and the disturbance remain as ``delta``.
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
from dobjax.plant import ArmParams, nominal_inverse


class ComputedTorqueGains(NamedTuple):
    k: ArrayLike  # (4,) [k1, k2, k3, k4]: velocity and position gains of phi, then of l


def computed_torque(model: ArmParams) -> Controller:
    """Builds the computed-torque controller for the nominal ``model``."""

    def step(gains, state, t, x, r):
        del t
        q, dq = split_axes(x)
        v = pd_acceleration(gains.k, q, dq, r)
        return ControlOutput(u=nominal_inverse(model, x, v), state_dot=state, estimate=())

    return Controller(stateless_init, step)
