"""Unconstrained variables <-> valid gains, per controller, and the constraints kept by the tuner.

Positivity is built in: every gain that must be positive is ``exp`` of a free variable, so each
map is a bijection onto its valid set. For the second-order per-axis observers,
``s^2 + c1 s + c0`` is Hurwitz exactly when ``c0, c1 > 0``, so ``c = exp(z)`` covers every
Hurwitz ``A_k``. A symmetric positive definite ``Q`` (or ``P``) is ``L L^T`` with ``L`` lower
triangular and ``exp`` on its diagonal (Cholesky), again a bijection.

Two kinds of constraint are not built in; :func:`constraints` measures each of them, one entry
per axis and kind (positive = satisfied), and :func:`slack` is the smallest entry:

- the DOB's correction gain must exist: Eq. (5) needs a real stable root, i.e. a positive margin
  ``correction_gain_margin`` (docs/conventions.md#existence), kept above ``min_margin``;
- no design pole (tracking error dynamics, observer, estimator error system, sliding layer) may
  be faster than ``max_pole`` [1/s], a bound in physical units. The simulation step must
  resolve it (``max_pole * dt <= MAX_POLE_STEP``, checked by the config), so the tuner cannot win
  by exploiting integration error, and the bound does not move when the step does. It is
  measured by the Jury conditions of each characteristic polynomial scaled by ``max_pole``
  (:func:`quadratic_within`, :func:`cubic_within`): polynomials in the gains, positive exactly
  where every root lies inside the disc ``|s| < max_pole``, and smooth across the gains where
  two roots meet, where ``1 - |pole| / max_pole`` has a kink of infinite slope (a step the
  line search linearises would cross it unseen).

The tuners keep them: L-BFGS (:mod:`tuning.methods.lbfgs`) inside its line search, Adam
(:mod:`tuning.methods.adam`) by backtracking along each update, CMA-ES by ranking infeasible
candidates last.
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
from tuning import plants

#: The largest ``|pole| dt`` a fixed step resolves: RK4's local error on ``y' = lambda y`` is
#: ``(|lambda| dt)^5 / 120`` per step, 2.7e-6 at 0.2.
MAX_POLE_STEP = 0.2
#: With a sampled-data controller (``simulation.control_period``), the bound on ``max_pole *
#: control_period``: the controller states advance by forward Euler over the period, so a pole
#: ``-p`` becomes ``1 - p T`` per sample; at ``p T <= 0.5`` that stays in [0.5, 1), stable and
#: without the sign flips of ``p T > 1``, within 20% of the exact ``exp(-p T)``, and the tracking
#: loop gets at least 4 samples per time constant (the usual sampled-data rule of thumb of a
#: sample rate well above the closed-loop bandwidth). docs/deployment.md.
MAX_POLE_PERIOD = 0.5


class Parameterisation(NamedTuple):
    """``to_gains(z)`` (differentiable), ``from_gains(gains) -> z``, and the design's poles."""

    name: str
    to_gains: Callable[[Any], Any]
    from_gains: Callable[[Any], Any]
    poles: Callable[[Any], Array]  # (k,) largest |pole| of each axis and part of the design [1/s]
    pole_slacks: Callable[[Any, float], Array]  # (k',) > 0 exactly when every pole is < max_pole
    margins: Callable[[Any], Array]  # (j,) the correction-gain margin of each axis (j may be 0)
    names: Callable[[Any], dict[str, Any]]  # gains as named plain numbers, for files
    # what a gain file records beside the named gains: (more named gains, derived quantities);
    # None: nothing (the DOB's Q per axis, and its derived P and K_o)
    derived: Callable[[Any], tuple[dict[str, Any], dict[str, Any]]] | None = None

    def fastest_pole(self, z) -> Array:
        """The largest ``|pole|`` of the design [1/s]."""
        return jnp.max(self.poles(z))

    def margin(self, z) -> Array:
        """The smallest correction-gain margin; +inf for a controller without one."""
        m = self.margins(z)
        return jnp.min(m) if m.size else jnp.asarray(jnp.inf)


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


