"""The disturbance-observer-based (DOB) tracking controller (Sections 2, 3.2 and 4.4).

Per axis, with the observer state ``x_hat = [q_hat, q_hat']`` and ``e = x_hat - [q, q']``:

    v       = q_d'' - k_v e_q' - k_p e_q - d_hat             control (Lemma 4), e_q = q - q_d
    x_hat'  = A x_hat + B v + B d_obs + K ([q, q'] - x_hat)  state observer (Eq. 2)
    d_hat_o' = -B^T P e                                       estimation law (Eq. 3)
    d_hat   = d_hat_o - K_o e                                 correction (Eq. 4)

with ``A = [[0, 1], [0, 0]]``, ``B = [0; 1]``, ``K = [[0, 0], [c0, c1]]`` so that
``A_k = A - K = [[0, 1], [-c0, -c1]]`` (observer polynomial ``s^2 + c1 s + c0``), ``P`` from
``A_k^T P + P A_k = -Q`` and ``K_o`` from Eq. (5) (A7) or integrated by (A6).

Options, fixed when the controller is built (docs/conventions.md#observer-input and
#lumped-disturbance):

- ``correction``: use ``d_hat = d_hat_o - K_o e`` (True, the paper's DOB) or ``d_hat_o`` alone.
- ``observer_input``: ``"uncorrected"`` (default: ``d_obs = d_hat_o``, the reading under which
  Lemma 3's ``e' = A_k e + B e_do`` holds) or ``"corrected"`` (``d_obs = d_hat``).
- ``nominal``: ``"computed_torque"`` (default: ``u = b_n^{-1}(v - f_n)``, so ``q'' = v + w`` and
  the lumped disturbance ``w`` is the model residual, Section 3.2) or ``"double_integrator"``
  (``u = v`` literally, Section 4.4: ``w`` then also holds the input-gain mismatch).
- ``correction_gain_mode``: ``"steady"`` (default, ``K_o`` of Eq. (A7)) or ``"integrated"``
  (``K_o(t)`` integrated by Eq. (A6) as part of the controller state, from ``K_o(0) =
  gains.K_o``). From :func:`make_dob_gains` that start is the (A7) equilibrium, where (A6) stays;
  give another ``K_o`` to watch it converge. ``K_o(0) = 0`` is no default on purpose: for the
  paper's design the ``K_o B K_o`` term carries the flow from zero off to infinity.
- ``input_limit``: ``None`` (default) or the actuator's (n,) bound. With it the observer is
  driven by the acceleration the nominal model predicts for the *applied* input
  ``clip(u, -limit, limit)``, ``v_a = v + (a_n(x, u_sat) - a_n(x, u))``, instead of ``v``: the
  anti-windup of docs/deployment.md#anti-windup. Below the limit ``v_a = v`` (to round-off:
  XLA fuses the longer step differently); in saturation the observer no longer reads the
  input it did not get as a disturbance.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from dobjax import design
from dobjax.controllers.base import Controller, ControlOutput, pd_acceleration, split_axes
from dobjax.fastmath import stack, sum_last, unstack
from dobjax.plants.arm import ARM
from dobjax.plants.base import Plant

OBSERVER_INPUTS = ("uncorrected", "corrected")
NOMINAL_MODELS = ("computed_torque", "double_integrator")
CORRECTION_GAIN_MODES = ("steady", "integrated")


class DOBGains(NamedTuple):
    """Gains of the DOB controller; axis 0 of every per-axis array is the plant's axis (the
    arm's phi, l), n of them."""

    k: ArrayLike  # (2n,) [k1, k2, ...] velocity and position gains of each axis in turn
    observer: ArrayLike  # (n, 2) observer polynomial coefficients [c0, c1] per axis
    P: ArrayLike  # (n, 2, 2) Lyapunov matrix per axis (Eq. 3)
    K_o: ArrayLike  # (n, 2) correction gain per axis, one row each (Eq. 5)


class DOBState(NamedTuple):
    x_hat: Array  # (n, 2) observer state [q_hat, q_hat'] per axis
    d_hat_o: Array  # (n,) uncorrected disturbance estimate per axis
    K_o: Array | tuple  # (n, 2) correction gain integrated by (A6), or () for the steady one


def make_dob_gains(k: ArrayLike, observer: ArrayLike, Q: ArrayLike) -> DOBGains:
    """Derives ``P`` and ``K_o`` from the designer's choices, differentiably.

    Args:
      k: (2n,) tracking gains.
      observer: (n, 2) observer polynomial coefficients ``[c0, c1]`` per axis.
      Q: (n, 2, 2) symmetric positive definite Lyapunov weight per axis.
    """
    observer = jnp.asarray(observer)
    A_k = design.observer_error_matrix(observer)
    B = jnp.array([[0.0], [1.0]], dtype=A_k.dtype)
    # One call per axis, not a vmap: design checks concrete inputs (Hurwitz A_k, SPD Q, a real
    # stable solution of Eq. 5) and raises DesignError, which a vmap's tracers would skip.
    n = observer.shape[0]
    P = jnp.stack([design.lyapunov(A_k[i], jnp.asarray(Q)[i]) for i in range(n)])
    K_o = jnp.stack([design.correction_gain(A_k[i], B, P[i])[0] for i in range(n)])
    return DOBGains(k=jnp.asarray(k), observer=observer, P=P, K_o=K_o)


