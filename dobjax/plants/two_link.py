"""The planar two-link arm in its textbook form, a second plant for the DOB (``n = 2``).

    M(q) q'' + C(q, q') q' + G(q) + F q' = u - d

with ``q1`` measured from the horizontal, ``q2`` relative to link 1, state
``x = [q1, q1', q2, q2']``, joint torques ``u`` and external disturbance torques ``d``:

    M11 = m1 lc1^2 + m2 (l1^2 + lc2^2 + 2 l1 lc2 cos q2) + I1 + I2
    M12 = M21 = m2 (lc2^2 + l1 lc2 cos q2) + I2,      M22 = m2 lc2^2 + I2
    C q' = h [-(2 q1' + q2') q2', q1'^2],              h = m2 l1 lc2 sin q2
    G = [(m1 lc1 + m2 l1) g cos q1 + m2 lc2 g cos(q1 + q2), m2 lc2 g cos(q1 + q2)]
    F = diag(f1, f2)

(``lc`` is the distance from a joint to its link's centre of mass, ``I`` the link's inertia
about that centre). The nominal inverse of the computed-torque law is
``u = M(q) v + C q' + G + F q'``. The default scenario and distribution:
docs/plants.md#two-link-arm.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from dobjax.fastmath import sincos, stack
from dobjax.plants.base import make_plant
from dobjax.scenario import Disturbance, Reference, Scenario

__all__ = [
    "NOMINAL_PARAMS",
    "PLANT",
    "TRUE_PARAMS",
    "TwoLinkParams",
    "dynamics",
    "inverse",
    "mass_matrix",
    "scenario",
]


class TwoLinkParams(NamedTuple):
    """Physical parameters of the two-link arm (SI units). Every leaf may carry a batch axis."""

    m1: ArrayLike  # mass of link 1 [kg]
    m2: ArrayLike  # mass of link 2 (with its payload) [kg]
    l1: ArrayLike  # length of link 1 [m]
    lc1: ArrayLike  # joint 1 to the centre of mass of link 1 [m]
    lc2: ArrayLike  # joint 2 to the centre of mass of link 2 [m]
    I1: ArrayLike  # inertia of link 1 about its centre of mass [kg m^2]
    I2: ArrayLike  # inertia of link 2 about its centre of mass [kg m^2]
    f1: ArrayLike  # viscous friction of joint 1 [N m s/rad]
    f2: ArrayLike  # viscous friction of joint 2 [N m s/rad]
    g: ArrayLike = 9.81  # gravity [m/s^2]


def _terms(p: TwoLinkParams, x):
    """``M`` (as its three entries) and the velocity, gravity and friction torques."""
    q1, dq1, q2, dq2 = x[0], x[1], x[2], x[3]
    s2, c2 = sincos(q2)
    c1 = jnp.cos(q1)
    c12 = jnp.cos(q1 + q2)
    a = p.m2 * p.l1 * p.lc2
    m22 = p.m2 * p.lc2**2 + p.I2
    m12 = m22 + a * c2
    m11 = p.m1 * p.lc1**2 + p.m2 * p.l1**2 + p.I1 + m22 + 2.0 * a * c2
    h = a * s2
    g2 = p.m2 * p.lc2 * p.g * c12
    g1 = (p.m1 * p.lc1 + p.m2 * p.l1) * p.g * c1 + g2
    n1 = -h * (2.0 * dq1 + dq2) * dq2 + g1 + p.f1 * dq1
    n2 = h * dq1 * dq1 + g2 + p.f2 * dq2
    return (m11, m12, m22), (n1, n2)


def mass_matrix(params: TwoLinkParams, x) -> Array:
    """``M(q)``, shape (2, 2)."""
    (m11, m12, m22), _ = _terms(params, x)
    return stack([stack([m11, m12]), stack([m12, m22])])


def dynamics(params: TwoLinkParams, x, u: Array, d: Array) -> Array:
    """``x'`` of shape (4,): ``q'' = M(q)^{-1} (u - d - C q' - G - F q')``."""
    (m11, m12, m22), (n1, n2) = _terms(params, x)
    r1 = u[0] - d[0] - n1
    r2 = u[1] - d[1] - n2
    det = m11 * m22 - m12 * m12
    ddq1 = (m22 * r1 - m12 * r2) / det
    ddq2 = (m11 * r2 - m12 * r1) / det
    return stack([x[1], ddq1, x[3], ddq2])


def inverse(params: TwoLinkParams, x, v: Array) -> Array:
    """Computed-torque input ``u = M(q) v + C q' + G + F q'`` on the model ``params``."""
    (m11, m12, m22), (n1, n2) = _terms(params, x)
    return stack([m11 * v[0] + m12 * v[1] + n1, m12 * v[0] + m22 * v[1] + n2])


def _out_of_range(x):
    # A joint speed above 1e4 rad/s (or an angle beyond 1e4 rad) is a loop that has run away.
    return jnp.max(jnp.abs(jnp.stack(list(x) if isinstance(x, tuple) else x))) > 1e4


#: The plant value to hand to the rollout and the controller factories.
PLANT = make_plant("two_link", 2, dynamics, inverse, axes=("q1", "q2"), out_of_range=_out_of_range)

#: The model the controllers are designed on: two 1 kg, 1 m links, uniform rods
#: (I = m l^2 / 12 about the centre), joint friction 0.5 N m s/rad.
NOMINAL_PARAMS = TwoLinkParams(
    m1=1.0, m2=1.0, l1=1.0, lc1=0.5, lc2=0.5, I1=1.0 / 12.0, I2=1.0 / 12.0, f1=0.5, f2=0.5
)

#: The simulated arm: link 2 carries a 0.5 kg payload at its tip (m2 = 1.5 kg, lc2 = 2/3 m,
#: I2 about the new centre 0.139 kg m^2), link 1 is 20% heavier, and the friction is 40% lower
#: than modelled: mismatches of the size of the paper's (its actuator gains are off by 65%).
TRUE_PARAMS = TwoLinkParams(
    m1=1.2, m2=1.5, l1=1.0, lc1=0.5, lc2=2.0 / 3.0, I1=0.1, I2=0.1389, f1=0.3, f2=0.3
)


def scenario(params: TwoLinkParams = TRUE_PARAMS) -> Scenario:
    """The default scenario: sinusoidal joint references at 0.5 Hz around a bent pose below the
    horizontal, and per joint a bias plus a 1 Hz and a 10 Hz disturbance torque [N m]."""
    a = jnp.asarray
    reference = Reference(
        offset=a([-jnp.pi / 4, jnp.pi / 3]),
        amplitude=a([0.5, 0.4]),
        frequency=a([0.5, 0.5]),
        phase=a([0.0, jnp.pi / 2]),
    )
    disturbance = Disturbance(
        bias=a([2.0, 1.0]),
        amplitude=a([[4.0, 1.5], [2.0, 0.8]]),
        frequency=a([[1.0, 10.0], [1.0, 10.0]]),
        phase=a([[0.0, 0.0], [0.0, 0.0]]),
    )
    params = TwoLinkParams(*(a(p) for p in params))
    return Scenario(params, reference, disturbance, initial_offset=a([0.0, 0.0, 0.0, 0.0]))
