"""A fixed-base serial chain of rigid bodies, its dynamics in Featherstone's spatial algebra.

Body ``i`` hangs from body ``i - 1`` (body ``-1`` is the fixed base) by joint ``i``, revolute or
prismatic. The joint's frame sits at the fixed transform ``(R_i, p_i)`` from the parent's link
frame (``x_parent = p_i + R_i x_joint``); the joint then turns the link frame about, or slides
it along, the unit ``axis_i`` (expressed in the joint frame, as in URDF). At ``q_i = 0`` the link
frame is the joint frame.

The differentiable parameters, :class:`RigidBodyParams`, are per body its mass, centre of mass
(link frame), rotational inertia about the centre of mass (link-frame axes) and the joint's
viscous damping. The equations of motion are

    M(q) q'' + C(q, q') q' + G(q) + D q' = u - d,        D = diag(damping)

the external disturbance ``d`` entering like the two-link arm's (:mod:`dobjax.plants.two_link`).
:func:`rnea` is Featherstone's recursive Newton-Euler algorithm (6D spatial vectors
``[angular; linear]``, gravity as a fictitious base acceleration), :func:`bias` is
``h(q, q') = RNEA(q, q', 0)``, :func:`mass_matrix` RNEA column by column and
:func:`forward` ``q'' = M^-1 (u - d - h)`` by a Cholesky solve. Both passes are ``lax.scan``
over the bodies (the joint type a static 0/1 mask), so the program does not grow with ``n``
and no Python control flow touches a traced value: every function is jit-, vmap- and
grad-clean. :func:`plant` wraps a :class:`Chain` as a :class:`dobjax.plants.Plant`.
Reading a URDF into a :class:`Chain` is :func:`tuning.urdf.from_urdf` (docs/urdf.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array
from jax.scipy.linalg import cho_solve

from dobjax.plants.base import Plant, make_plant

__all__ = [
    "PRISMATIC",
    "REVOLUTE",
    "Chain",
    "RigidBodyParams",
    "bias",
    "forward",
    "inverse_dynamics",
    "mass_and_bias",
    "mass_matrix",
    "plant",
    "rnea",
]

REVOLUTE = "revolute"
PRISMATIC = "prismatic"

#: A state component beyond this (rad, m, rad/s or m/s) is a loop that has run away.
RUNAWAY = 1e4


class RigidBodyParams(NamedTuple):
    """The differentiable parameters of an ``n``-body chain (SI units); leaves may be batched."""

    mass: Array  # (n,) [kg]
    com: Array  # (n, 3) centre of mass in the link frame [m]
    inertia: Array  # (n, 3, 3) rotational inertia about the centre of mass [kg m^2]
    damping: Array  # (n,) viscous joint damping [N m s/rad or N s/m]


@dataclass(frozen=True, eq=False)
class Chain:
    """A fixed-base serial chain: its geometry, gravity, joint limits and nominal parameters.

    A pytree: ``joint_types`` and ``names`` are static, the rest are arrays with a leading
    axis of length ``n`` (``gravity`` is ``(3,)``).
    """

    axes: Array  # (n, 3) unit joint axes, in the joint (= link) frame
    rotations: Array  # (n, 3, 3) R_i: joint frame at q = 0 to parent link frame
    translations: Array  # (n, 3) p_i: the joint frame's origin in the parent link frame [m]
    gravity: Array  # (3,) gravitational acceleration in the base frame [m/s^2]
    lower: Array  # (n,) joint lower limits (-inf where none)
    upper: Array  # (n,) joint upper limits (+inf where none)
    params: RigidBodyParams
    joint_types: tuple[str, ...] = ()  # "revolute" or "prismatic" per body (static)
    names: tuple[str, ...] = ()  # the joints' names (static)

    @property
    def dof(self) -> int:
        return len(self.joint_types)


jax.tree_util.register_dataclass(
    Chain,
    data_fields=["axes", "rotations", "translations", "gravity", "lower", "upper", "params"],
    meta_fields=["joint_types", "names"],
)


def _axis_rotation(axis: Array, angle: Array) -> Array:
    """Rodrigues: the rotation by ``angle`` about the unit ``axis``."""
    x, y, z = axis[0], axis[1], axis[2]
    zero = jnp.zeros_like(x)
    k = jnp.stack([jnp.stack([zero, -z, y]), jnp.stack([z, zero, -x]), jnp.stack([-y, x, zero])])
    s, c = jnp.sin(angle), jnp.cos(angle)
    return c * jnp.eye(3) + s * k + (1.0 - c) * jnp.outer(axis, axis)


# Spatial vectors are pairs of 3-vectors: motions (angular, linear) and forces (moment, force).
# A parent -> link transform is ``(E, r)``: the link's axes ``E = R^T`` and its origin ``r`` in
# parent coordinates (Featherstone's ``X = [E 0; -E r x  E]``), applied without 6x6 matrices.


# The 3 x 3 products are written as elementwise products and sums, not ``@``: inside the rollout's
# scan over time, vmapped over scenarios, XLA's CPU backend (jaxlib 0.10) aborts on the dots of
# the bodies' scan (a layout check in its dot emitter); the sums also avoid a dot call per body.


def _mv(a, b):
    """``a @ b`` for a ``(3, 3)`` matrix and a 3-vector."""
    return jnp.sum(a * b[None, :], axis=1)


def _mtv(a, b):
    """``a.T @ b`` for a ``(3, 3)`` matrix and a 3-vector."""
    return jnp.sum(a * b[:, None], axis=0)


def _motion(x, m):
    """``X m``: a motion vector from parent to link coordinates."""
    e, r = x
    w, v = m
    return _mv(e, w), _mv(e, v - jnp.cross(r, w))


def _force_back(x, f):
    """``X^T f``: a force from link to parent coordinates."""
    e, r = x
    n, lin = _mtv(e, f[0]), _mtv(e, f[1])
    return n + jnp.cross(r, lin), lin


def _cross_motion(a, b):
    """``a x b`` for motion vectors."""
    return jnp.cross(a[0], b[0]), jnp.cross(a[1], b[0]) + jnp.cross(a[0], b[1])


def _cross_force(a, f):
    """``a x* f``: a motion vector acting on a force."""
    return jnp.cross(a[0], f[0]) + jnp.cross(a[1], f[1]), jnp.cross(a[0], f[1])


def _inertia_times(body, m):
    """``I m``: the spatial inertia (mass, com, inertia about the com) at the link origin."""
    mass, com, inertia = body
    w, v = m
    p = mass * (v + jnp.cross(w, com))
    return _mv(inertia, w) + jnp.cross(com, p), p


def _kinds(chain: Chain) -> tuple[Array, Array]:
    """Per body 1.0 where the joint is revolute (prismatic), else 0.0: static constants."""
    revolute = jnp.asarray(
        [k == REVOLUTE for k in chain.joint_types], jnp.asarray(chain.axes).dtype
    )
    return revolute, 1.0 - revolute


def _transforms(chain: Chain, q: Array) -> tuple[Array, Array]:
    """``(E, r)`` parent -> link of every body at the positions ``q``: ``(n, 3, 3)``, ``(n, 3)``.
    A revolute joint turns by ``q_i``, a prismatic one slides by it (the other part is zero)."""
    revolute, prismatic = _kinds(chain)
    turn = jax.vmap(_axis_rotation)(chain.axes, q * revolute)
    rot = jnp.asarray(chain.rotations)
    e = jnp.swapaxes(jnp.sum(rot[:, :, :, None] * turn[:, None, :, :], axis=2), -1, -2)
    slide = chain.axes * (q * prismatic)[:, None]
    r = chain.translations + jnp.sum(rot * slide[:, None, :], axis=2)
    return e, r


def _rnea(chain, params, xs, qd, qdd, base_acceleration):
    """The two passes of RNEA, without the damping: ``lax.scan`` over the bodies (so the
    program's size does not grow with ``n``), out to the tip and back."""
    revolute, prismatic = _kinds(chain)
    zero = jnp.zeros(3)

    def subspace(axis, rev, pri, rate):
        return axis * (rate * rev), axis * (rate * pri)

    def outward(carry, body):
        v, a = carry
        e, r, axis, rev, pri, rate, accel, mass, com, inertia = body
        vj = subspace(axis, rev, pri, rate)
        moved = _motion((e, r), v)
        v = (moved[0] + vj[0], moved[1] + vj[1])
        moved, sa, ca = _motion((e, r), a), subspace(axis, rev, pri, accel), _cross_motion(v, vj)
        a = (moved[0] + sa[0] + ca[0], moved[1] + sa[1] + ca[1])
        inertial = _inertia_times((mass, com, inertia), a)
        gyroscopic = _cross_force(v, _inertia_times((mass, com, inertia), v))
        force = jnp.stack([inertial[0] + gyroscopic[0], inertial[1] + gyroscopic[1]])
        return (v, a), force

    bodies = (*xs, chain.axes, revolute, prismatic, qd, qdd)
    bodies = (*bodies, params.mass, params.com, params.inertia)
    _, forces = jax.lax.scan(outward, ((zero, zero), (zero, base_acceleration)), bodies)

    def inward(child, body):
        e, r, axis, rev, pri, force = body
        total = (force[0] + child[0], force[1] + child[1])
        tau = rev * jnp.sum(axis * total[0]) + pri * jnp.sum(axis * total[1])
        return _force_back((e, r), total), tau

    back = (*xs, chain.axes, revolute, prismatic, forces)
    _, tau = jax.lax.scan(inward, (zero, zero), back, reverse=True)
    return tau


def rnea(
    chain: Chain, params: RigidBodyParams, q: Array, qd: Array, qdd: Array, *, gravity=True
) -> Array:
    """Featherstone's recursive Newton-Euler: ``M q'' + C q' + G + D q'`` (``G`` only with
    ``gravity``), shape ``(n,)``. Gravity enters as the base accelerating at ``-g``."""
    base = -chain.gravity if gravity else jnp.zeros(3)
    tau = _rnea(chain, params, _transforms(chain, q), qd, qdd, base)
    return tau + params.damping * qd


def inverse_dynamics(chain: Chain, params: RigidBodyParams, q, qd, qdd) -> Array:
    """``tau = M(q) q'' + C(q, q') q' + G(q) + D q'``."""
    return rnea(chain, params, q, qd, qdd)


def bias(chain: Chain, params: RigidBodyParams, q: Array, qd: Array) -> Array:
    """``h(q, q') = C q' + G + D q'`` = RNEA at ``q'' = 0``."""
    return rnea(chain, params, q, qd, jnp.zeros_like(qd))


def mass_matrix(chain: Chain, params: RigidBodyParams, q: Array) -> Array:
    """``M(q)``, ``(n, n)``, column by column from RNEA (``q' = 0``, ``q'' = e_j``, no gravity),
    the columns batched by ``vmap``; symmetrised (the halves agree to rounding)."""
    xs = _transforms(chain, q)
    zero = jnp.zeros(chain.dof)

    def column(unit):
        return _rnea(chain, params, xs, zero, unit, jnp.zeros(3))

    m = jax.vmap(column, out_axes=1)(jnp.eye(chain.dof))
    return 0.5 * (m + m.T)


def mass_and_bias(chain: Chain, params: RigidBodyParams, q: Array, qd: Array):
    """``(M(q), h(q, q'))`` from one RNEA batched over ``n + 1`` right-hand sides: the ``n``
    columns of :func:`mass_matrix` and :func:`bias`'s ``(q', 0, gravity)``, sharing the
    joints' transforms (one traced RNEA instead of two)."""
    n = chain.dof
    xs = _transforms(chain, q)
    qd = jnp.asarray(qd)
    rates = jnp.concatenate([jnp.zeros((n, n), qd.dtype), qd[None]])
    accels = jnp.concatenate([jnp.eye(n, dtype=qd.dtype), jnp.zeros((1, n), qd.dtype)])
    g = jnp.asarray(chain.gravity)
    bases = jnp.concatenate([jnp.zeros((n, 3), g.dtype), -g[None]])
    out = jax.vmap(lambda r, a, b: _rnea(chain, params, xs, r, a, b))(rates, accels, bases)
    m = out[:n].T
    return 0.5 * (m + m.T), out[n] + params.damping * qd


def forward(chain: Chain, params: RigidBodyParams, q, qd, u, d) -> Array:
    """``q'' = M(q)^-1 (u - d - h(q, q'))`` by a Cholesky solve."""
    m, h = mass_and_bias(chain, params, q, qd)
    rhs = jnp.asarray(u) - jnp.asarray(d) - h
    return cho_solve((jnp.linalg.cholesky(m), True), rhs)


def _split(x, n: int) -> tuple[Array, Array]:
    q = jnp.stack([x[2 * i] for i in range(n)])
    qd = jnp.stack([x[2 * i + 1] for i in range(n)])
    return q, qd


def plant(chain: Chain, name: str = "rigid_body") -> tuple[Plant, RigidBodyParams]:
    """The :class:`Plant` of ``chain`` (state ``[q1, q1', ..., qn, qn']``, axes named after the
    joints) and its nominal parameters. ``inverse(params, x, v)`` is RNEA at ``q'' = v``;
    ``out_of_range`` flags a joint beyond its limits or a state component beyond 1e4."""
    n = chain.dof
    geometry = chain  # the closures hold the geometry; params arrive as the argument

    def dynamics(params, x, u, d):
        q, qd = _split(x, n)
        qdd = forward(geometry, params, q, qd, u, d)
        return jnp.stack([qd, qdd], axis=1).reshape(2 * n)

    def inverse(params, x, v):
        q, qd = _split(x, n)
        return rnea(geometry, params, q, qd, jnp.asarray(v))

    def out_of_range(x):
        xs = jnp.stack(list(x)) if isinstance(x, tuple) else jnp.asarray(x)
        q = xs[0::2]
        beyond = jnp.any(q < geometry.lower) | jnp.any(q > geometry.upper)
        return beyond | (jnp.max(jnp.abs(xs)) > RUNAWAY)

    axes = chain.names if len(chain.names) == n else ()
    made = make_plant(name, n, dynamics, inverse, axes=axes, out_of_range=out_of_range)
    return made, chain.params
