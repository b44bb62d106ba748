"""Unconstrained variables <-> valid gains, per controller, and the constraints kept by the tuner.

Positivity is built in: every gain that must be positive is ``exp`` of a free variable, so each
map is a bijection onto its valid set. For the second-order per-axis observers,
``s^2 + c1 s + c0`` is Hurwitz exactly when ``c0, c1 > 0``, so ``c = exp(z)`` covers every
Hurwitz ``A_k``. A symmetric positive definite ``Q`` (or ``P``) is ``L L^T`` with ``L`` lower
triangular and ``exp`` on its diagonal (Cholesky), again a bijection.

Two constraints are not built in, and :func:`slack` measures them (positive = satisfied):

- the DOB's correction gain must exist: Eq. (5) needs a real stable root, i.e. a positive margin
  ``correction_gain_margin`` (docs/conventions.md#existence), kept above ``min_margin``;
- no pole may be fast next to the step: every design pole (tracking error dynamics, observer,
  estimator error system, sliding layer) has ``|lambda| dt <= max_pole_dt``, so that the tuner
  cannot win by exploiting integration error.

The tuner keeps both by backtracking along each update until the slack is positive.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from dobjax import controllers as ctl
from dobjax import design


class Parameterisation(NamedTuple):
    """``to_gains(z)`` (differentiable), ``from_gains(gains) -> z``, and the fastest poles."""

    name: str
    to_gains: Callable[[Any], Any]
    from_gains: Callable[[Any], Any]
    fastest_pole: Callable[[Any], Array]  # largest |pole| of the design [1/s]
    margin: Callable[[Any], Array]  # the correction-gain margin, +inf where there is none
    names: Callable[[Any], dict[str, Any]]  # gains as named plain numbers, for files


def _chol_to_spd(v: Array) -> Array:
    """(..., 3) ``[log L11, L21, log L22]`` -> (..., 2, 2) ``L L^T``."""
    l11, l21, l22 = jnp.exp(v[..., 0]), v[..., 1], jnp.exp(v[..., 2])
    zero = jnp.zeros_like(l11)
    L = jnp.stack([jnp.stack([l11, zero], -1), jnp.stack([l21, l22], -1)], -2)
    return L @ jnp.swapaxes(L, -1, -2)


def _spd_to_chol(S) -> Array:
    S = np.asarray(S)
    L = np.linalg.cholesky(S)
    return jnp.asarray(np.stack([np.log(L[..., 0, 0]), L[..., 1, 0], np.log(L[..., 1, 1])], -1))


def _quadratic_fastest(c0: Array, c1: Array) -> Array:
    """Largest |root| of ``s^2 + c1 s + c0`` with ``c0, c1 > 0``."""
    disc = c1 * c1 - 4.0 * c0
    real = disc > 0.0
    # Double where: neither branch may see a sqrt at 0, or its gradient is NaN.
    real_root = 0.5 * (c1 + jnp.sqrt(jnp.where(real, disc, 1.0)))
    return jnp.where(real, real_root, jnp.sqrt(c0))


def _tracking_fastest(k: Array) -> Array:
    return jnp.max(_quadratic_fastest(jnp.stack([k[1], k[3]]), jnp.stack([k[0], k[2]])))


class DOBVariables(NamedTuple):
    log_k: Array  # (4,)
    log_observer: Array  # (2, 2) log [c0, c1] per axis
    chol_Q: Array  # (2, 3) Cholesky factor of Q per axis


def _dob_design(z: DOBVariables):
    return jnp.exp(z.log_k), jnp.exp(z.log_observer), _chol_to_spd(z.chol_Q)


def _dob_to_gains(z: DOBVariables) -> ctl.DOBGains:
    return ctl.make_dob_gains(*_dob_design(z))


def _dob_from_design(k, observer, Q) -> DOBVariables:
    return DOBVariables(jnp.log(jnp.asarray(k)), jnp.log(jnp.asarray(observer)), _spd_to_chol(Q))


_B = np.array([[0.0], [1.0]])


def _dob_matrices(z: DOBVariables):
    """``(k, c, A_k, P)`` per axis, shared by the pole and the margin constraints."""
    k, c, Q = _dob_design(z)
    A_k = design.observer_error_matrix(c)
    P = jax.vmap(design.lyapunov)(A_k, Q)
    return k, c, A_k, P


def _dob_fastest(z: DOBVariables) -> Array:
    k, c, A_k, P = _dob_matrices(z)
    B = jnp.asarray(_B, A_k.dtype)
    H = jax.vmap(lambda a, p: design.estimator_error_system(a, B, p))(A_k, P)
    est = jnp.max(jnp.abs(jnp.linalg.eigvals(H)))
    obs = jnp.max(_quadratic_fastest(c[:, 0], c[:, 1]))
    return jnp.maximum(jnp.maximum(est, obs), _tracking_fastest(k))


def _dob_margin(z: DOBVariables) -> Array:
    _, _, A_k, P = _dob_matrices(z)
    B = jnp.asarray(_B, A_k.dtype)
    return jnp.min(jax.vmap(lambda a, p: design.correction_gain_margin(a, B, p))(A_k, P))


def _dob_names(g: ctl.DOBGains) -> dict[str, Any]:
    k = np.asarray(g.k)
    return {
        "k1": k[0], "k2": k[1], "k3": k[2], "k4": k[3],
        "observer_phi": np.asarray(g.observer[0]).tolist(),
        "observer_l": np.asarray(g.observer[1]).tolist(),
    }  # fmt: skip


class SlidingModeVariables(NamedTuple):
    log_lam: Array  # (2,)
    log_kappa: Array  # (2,)
    log_boundary: Array  # (2,)


def _smc_to_gains(z):
    return ctl.SlidingModeGains(jnp.exp(z.log_lam), jnp.exp(z.log_kappa), jnp.exp(z.log_boundary))


def _smc_from_gains(g):
    return SlidingModeVariables(*(jnp.log(jnp.asarray(v)) for v in g))


def _smc_fastest(z):
    g = _smc_to_gains(z)
    return jnp.max(jnp.maximum(g.lam, g.kappa / (g.lam * g.boundary)))


class AdaptiveVariables(NamedTuple):
    log_k: Array  # (4,)
    log_observer: Array  # (2, 2)
    chol_P: Array  # (2, 3)


def _ad_to_gains(z):
    return ctl.AdaptiveGains(jnp.exp(z.log_k), jnp.exp(z.log_observer), _chol_to_spd(z.chol_P))


def _ad_from_gains(g):
    return AdaptiveVariables(
        jnp.log(jnp.asarray(g.k)), jnp.log(jnp.asarray(g.observer)), _spd_to_chol(g.P)
    )


def _ad_fastest(z):
    g = _ad_to_gains(z)
    obs = jnp.max(_quadratic_fastest(g.observer[:, 0], g.observer[:, 1]))
    return jnp.maximum(obs, _tracking_fastest(g.k))


class ComputedTorqueVariables(NamedTuple):
    log_k: Array  # (4,)


def _no_margin(z):
    return jnp.asarray(jnp.inf)


def _k_names(g):
    k = np.asarray(g.k)
    return {"k1": k[0], "k2": k[1], "k3": k[2], "k4": k[3]}


def for_controller(name: str) -> Parameterisation:
    """The parameterisation of one controller (``dob``, ``sliding_mode``, ``adaptive``, ...)."""
    if name == "dob":
        return Parameterisation(
            name,
            _dob_to_gains,
            lambda g: _dob_from_design(g.k, g.observer, dob_weight(g)),
            _dob_fastest,
            _dob_margin,
            _dob_names,
        )
    if name == "sliding_mode":
        return Parameterisation(
            name, _smc_to_gains, _smc_from_gains, _smc_fastest, _no_margin,
            lambda g: {"lambda": np.asarray(g.lam).tolist(), "kappa": np.asarray(g.kappa).tolist(),
                       "boundary": np.asarray(g.boundary).tolist()},
        )  # fmt: skip
    if name == "adaptive":
        return Parameterisation(
            name, _ad_to_gains, _ad_from_gains, _ad_fastest, _no_margin,
            lambda g: {**_k_names(g), "observer_phi": np.asarray(g.observer[0]).tolist(),
                       "observer_l": np.asarray(g.observer[1]).tolist(),
                       "P_phi": np.asarray(g.P[0]).tolist(), "P_l": np.asarray(g.P[1]).tolist()},
        )  # fmt: skip
    if name == "computed_torque":
        return Parameterisation(
            name,
            lambda z: ctl.ComputedTorqueGains(jnp.exp(z.log_k)),
            lambda g: ComputedTorqueVariables(jnp.log(jnp.asarray(g.k))),
            lambda z: _tracking_fastest(jnp.exp(z.log_k)),
            _no_margin,
            _k_names,
        )
    raise ValueError(f"unknown controller {name!r}")


def dob_weight(g):
    """Recovers Q = -(A_k^T P + P A_k) from DOB gains (they keep P, not Q)."""
    A_k = design.observer_error_matrix(jnp.asarray(g.observer))
    P = jnp.asarray(g.P)
    return -(jnp.swapaxes(A_k, -1, -2) @ P + P @ A_k)


def slack(param: Parameterisation, z, *, dt: float, max_pole_dt: float, min_margin: float):
    """Positive when ``z`` satisfies both constraints of the module docstring; jit-safe."""
    pole = max_pole_dt - param.fastest_pole(z) * dt
    margin = param.margin(z) - min_margin
    s = jnp.minimum(pole / max_pole_dt, margin)
    return jnp.where(jnp.isfinite(s) | (s == jnp.inf), s, -jnp.inf)


def barrier(param: Parameterisation, z, *, dt: float, max_pole_dt: float, min_margin: float):
    """``-log`` of each constraint's slack (pole speed, and the K_o margin where there is one).

    The tuner adds it, weighted, to the cost so that its gradient slides along a constraint
    instead of pushing into it; infinite where a constraint is violated.
    """
    tiny = jnp.finfo(jnp.result_type(float)).tiny
    pole = 1.0 - param.fastest_pole(z) * dt / max_pole_dt
    b = -jnp.log(jnp.maximum(pole, tiny))
    margin = param.margin(z) - min_margin
    finite = jnp.isfinite(margin)
    safe = jnp.where(finite, margin, 1.0)
    return b + jnp.where(finite, -jnp.log(jnp.maximum(safe, tiny)), 0.0)


def paper_gains(name: str):
    """The paper's gains for one controller (the tuner's default start)."""
    from tuning import registry

    return registry.paper_gains(name)
