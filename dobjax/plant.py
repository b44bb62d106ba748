"""The telescopic robot arm of Section 4.1 (the corrected equations: docs/conventions.md#arm-model).

State ``x = [phi, phi', l, l']``, input ``u = [u1, u2]`` (actuator currents), disturbance
``d = [d1, d2]`` (accelerations):

    phi'' = alpha_m u1 / (M l^2) - (alpha_f / (M l^2) + 2 l'/l) phi' - alpha_s / (M l^2) phi
            - (g / l) sin(phi) - d1
    l''   = k_m u2 / M - (k_f / M) l' - (k_s / M - phi'^2) l + g cos(phi) - d2

The same equations, split as ``q'' = b(q) u + f(q, q') - d``, give the nominal-model inverse
used by the computed-torque controllers of Section 3.2 (:func:`input_gain`, :func:`drift`).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from dobjax.fastmath import sincos, stack, unstack


class ArmParams(NamedTuple):
    """Physical parameters of the arm (Section 4.1). Every leaf may carry a batch axis."""

    M: ArrayLike  # payload mass [kg]
    alpha_m: ArrayLike  # joint actuator constant: torque = alpha_m u1
    alpha_s: ArrayLike  # joint stiffness
    alpha_f: ArrayLike  # joint viscous friction
    k_m: ArrayLike  # arm actuator constant: force = k_m u2
    k_s: ArrayLike  # arm stiffness
    k_f: ArrayLike  # arm viscous friction
    g: ArrayLike = 9.81  # gravity [m/s^2] (not given in the paper, docs/conventions.md#not-given)


def input_gain(params: ArmParams, x: Array) -> Array:
    """``b(x)`` in ``q'' = b u + f - d``: ``[alpha_m / (M l^2), k_m / M]``, shape (2,)."""
    l = x[2]
    return stack([params.alpha_m / (params.M * l**2), params.k_m / params.M * jnp.ones_like(l)])


def drift(params: ArmParams, x: Array) -> Array:
    """``f(x)`` in ``q'' = b u + f - d``: the unforced accelerations, shape (2,)."""
    phi, dphi, l, dl = unstack(x)
    M, g = params.M, params.g
    a1 = params.alpha_f / (M * l**2) + 2.0 * dl / l
    a2 = params.alpha_s / (M * l**2)
    a3 = params.k_f / M
    a4 = params.k_s / M - dphi**2
    sin_phi, cos_phi = sincos(phi)
    ddphi = -a1 * dphi - a2 * phi - (g / l) * sin_phi
    ddl = -a3 * dl - a4 * l + g * cos_phi
    return stack([ddphi, ddl])


def arm_dynamics(params: ArmParams, x: Array, u: Array, d: Array) -> Array:
    """Time derivative of the arm state, ``x_dot`` of shape (4,), for one scenario.

    The same equations as ``input_gain(x) * u + drift(x) - d``, with ``sin``, ``cos``, ``1/l``
    and ``1/(M l^2)`` computed once: this is the closed loop's inner loop.

    Args:
      params: the arm's physical parameters.
      x: state ``[phi, phi', l, l']``, shape (4,), or the tuple of its four components.
      u: actuator inputs ``[u1, u2]``, shape (2,).
      d: external disturbances ``[d1, d2]`` (accelerations), shape (2,).
    """
    phi, dphi, l, dl = unstack(x)
    u1, u2 = unstack(u)
    d1, d2 = unstack(d)
    M, g = params.M, params.g
    sin_phi, cos_phi = sincos(phi)
    inv_l = 1.0 / l
    inv_Ml2 = inv_l * inv_l / M
    ddphi = (
        (params.alpha_m * u1 - params.alpha_f * dphi - params.alpha_s * phi) * inv_Ml2
        - (2.0 * dl * dphi + g * sin_phi) * inv_l
        - d1
    )
    ddl = (params.k_m * u2 - params.k_f * dl - params.k_s * l) / M + (
        dphi * dphi * l + g * cos_phi - d2
    )
    return stack([dphi, ddphi, dl, ddl])


def nominal_inverse(params: ArmParams, x: Array, v: Array) -> Array:
    """Computed-torque input ``u`` that makes the model ``params`` accelerate as ``v`` (Sec. 3.2).

    Solves ``b(x) u + f(x) = v`` for ``u``: ``u = (v - f(x)) / b(x)``, shape (2,), written out
    so that it costs no division by ``b``.
    """
    phi, dphi, l, dl = unstack(x)
    M, g = params.M, params.g
    sin_phi, cos_phi = sincos(phi)
    v1, v2 = unstack(v)
    u1 = (v1 + (2.0 * dl * dphi + g * sin_phi) / l) * (M * l * l) + (
        params.alpha_f * dphi + params.alpha_s * phi
    )
    u2 = (v2 - dphi * dphi * l - g * cos_phi) * M + (params.k_f * dl + params.k_s * l)
    return stack([u1 / params.alpha_m, u2 / params.k_m])