def quadratic_within(c0: Array, c1: Array, radius) -> Array:
    """(..., 2): positive exactly when both roots of ``s^2 + c1 s + c0`` (``c0, c1 > 0``) lie in
    the disc ``|s| < radius``.

    The Jury conditions of the scaled polynomial ``w^2 + a1 w + a0``, ``a1 = c1 / radius``,
    ``a0 = c0 / radius^2``: ``1 - a0 > 0`` and ``1 - a1 + a0 > 0`` (the third, ``1 + a1 + a0 >
    0``, holds for positive coefficients).
    """
    a1, a0 = c1 / radius, c0 / radius**2
    return jnp.stack([1.0 - a0, 1.0 - a1 + a0], -1)


def cubic_within(coefficients: Array, radius) -> Array:
    """(..., 4): positive exactly when every root of ``s^3 + A2 s^2 + A1 s + A0``
    (``coefficients = [A2, A1, A0]``, real) lies in the disc ``|s| < radius``.

    The Jury conditions of the scaled polynomial ``w^3 + a2 w^2 + a1 w + a0``: ``P(1) > 0``,
    ``-P(-1) > 0`` and ``1 - a0^2 > |a1 - a0 a2|`` (written as two smooth inequalities).
    """
    A2, A1, A0 = coefficients[..., 0], coefficients[..., 1], coefficients[..., 2]
    a2, a1, a0 = A2 / radius, A1 / radius**2, A0 / radius**3
    b = a1 - a0 * a2
    return jnp.stack(
        [1.0 + a2 + a1 + a0, 1.0 - a2 + a1 - a0, 1.0 - a0 * a0 - b, 1.0 - a0 * a0 + b], -1
    )


def characteristic_cubic(H: Array) -> Array:
    """(..., 3) ``[A2, A1, A0]`` of ``det(s I - H) = s^3 + A2 s^2 + A1 s + A0``, ``H`` (..., 3, 3):
    ``-tr H``, the sum of the principal 2x2 minors, ``-det H`` (smooth in ``H``)."""
    tr = jnp.trace(H, axis1=-2, axis2=-1)
    tr2 = jnp.trace(H @ H, axis1=-2, axis2=-1)
    return jnp.stack([-tr, 0.5 * (tr * tr - tr2), -jnp.linalg.det(H)], -1)


def _tracking_within(k: Array, radius) -> Array:
    return quadratic_within(k[1::2], k[0::2], radius).reshape(-1)


def _tracking_poles(k: Array) -> Array:
    """(n,) fastest tracking-error pole per axis, ``s^2 + k1 s + k2``, ``s^2 + k3 s + k4``, ..."""
    return _quadratic_fastest(k[1::2], k[0::2])


class DOBVariables(NamedTuple):
    log_k: Array  # (2n,)
    log_observer: Array  # (n, 2) log [c0, c1] per axis
    chol_Q: Array  # (n, 3) Cholesky factor of Q per axis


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


def _estimator_systems(A_k: Array, P: Array) -> Array:
    """(n, 3, 3) the estimator error system ``H`` of each axis (Eq. 5), for its poles."""
    B = jnp.asarray(_B, A_k.dtype)
    return jax.vmap(lambda a, p: design.estimator_error_system(a, B, p))(A_k, P)


def _dob_poles(z: DOBVariables) -> Array:
    """(3n,): tracking, observer and estimator error system, per axis."""
    k, c, A_k, P = _dob_matrices(z)
    H = _estimator_systems(A_k, P)
    est = jnp.max(jnp.abs(jnp.linalg.eigvals(H)), axis=-1)
    obs = _quadratic_fastest(c[:, 0], c[:, 1])
    return jnp.concatenate([_tracking_poles(k), obs, est])


def _dob_pole_slacks(z: DOBVariables, max_pole) -> Array:
    """(2n + 2n + 4n,): :func:`_dob_poles`' groups as Jury conditions."""
    k, c, A_k, P = _dob_matrices(z)
    H = _estimator_systems(A_k, P)
    return jnp.concatenate([
        _tracking_within(k, max_pole),
        quadratic_within(c[:, 0], c[:, 1], max_pole).reshape(-1),
        cubic_within(characteristic_cubic(H), max_pole).reshape(-1),
    ])  # fmt: skip


