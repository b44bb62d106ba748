"""Adaptive observer control (Section 4.2, Eqs. 7-12).

Per axis the arm is written as ``x' = A x + B (theta^T f(x, u) + g(x)) - B d`` (Eq. 7) with
``x = [q, q']``, ``A = [[0, 1], [0, 0]]``, ``B = [0; 1]`` and

    phi: theta = [alpha_s, alpha_f, alpha_m], f = [-phi, -phi', u1] / (M l^2),
         g = -2 l' phi' / l - (g / l) sin(phi)
    l:   theta = [k_s, k_f, k_m],             f = [-l, -l', u2] / M,
         g = phi'^2 l + g cos(phi)

The adaptive observer (Eq. 8) and the gradient update law:

    x_hat'     = A x_hat + B (theta_hat^T f + g) + K (x - x_hat)
    theta_hat' = -f (B^T P e),   e = x_hat - x                       (Eqs. 9-10)

and the certainty-equivalence control law (Eqs. 11-12), ``e_q = q - q_d``:

    u = (q_d'' - k_v e_q' - k_p e_q - g - theta_hat_s f_s - theta_hat_f f_f) / (theta_hat_m n)

with ``n = 1 / (M l^2)`` for phi and ``1 / M`` for l. Choices where the paper is loose
(docs/conventions.md#adaptive):

- ``K = [12 7; 12 7]`` is the observer polynomial ``s^2 + 7 s + 12`` per axis.
- ``P_phi = P_l = 0.1`` is read literally as ``P = 0.1 I`` (Eq. 9 then uses ``0.1 e'``).
- The regressor ``f`` keeps the ``1/(M l^2)`` and ``1/M`` factors of Eq. (7), which Eqs. (9)-(10)
  drop in print; the feedback signs are the stabilising ones of Section 3.2; Eq. (12) uses the
  estimate ``k_m_hat`` where the print shows ``k_m``.
- ``theta_hat`` starts at the nominal parameters; the estimated input gains ``alpha_m_hat`` and
  ``k_m_hat`` are kept above ``input_gain_floor`` by a smooth projection: the decreasing part
  of their update fades to zero between ``2 floor`` and ``floor`` (C^1, so the closed loop stays
  smooth enough for the integrator's order).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from dobjax.controllers.base import Controller, ControlOutput, pd_acceleration, split_axes
from dobjax.fastmath import sincos, sum_last
from dobjax.plant import ArmParams
from dobjax.plants.arm import ARM
from dobjax.plants.base import Plant


class AdaptiveGains(NamedTuple):
    k: ArrayLike  # (4,) [k1, k2, k3, k4] velocity and position gains of phi, then of l
    observer: ArrayLike  # (2, 2) observer polynomial coefficients [c0, c1] per axis
    P: ArrayLike  # (2, 2, 2) adaptation matrix per axis (Eqs. 9-10)


class AdaptiveState(NamedTuple):
    x_hat: Array  # (2, 2) observer state [q_hat, q_hat'] per axis
    theta_hat: Array  # (2, 3) [stiffness, friction, actuator] estimates per axis


def _smoothstep(z):
    """0 for z <= 0, 1 for z >= 1, C^1 in between."""
    z = jnp.clip(z, 0.0, 1.0)
    return z * z * (3.0 - 2.0 * z)


def _nominal_theta(model: ArmParams) -> Array:
    return jnp.array(
        [[model.alpha_s, model.alpha_f, model.alpha_m], [model.k_s, model.k_f, model.k_m]]
    )


def adaptive(model: ArmParams, *, plant: Plant = ARM, input_gain_floor: float = 0.1) -> Controller:
    """Builds the adaptive observer controller; ``model`` gives M, g and the initial estimates.

    Its regressor is the arm's own (Eq. 7): any other ``plant`` is refused (ValueError).
    """
    if plant.name != "arm":
        raise ValueError(
            f"the adaptive controller's regressor is the telescopic arm's (Eq. 7); it has none "
            f"for plant {plant.name!r}"
        )
    if not input_gain_floor > 0.0:
        raise ValueError(f"input_gain_floor must be positive, got {input_gain_floor}")

    def init(gains, t0, x0, r0):
        del gains, t0, r0
        q, dq = split_axes(jnp.asarray(x0))
        theta0 = _nominal_theta(model).astype(q.dtype)
        return AdaptiveState(x_hat=jnp.stack([q, dq], axis=-1), theta_hat=theta0)

    def step(gains, state, t, x, r):
        del t
        q, dq = split_axes(x)
        phi, dphi, l, dl = x[0], x[1], x[2], x[3]
        n = jnp.stack([1.0 / (model.M * l**2), 1.0 / model.M * jnp.ones_like(l)])
        sin_phi, cos_phi = sincos(phi)
        g_known = jnp.stack(
            [
                -2.0 * dl * dphi / l - model.g / l * sin_phi,
                dphi**2 * l + model.g * cos_phi,
            ]
        )
        th = state.theta_hat
        v = pd_acceleration(gains.k, q, dq, r)
        m_hat = jnp.maximum(th[:, 2], input_gain_floor)  # guards the division if ever needed
        u = (v - g_known + n * (th[:, 0] * q + th[:, 1] * dq)) / (m_hat * n)
        f = n[:, None] * jnp.stack([-q, -dq, u], axis=-1)  # regressor, (2, 3)
        e = state.x_hat - jnp.stack([q, dq], axis=-1)
        c0, c1 = gains.observer[:, 0], gains.observer[:, 1]
        model_acc = sum_last(th * f) + g_known
        x_hat_dot = jnp.stack([state.x_hat[:, 1], model_acc - c0 * e[:, 0] - c1 * e[:, 1]], axis=-1)
        BtPe = gains.P[:, 1, 0] * e[:, 0] + gains.P[:, 1, 1] * e[:, 1]
        theta_dot = -f * BtPe[:, None]
        # Smooth projection: the outward (decreasing) part of the update fades out over the
        # layer [floor, 2 floor], so theta_hat_m never crosses the floor and the vector field
        # stays Lipschitz (a hard switch would spoil the integrator's order).
        fade = _smoothstep((th[:, 2] - input_gain_floor) / input_gain_floor)
        tau = theta_dot[:, 2]
        theta_dot = theta_dot.at[:, 2].set(jnp.maximum(tau, 0.0) + fade * jnp.minimum(tau, 0.0))
        return ControlOutput(
            u=u, state_dot=AdaptiveState(x_hat_dot, theta_dot), estimate=state.theta_hat
        )

    return Controller(init, step)