def dob(
    model,
    *,
    plant: Plant = ARM,
    correction: bool = True,
    observer_input: str = "uncorrected",
    nominal: str = "computed_torque",
    correction_gain_mode: str = "steady",
    input_limit: ArrayLike | None = None,
) -> Controller:
    """Builds the DOB controller on the nominal ``model`` of ``plant`` (the arm by default); see
    the module docstring for the options."""
    if observer_input not in OBSERVER_INPUTS:
        raise ValueError(f"observer_input must be one of {OBSERVER_INPUTS}, got {observer_input!r}")
    if nominal not in NOMINAL_MODELS:
        raise ValueError(f"nominal must be one of {NOMINAL_MODELS}, got {nominal!r}")
    if correction_gain_mode not in CORRECTION_GAIN_MODES:
        raise ValueError(
            f"correction_gain_mode must be one of {CORRECTION_GAIN_MODES}, "
            f"got {correction_gain_mode!r}"
        )
    integrated = correction_gain_mode == "integrated"
    if input_limit is not None:
        limit = jnp.asarray(input_limit)
        if limit.shape != (plant.dof,) or not bool(jnp.all(limit > 0)):
            raise ValueError(
                f"input_limit must be {plant.dof} positive bounds, got {input_limit!r}"
            )

    def applied(x, u, v):
        """The acceleration the observer is driven by: ``v``, or that of the saturated input."""
        if input_limit is None:
            return v
        u_sat = jnp.clip(u, -limit, limit)
        if nominal == "double_integrator":
            return u_sat
        # below the limit the change is exactly zero (Plant.acceleration_change)
        return v + plant.acceleration_change(model, x, u, u_sat)

    def init(gains, t0, x0, r0):
        del t0, r0
        q, dq = split_axes(jnp.asarray(x0))
        K_o = jnp.asarray(gains.K_o) if integrated else ()
        return DOBState(x_hat=jnp.stack([q, dq], axis=-1), d_hat_o=jnp.zeros_like(q), K_o=K_o)

    def step(gains, state, t, x, r):
        del t
        q, dq = split_axes(x)
        e = state.x_hat - stack([q, dq], axis=-1)  # observer error, (n, 2)
        K_o = state.K_o if integrated else gains.K_o
        d_hat = state.d_hat_o - sum_last(K_o * e) if correction else state.d_hat_o
        v = pd_acceleration(gains.k, q, dq, r) - d_hat
        u = plant.inverse(model, x, v) if nominal == "computed_torque" else v
        d_obs = state.d_hat_o if observer_input == "uncorrected" else d_hat
        c0, c1 = unstack(gains.observer)
        e0, e1 = unstack(e)
        _, p1 = unstack(gains.P, -2)  # the second row of each axis' P: B^T P
        p10, p11 = unstack(p1)
        v_a = applied(x, u, v)
        x_hat_dot = stack([unstack(state.x_hat)[1], v_a + d_obs - c0 * e0 - c1 * e1], axis=-1)
        d_hat_o_dot = -(p10 * e0 + p11 * e1)
        K_o_dot = -_riccati_residual(state.K_o, gains.observer, gains.P) if integrated else ()
        return ControlOutput(
            u=u, state_dot=DOBState(x_hat_dot, d_hat_o_dot, K_o_dot), estimate=d_hat
        )

    return Controller(init, step)


def _riccati_residual(K_o: Array, observer: Array, P: Array) -> Array:
    """``K_o A_k + K_o B K_o + B^T P`` per axis (Eq. 5), rows of shape (n, 2)."""
    A_k = design.observer_error_matrix(observer)  # (n, 2, 2)
    KA = jnp.einsum("ai,aij->aj", K_o, A_k)
    KBK = K_o[:, 1:2] * K_o
    return KA + KBK + P[:, 1, :]


def lumped_disturbance(model, params, x: Array, u: Array, d: Array, *, plant: Plant = ARM) -> Array:
    """The true lumped disturbance ``w = q'' - v`` seen by the DOB in its default form.

    ``v`` is the acceleration the nominal model predicts for input ``u`` (undisturbed), so
    ``w`` holds the model mismatch and the external disturbance (Section 3.2), shape (n,).
    """
    v = plant.accelerations(model, x, u, jnp.zeros_like(u))
    return plant.accelerations(params, x, u, d) - v