def _dob_margins(z: DOBVariables) -> Array:
    _, _, A_k, P = _dob_matrices(z)
    B = jnp.asarray(_B, A_k.dtype)
    return jax.vmap(lambda a, p: design.correction_gain_margin(a, B, p))(A_k, P)


def _dob_names(axes):
    def names(g: ctl.DOBGains) -> dict[str, Any]:
        observer = np.asarray(g.observer)
        return {
            **_k_names(g),
            **{f"observer_{a}": observer[i].tolist() for i, a in enumerate(axes)},
        }

    return names


class SlidingModeVariables(NamedTuple):
    log_lam: Array  # (n,)
    log_kappa: Array  # (n,)
    log_boundary: Array  # (n,)


def _smc_to_gains(z):
    return ctl.SlidingModeGains(jnp.exp(z.log_lam), jnp.exp(z.log_kappa), jnp.exp(z.log_boundary))


def _smc_from_gains(g):
    return SlidingModeVariables(*(jnp.log(jnp.asarray(v)) for v in g))


def _smc_poles(z):
    """(2n,): the sliding surface's pole and the boundary layer's, per axis."""
    g = _smc_to_gains(z)
    return jnp.concatenate([g.lam, g.kappa / (g.lam * g.boundary)])


def _smc_pole_slacks(z, max_pole):
    """(2n,): first-order poles, ``1 - pole / max_pole`` (smooth in the variables)."""
    return 1.0 - _smc_poles(z) / max_pole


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


def _ad_poles(z):
    """(4,): tracking and observer, per axis."""
    g = _ad_to_gains(z)
    observer = _quadratic_fastest(g.observer[:, 0], g.observer[:, 1])
    return jnp.concatenate([_tracking_poles(g.k), observer])


def _ad_pole_slacks(z, max_pole):
    """(8,): :func:`_ad_poles`' groups as Jury conditions."""
    g = _ad_to_gains(z)
    observer = quadratic_within(g.observer[:, 0], g.observer[:, 1], max_pole).reshape(-1)
    return jnp.concatenate([_tracking_within(g.k, max_pole), observer])


class ComputedTorqueVariables(NamedTuple):
    log_k: Array  # (2n,)


def _no_margin(z):
    return jnp.zeros((0,), jax.tree.leaves(z)[0].dtype)


def _k_names(g):
    return {f"k{i + 1}": v for i, v in enumerate(np.asarray(g.k))}


def _dob(axes) -> Parameterisation:
    return Parameterisation(
        "dob",
        _dob_to_gains,
        lambda g: _dob_from_design(g.k, g.observer, dob_weight(g)),
        _dob_poles,
        _dob_pole_slacks,
        _dob_margins,
        _dob_names(axes),
        _dob_derived(axes),
    )


def _dob_derived(axes):
    def derived(g: ctl.DOBGains):
        Q = dob_weight(g)
        plain = {k: np.asarray(v).tolist() for k, v in (("P", g.P), ("K_o", g.K_o))}
        return {f"Q_{a}": np.asarray(Q[i]).tolist() for i, a in enumerate(axes)}, plain

    return derived


def _sliding_mode(axes) -> Parameterisation:
    return Parameterisation(
        "sliding_mode", _smc_to_gains, _smc_from_gains, _smc_poles, _smc_pole_slacks, _no_margin,
        lambda g: {"lambda": np.asarray(g.lam).tolist(), "kappa": np.asarray(g.kappa).tolist(),
                   "boundary": np.asarray(g.boundary).tolist()},
    )  # fmt: skip


def _adaptive(axes) -> Parameterisation:
    return Parameterisation(
        "adaptive", _ad_to_gains, _ad_from_gains, _ad_poles, _ad_pole_slacks, _no_margin,
        lambda g: {**_k_names(g), "observer_phi": np.asarray(g.observer[0]).tolist(),
                   "observer_l": np.asarray(g.observer[1]).tolist(),
                   "P_phi": np.asarray(g.P[0]).tolist(), "P_l": np.asarray(g.P[1]).tolist()},
    )  # fmt: skip


