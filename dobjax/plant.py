"""The telescopic robot arm of Section 4.1 (corrected equations in NOTES.md §1).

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


class ArmParams(NamedTuple):
    """Physical parameters of the arm (Section 4.1). Every leaf may carry a batch axis."""

    M: ArrayLike  # payload mass [kg]
    alpha_m: ArrayLike  # joint actuator constant: torque = alpha_m u1
    alpha_s: ArrayLike  # joint stiffness
    alpha_f: ArrayLike  # joint viscous friction
    k_m: ArrayLike  # arm actuator constant: force = k_m u2
    k_s: ArrayLike  # arm stiffness
    k_f: ArrayLike  # arm viscous friction
    g: ArrayLike = 9.81  # gravity [m/s^2] (not given in the paper, NOTES.md §6)


def input_gain(params: ArmParams, x: Array) -> Array:
    """``b(x)`` in ``q'' = b u + f - d``: ``[alpha_m / (M l^2), k_m / M]``, shape (2,)."""
    l = x[2]
    return jnp.stack([params.alpha_m / (params.M * l**2), params.k_m / params.M * jnp.ones_like(l)])


def drift(params: ArmParams, x: Array) -> Array:
    """``f(x)`` in ``q'' = b u + f - d``: the unforced accelerations, shape (2,)."""
    phi, dphi, l, dl = x[0], x[1], x[2], x[3]
    M, g = params.M, params.g
    a1 = params.alpha_f / (M * l**2) + 2.0 * dl / l
    a2 = params.alpha_s / (M * l**2)
    a3 = params.k_f / M
    a4 = params.k_s / M - dphi**2
    ddphi = -a1 * dphi - a2 * phi - (g / l) * jnp.sin(phi)
    ddl = -a3 * dl - a4 * l + g * jnp.cos(phi)
    return jnp.stack([ddphi, ddl])


def arm_dynamics(params: ArmParams, x: Array, u: Array, d: Array) -> Array:
    """Time derivative of the arm state, ``x_dot`` of shape (4,), for one scenario.

    Args:
      params: the arm's physical parameters.
      x: state ``[phi, phi', l, l']``, shape (4,).
      u: actuator inputs ``[u1, u2]``, shape (2,).
      d: external disturbances ``[d1, d2]`` (accelerations), shape (2,).
    """
    qdd = input_gain(params, x) * u + drift(params, x) - d
    return jnp.stack([x[1], qdd[0], x[3], qdd[1]])


def nominal_inverse(params: ArmParams, x: Array, v: Array) -> Array:
    """Computed-torque input ``u`` that makes the model ``params`` accelerate as ``v`` (Sec. 3.2).

    Solves ``b(x) u + f(x) = v`` for ``u``: ``u = (v - f(x)) / b(x)``, shape (2,).
    """
    return (v - drift(params, x)) / input_gain(params, x)
