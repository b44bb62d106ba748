"""The paper's numbers (Section 5): plant parameter sets, the scenario and every controller's gains.

Where the paper is silent or ambiguous the choice made here is documented beside the value
(docs/conventions.md). :func:`setups` lists the controllers that ``dobjax reproduce``
compares, each built on the nominal model with the paper's gains.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp

from dobjax import controllers as ctl
from dobjax.design import coefficients_from_poles
from dobjax.plant import ArmParams
from dobjax.scenario import Disturbance, Reference, Scenario

#: The model the controllers are designed on: M = 1.5, alpha_m = k_m = 1.0,
#: alpha_s = k_s = 0.65, alpha_f = k_f = 0.65.
NOMINAL_PARAMS = ArmParams(
    M=1.5, alpha_m=1.0, alpha_s=0.65, alpha_f=0.65, k_m=1.0, k_s=0.65, k_f=0.65, g=9.81
)

#: The simulated plant: M = 1.5, alpha_m = k_m = 0.35, alpha_s = k_s = 0.85, alpha_f = k_f = 0.45.
TRUE_PARAMS = ArmParams(
    M=1.5, alpha_m=0.35, alpha_s=0.85, alpha_f=0.45, k_m=0.35, k_s=0.85, k_f=0.45, g=9.81
)

#: Horizon [s] and step [s] of the default scenario; not in the paper
#: (docs/conventions.md#not-given). The step is shown converged by tests/test_simulation.py and
#: by ``dobjax reproduce``.
HORIZON = 5.0
DT = 1e-3

#: Tracking gains k1..k4 of Section 5, shared by the adaptive and the DOB controllers and used
#: for computed torque too: velocity gain 28 and position gain 400 on both axes.
K_TRACKING = (28.0, 400.0, 28.0, 400.0)

#: The DOB's observer poles (-6, -8) and Lyapunov weight Q = 20 I per axis, which reproduce the
#: paper's P and K_o exactly (docs/conventions.md#dob-design).
DOB_OBSERVER_POLES = (-6.0, -8.0)
DOB_Q_SCALE = 20.0


def scenario(params: ArmParams = TRUE_PARAMS) -> Scenario:
    """The scenario of Section 5: true plant, sinusoidal references, two-tone disturbances."""
    a = jnp.asarray
    reference = Reference(
        offset=a([jnp.pi, 1.0]),
        amplitude=a([jnp.pi / 2, 0.2]),
        frequency=a([1.0, 1.0]),
        phase=a([0.0, 0.0]),
    )
    disturbance = Disturbance(
        bias=a([0.0, 0.0]),
        amplitude=a([[25.0, 35.0], [25.0, 15.0]]),
        frequency=a([[1.0, 10.0], [1.0, 10.0]]),
        phase=a([[0.0, 0.0], [0.0, 0.0]]),
    )
    params = ArmParams(*(a(p) for p in params))
    return Scenario(params, reference, disturbance, initial_offset=a([0.0, 0.0, 0.0, 0.0]))


def computed_torque_gains() -> ctl.ComputedTorqueGains:
    return ctl.ComputedTorqueGains(k=jnp.asarray(K_TRACKING))


def sliding_mode_gains() -> ctl.SlidingModeGains:
    """lambda = (15, 8), kappa = (25, 25), phi_b = 0.05, l_b = 0.02 (Section 5)."""
    return ctl.SlidingModeGains(
        lam=jnp.asarray([15.0, 8.0]),
        kappa=jnp.asarray([25.0, 25.0]),
        boundary=jnp.asarray([0.05, 0.02]),
    )


def adaptive_gains() -> ctl.AdaptiveGains:
    """K = [12 7; 12 7] (observer s^2 + 7 s + 12 per axis), P = 0.1 I per axis.

    The readings: docs/conventions.md#adaptive.
    """
    return ctl.AdaptiveGains(
        k=jnp.asarray(K_TRACKING),
        observer=jnp.asarray([[12.0, 7.0], [12.0, 7.0]]),
        P=0.1 * jnp.stack([jnp.eye(2), jnp.eye(2)]),
    )


def dob_design() -> tuple[Any, Any, Any]:
    """The designer's choices behind the DOB gains: ``(k, observer coefficients, Q)``."""
    c = coefficients_from_poles(*DOB_OBSERVER_POLES)
    observer = jnp.stack([jnp.asarray(c), jnp.asarray(c)])
    Q = DOB_Q_SCALE * jnp.stack([jnp.eye(2), jnp.eye(2)])
    return jnp.asarray(K_TRACKING), observer, Q


def dob_gains() -> ctl.DOBGains:
    """The DOB gains of Section 5, with P and K_o derived from poles (-6, -8) and Q = 20 I."""
    return ctl.make_dob_gains(*dob_design())


#: The adaptive closed loop is stiff (closed-loop Jacobian eigenvalues up to ~1e3 1/s along the
#: paper's scenario): its metrics converge to 1e-6 only from about this step on.
DT_ADAPTIVE = 5e-5


class Setup(NamedTuple):
    """A controller on the nominal model with its gains, as compared in Section 5."""

    controller: ctl.Controller
    gains: Any
    description: str
    dt: float = DT  # integration step at which this closed loop's metrics are converged


def setups(model: ArmParams = NOMINAL_PARAMS) -> dict[str, Setup]:
    """Every controller and DOB variant that ``dobjax reproduce`` runs, by name."""
    dob = dob_gains()
    return {
        "computed_torque": Setup(
            ctl.computed_torque(model), computed_torque_gains(), "computed torque (Sec. 3.2)"
        ),
        "adaptive": Setup(
            ctl.adaptive(model), adaptive_gains(), "adaptive observer (Sec. 4.2)", DT_ADAPTIVE
        ),
        "sliding_mode": Setup(
            ctl.sliding_mode(model), sliding_mode_gains(), "sliding mode (Sec. 4.3)"
        ),
        "dob": Setup(ctl.dob(model), dob, "DOB with correction (Sec. 4.4)"),
        "dob_uncorrected": Setup(
            ctl.dob(model, correction=False), dob, "DOB without correction (Fig. 6)"
        ),
        "dob_corrected_observer": Setup(
            ctl.dob(model, observer_input="corrected"),
            dob,
            "DOB, observer driven by the corrected estimate (docs/conventions.md#observer-input)",
        ),
        "dob_double_integrator": Setup(
            ctl.dob(model, nominal="double_integrator"),
            dob,
            "DOB on the literal Sec. 4.4 double integrator "
            "(docs/conventions.md#lumped-disturbance)",
        ),
        "dob_integrated_K_o": Setup(
            ctl.dob(model, correction_gain_mode="integrated"),
            dob._replace(K_o=0.5 * dob.K_o),
            "DOB with K_o(t) integrated by (A6) from K_o(0) = K_o/2",
        ),
    }