def _computed_torque(axes) -> Parameterisation:
    return Parameterisation(
        "computed_torque",
        lambda z: ctl.ComputedTorqueGains(jnp.exp(z.log_k)),
        lambda g: ComputedTorqueVariables(jnp.log(jnp.asarray(g.k))),
        lambda z: _tracking_poles(jnp.exp(z.log_k)),
        lambda z, max_pole: _tracking_within(jnp.exp(z.log_k), max_pole),
        _no_margin,
        _k_names,
    )


#: The parameterisations by the key a controller's spec names
#: (:attr:`tuning.registry.Entry.parameterisation`), each a function of the plant's axes (which
#: name the gains in files). The registry names them rather than holding them: this module
#: reads the registry, so the registry does not import it.
PARAMETERISATIONS: dict[str, Callable[[tuple[str, ...]], Parameterisation]] = {
    "dob": _dob,
    "sliding_mode": _sliding_mode,
    "adaptive": _adaptive,
    "computed_torque": _computed_torque,
}


def for_controller(name: str, plant: str = "arm") -> Parameterisation:
    """The parameterisation of one controller (``dob``, ``sliding_mode``, ``adaptive``, ...)
    on the plant of that name (:mod:`tuning.plants`: it names the axes in files); the
    controller's spec (:mod:`tuning.registry`) says which. ``ValueError`` for an unknown
    controller."""
    from tuning import registry

    axes = plants.get(plant).axes
    build = PARAMETERISATIONS[registry.get(name).parameterisation]
    return build(axes)._replace(name=name)


def dob_weight(g):
    """Recovers Q = -(A_k^T P + P A_k) from DOB gains (they keep P, not Q)."""
    A_k = design.observer_error_matrix(jnp.asarray(g.observer))
    P = jnp.asarray(g.P)
    return -(jnp.swapaxes(A_k, -1, -2) @ P + P @ A_k)


def constraints(param: Parameterisation, z, *, max_pole: float, min_margin: float) -> Array:
    """(k' + j,) the constraints of the module docstring, positive where satisfied; jit-safe.

    The Jury conditions of every pole group within ``max_pole`` (``Parameterisation.pole_slacks``:
    all positive exactly when ``max(poles(z)) < max_pole``), then one entry per correction-gain
    margin, ``margin - min_margin``; a non-finite entry (no design at ``z``) reads as ``-inf``.
    """
    c = jnp.concatenate([param.pole_slacks(z, max_pole), param.margins(z) - min_margin])
    return jnp.where(jnp.isfinite(c), c, -jnp.inf)


def slack(param: Parameterisation, z, *, max_pole: float, min_margin: float) -> Array:
    """The smallest entry of :func:`constraints`: positive when ``z`` satisfies all of them."""
    return jnp.min(constraints(param, z, max_pole=max_pole, min_margin=min_margin))


def barrier(param: Parameterisation, z, *, max_pole: float, min_margin: float) -> Array:
    """``-log`` of each constraint's slack (pole speed, and the K_o margin where there is one).

    Adam (:mod:`tuning.methods.adam`) adds it, weighted, to the cost so that its gradient slides
    along a constraint instead of pushing into it; its backtracking keeps the constraints.
    """
    tiny = jnp.finfo(jnp.result_type(float)).tiny
    pole = 1.0 - param.fastest_pole(z) / max_pole
    b = -jnp.log(jnp.maximum(pole, tiny))
    margin = param.margin(z) - min_margin
    finite = jnp.isfinite(margin)
    safe = jnp.where(finite, margin, 1.0)
    return b + jnp.where(finite, -jnp.log(jnp.maximum(safe, tiny)), 0.0)


def paper_gains(name: str, plant: str = "arm"):
    """The paper's gains for one controller (the tuner's default start) on that plant."""
    from tuning import registry

    return registry.paper_gains(name, plant)
