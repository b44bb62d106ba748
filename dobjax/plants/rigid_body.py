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

Everything is computed in the base frame, about its origin (Featherstone's "absolute"
coordinates, *Rigid Body Dynamics Algorithms*, 2008, Sec. 5.3 and 6.2): the links' poses are the
prefix products of the joints' transforms (one short ``lax.scan`` of a 3 x 3 product per body),
each joint's spatial axis ``s_i`` and each body's spatial inertia ``I_i`` are then expressed
there, and the recursions become sums along the chain:

- velocities ``v_i = sum_{j <= i} s_j q'_j``, accelerations ``a_i = a_0 + sum_{j <= i}
  (s_j q''_j + (v_j x s_j) q'_j)`` with gravity as the base accelerating at ``a_0 = -g``;
- forces ``f_i = I_i a_i + v_i x* I_i v_i`` and torques ``tau_j = s_j . sum_{i >= j} f_i``
  (:func:`rnea`, the recursive Newton-Euler algorithm);
- ``M = sum_i m_i J_i^T J_i + W_i^T I_i W_i`` from the bodies' linear (at the centre of mass)
  and angular Jacobians (:func:`mass_matrix`), whose columns are the joints' axes and their
  lever arms; the sum over the bodies is a contraction.

The sums along the chain are products with triangular matrices of ones, so every operation but
the poses' scan acts on all bodies at once, and the program's size does not grow with ``n``.
:func:`bias` is ``h(q, q') = RNEA(q, q', 0)``, :func:`mass_and_bias` both from one pose
computation and :func:`forward` ``q'' = M^-1 (u - d - h)`` by a Cholesky solve. No Python
control flow touches a traced value: every function is jit-, vmap- and grad-clean.
:func:`plant` wraps a :class:`Chain` as a :class:`dobjax.plants.Plant`. Reading a URDF into a
:class:`Chain` is :func:`tuning.urdf.from_urdf` (docs/urdf.md).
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
    "input_response",
    "inverse_dynamics",
    "mass_and_bias",
    "mass_matrix",
    "plant",
    "rnea",
    "state_bounds",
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
    axis of length ``n`` (``gravity`` is ``(3,)``). ``velocity`` is each joint's speed limit
    (rad/s or m/s; ``+inf`` where none), None for none at all.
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
    velocity: Array | None = None  # (n,) joint speed limits (+inf where none)

    @property
    def dof(self) -> int:
        return len(self.joint_types)


jax.tree_util.register_dataclass(
    Chain,
    data_fields=[
        "axes", "rotations", "translations", "gravity", "lower", "upper", "params", "velocity",
    ],
    meta_fields=["joint_types", "names"],
)  # fmt: skip


# The products over every body at once are einsums (dots). An earlier version ran RNEA as two
# ``lax.scan``s over the bodies with its 3 x 3 products written as sums, because XLA's CPU
# backend (jaxlib 0.10) aborted on dots inside that scan (a layout check in its dot emitter):
# the one scan left, the poses', keeps its products as sums. Outside a scan the dots ran 3 to 6
# times faster than elementwise sums here (docs/urdf.md, "Speed").


def _mm(a, b):
    """``a @ b`` over the last two axes of ``(..., 3, 3)`` arrays."""
    return jnp.einsum("...ij,...jk->...ik", a, b)


def _mv(a, b):
    """``a @ b`` for ``(..., 3, 3)`` matrices and ``(..., 3)`` vectors."""
    return jnp.einsum("...ij,...j->...i", a, b)


def _cross(a, b):
    """``a x b`` over the last axis (3-vectors), without ``jnp.cross``'s moveaxis."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return jnp.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def _dot(a, b):
    return jnp.sum(a * b, axis=-1)


def _axis_rotation(axis: Array, angle: Array) -> Array:
    """Rodrigues, for every body: the rotations by ``angle`` (n,) about the unit ``axis`` (n, 3)."""
    x, y, z = axis[..., 0], axis[..., 1], axis[..., 2]
    zero = jnp.zeros_like(x)
    k = jnp.stack(
        [jnp.stack([zero, -z, y], -1), jnp.stack([z, zero, -x], -1), jnp.stack([-y, x, zero], -1)],
        axis=-2,
    )
    s, c = jnp.sin(angle)[..., None, None], jnp.cos(angle)[..., None, None]
    outer = axis[..., :, None] * axis[..., None, :]
    return c * jnp.eye(3, dtype=axis.dtype)[None] + s * k + (1.0 - c) * outer


def _kinds(chain: Chain) -> tuple[Array, Array]:
    """Per body 1.0 where the joint is revolute (prismatic), else 0.0: static constants."""
    revolute = jnp.asarray(
        [k == REVOLUTE for k in chain.joint_types], jnp.asarray(chain.axes).dtype
    )
    return revolute, 1.0 - revolute


class _Frames(NamedTuple):
    """The chain at the positions ``q``, in the base frame: each joint's spatial axis
    ``(w, v)`` about the base origin, and each link's rotation and origin."""

    s_w: Array  # (n, 3) angular part of s_i (the joint's axis; 0 for a prismatic joint)
    s_v: Array  # (n, 3) linear part of s_i (o_i x z_i; z_i for a prismatic joint)
    rot: Array  # (n, 3, 3) link i's axes in the base frame
    origin: Array  # (n, 3) link i's origin in the base frame [m]


def _compose(a, b):
    """The transform ``a`` then ``b`` (each ``(R, p)``, ``x_outer = p + R x_inner``), its
    products as elementwise sums (the body of a scan over the bodies: no dot there, see the
    note on dots above)."""
    (ra, pa), (rb, pb) = a, b
    return jnp.sum(ra[:, :, None] * rb[None, :, :], axis=1), pa + jnp.sum(ra * pb[None, :], axis=1)


def _frames(chain: Chain, q: Array) -> _Frames:
    """The links' poses (the prefix products of the joints' transforms: a ``lax.scan`` over the
    bodies of one 3 x 3 product each) and the joints' spatial axes at ``q``."""
    revolute, prismatic = _kinds(chain)
    axes = jnp.asarray(chain.axes)
    rot0 = jnp.asarray(chain.rotations)
    turn = _axis_rotation(axes, q * revolute)
    local_r = _mm(rot0, turn)
    local_p = jnp.asarray(chain.translations) + _mv(rot0, axes * (q * prismatic)[:, None])

    def step(pose, local):
        pose = _compose(pose, local)
        return pose, pose

    start = (jnp.eye(3, dtype=local_r.dtype), jnp.zeros(3, local_p.dtype))
    _, (rot, origin) = jax.lax.scan(step, start, (local_r, local_p))
    z = _mv(rot, axes)  # the joint axes in the base frame (a turn leaves its own axis)
    s_w = z * revolute[:, None]
    s_v = _cross(origin, z) * revolute[:, None] + z * prismatic[:, None]
    return _Frames(s_w, s_v, rot, origin)


class _Inertia(NamedTuple):
    """Spatial inertias about the base origin: mass, first moment ``h = m c`` and the rotational
    inertia about the origin ``Ibar = I_c + m (|c|^2 1 - c c^T)``; they add."""

    mass: Array  # (n,)
    h: Array  # (n, 3)
    ibar: Array  # (n, 3, 3)


def _inertias(frames: _Frames, params: RigidBodyParams) -> _Inertia:
    mass = jnp.asarray(params.mass)
    c = frames.origin + _mv(frames.rot, jnp.asarray(params.com))
    i_c = _mm(_mm(frames.rot, jnp.asarray(params.inertia)), jnp.swapaxes(frames.rot, -1, -2))
    eye = jnp.eye(3, dtype=c.dtype)[None]
    shift = _dot(c, c)[:, None, None] * eye - c[:, :, None] * c[:, None, :]
    return _Inertia(mass, mass[:, None] * c, i_c + mass[:, None, None] * shift)


def _apply(inertia: _Inertia, w, v):
    """``I m`` for motions ``m = (w, v)`` about the base origin: the force ``(n, f)``."""
    n = _mv(inertia.ibar, w) + _cross(inertia.h, v)
    f = inertia.mass[..., None] * v - _cross(inertia.h, w)
    return n, f


def _cumsum(x):
    """The sums out to each body, ``sum_{j <= i} x_j`` (a product with a triangular matrix)."""
    n = x.shape[0]
    return jnp.einsum("ij,jk->ik", jnp.tril(jnp.ones((n, n), x.dtype)), x)


def _reverse_cumsum(x):
    """The sums back from the tip, ``sum_{j >= i} x_j``."""
    n = x.shape[0]
    return jnp.einsum("ij,jk->ik", jnp.triu(jnp.ones((n, n), x.dtype)), x)


def _rnea(frames: _Frames, inertia: _Inertia, qd, qdd, base_acceleration) -> Array:
    """RNEA without the damping, in the base frame: velocities and accelerations as cumulative
    sums out to the tip, forces summed back from it (module docstring)."""
    sw, sv = frames.s_w, frames.s_v
    vw = _cumsum(sw * qd[:, None])
    vv = _cumsum(sv * qd[:, None])
    # s'_j = v_j x s_j (the spatial cross product of motions)
    dw = _cross(vw, sw)
    dv = _cross(vv, sw) + _cross(vw, sv)
    aw = _cumsum(sw * qdd[:, None] + dw * qd[:, None])
    av = _cumsum(sv * qdd[:, None] + dv * qd[:, None]) + base_acceleration[None]
    n_a, f_a = _apply(inertia, aw, av)
    n_v, f_v = _apply(inertia, vw, vv)
    # v x* (I v) = (w x n + v x f, w x f)
    n = n_a + _cross(vw, n_v) + _cross(vv, f_v)
    f = f_a + _cross(vw, f_v)
    n, f = _reverse_cumsum(n), _reverse_cumsum(f)
    return _dot(sw, n) + _dot(sv, f)


def _mass(frames: _Frames, params: RigidBodyParams) -> Array:
    """``M = sum_i m_i J_i^T J_i + W_i^T I_i W_i`` over the bodies, with ``J_i`` and ``W_i`` the
    linear (at the centre of mass) and angular Jacobians of body ``i`` in the base frame. Every
    lever arm is a distance between a joint and a centre of mass, so ``M`` keeps the precision
    of the links' own lengths; the composite-rigid-body sums about the base origin lost up to
    10x in the distal joints' small entries (tests/test_urdf.py's Lagrangian reference)."""
    n = frames.s_w.shape[0]
    below = jnp.tril(jnp.ones((n, n), frames.s_w.dtype))  # below[i, j] = 1 where j <= i
    c = frames.origin + _mv(frames.rot, jnp.asarray(params.com))  # (n, 3) centres of mass
    z = frames.s_w  # (n, 3) the revolute joints' axes (0 for a prismatic joint)
    slide = frames.s_v - _cross(frames.origin, z)  # the prismatic joints' axes (0 otherwise)
    arm = c[:, None, :] - frames.origin[None, :, :]  # (i, j, 3): c_i - o_j
    jv = (_cross(z[None, :, :], arm) + slide[None, :, :]) * below[:, :, None]  # (i, j, 3)
    jw = z[None, :, :] * below[:, :, None]
    i_c = _mm(_mm(frames.rot, jnp.asarray(params.inertia)), jnp.swapaxes(frames.rot, -1, -2))
    sm = jnp.sqrt(jnp.asarray(params.mass))[:, None, None]
    a = jnp.swapaxes(jv * sm, 1, 2).reshape(3 * n, n)
    w = jnp.swapaxes(jw, 1, 2)  # (i, 3, j)
    iw = jnp.einsum("iab,ibk->iak", i_c, w).reshape(3 * n, n)
    m = jnp.einsum("aj,ak->jk", a, a) + jnp.einsum("aj,ak->jk", w.reshape(3 * n, n), iw)
    return 0.5 * (m + m.T)


def rnea(
    chain: Chain, params: RigidBodyParams, q: Array, qd: Array, qdd: Array, *, gravity=True
) -> Array:
    """Featherstone's recursive Newton-Euler: ``M q'' + C q' + G + D q'`` (``G`` only with
    ``gravity``), shape ``(n,)``. Gravity enters as the base accelerating at ``-g``."""
    frames = _frames(chain, jnp.asarray(q))
    g = jnp.asarray(chain.gravity)
    base = -g if gravity else jnp.zeros_like(g)
    qd = jnp.asarray(qd)
    tau = _rnea(frames, _inertias(frames, params), qd, jnp.asarray(qdd), base)
    return tau + params.damping * qd


def inverse_dynamics(chain: Chain, params: RigidBodyParams, q, qd, qdd) -> Array:
    """``tau = M(q) q'' + C(q, q') q' + G(q) + D q'``."""
    return rnea(chain, params, q, qd, qdd)


def bias(chain: Chain, params: RigidBodyParams, q: Array, qd: Array) -> Array:
    """``h(q, q') = C q' + G + D q'`` = RNEA at ``q'' = 0``."""
    return rnea(chain, params, q, qd, jnp.zeros_like(jnp.asarray(qd)))


def mass_matrix(chain: Chain, params: RigidBodyParams, q: Array) -> Array:
    """``M(q)``, ``(n, n)``, from the bodies' Jacobians (symmetrised: the halves agree to
    rounding)."""
    frames = _frames(chain, jnp.asarray(q))
    return _mass(frames, params)


def mass_and_bias(chain: Chain, params: RigidBodyParams, q: Array, qd: Array):
    """``(M(q), h(q, q'))`` sharing the links' poses: :func:`mass_matrix` and :func:`bias` at
    once."""
    frames = _frames(chain, jnp.asarray(q))
    inertia = _inertias(frames, params)
    qd = jnp.asarray(qd)
    h = _rnea(frames, inertia, qd, jnp.zeros_like(qd), -jnp.asarray(chain.gravity))
    return _mass(frames, params), h + params.damping * qd


def forward(chain: Chain, params: RigidBodyParams, q, qd, u, d) -> Array:
    """``q'' = M(q)^-1 (u - d - h(q, q'))`` by a Cholesky solve."""
    m, h = mass_and_bias(chain, params, q, qd)
    rhs = jnp.asarray(u) - jnp.asarray(d) - h
    return cho_solve((jnp.linalg.cholesky(m), True), rhs)


def input_response(chain: Chain, params: RigidBodyParams, q, w) -> Array:
    """``M(q)^-1 w``: the change of ``q''`` that an input change ``w`` makes (the mass matrix
    alone, no bias), by a Cholesky solve."""
    m = mass_matrix(chain, params, q)
    return cho_solve((jnp.linalg.cholesky(m), True), jnp.asarray(w))


def _split(x, n: int) -> tuple[Array, Array]:
    q = jnp.stack([x[2 * i] for i in range(n)])
    qd = jnp.stack([x[2 * i + 1] for i in range(n)])
    return q, qd


def state_bounds(chain: Chain) -> tuple[tuple[float, float], ...]:
    """The box of valid states ``[q1, q1', ..., qn, qn']``: each joint's position limits and
    speed limit (``+-inf`` where none), the region :func:`plant`'s ``out_of_range`` tests
    (besides :data:`RUNAWAY`). Plain floats, from the chain's (concrete) limits."""
    n = chain.dof
    lower = [float(v) for v in jnp.asarray(chain.lower)]
    upper = [float(v) for v in jnp.asarray(chain.upper)]
    speed = [float("inf")] * n if chain.velocity is None else [
        float(v) for v in jnp.asarray(chain.velocity)
    ]  # fmt: skip
    out = []
    for i in range(n):
        out += [(lower[i], upper[i]), (-speed[i], speed[i])]
    return tuple(out)


def plant(chain: Chain, name: str = "rigid_body") -> tuple[Plant, RigidBodyParams]:
    """The :class:`Plant` of ``chain`` (state ``[q1, q1', ..., qn, qn']``, axes named after the
    joints) and its nominal parameters. ``inverse(params, x, v)`` is RNEA at ``q'' = v``;
    ``input_response(params, x, w)`` is ``M^-1 w`` (:func:`input_response`);
    ``out_of_range`` flags a state outside :func:`state_bounds` (a joint beyond its position
    limits or its speed limit) or a state component beyond :data:`RUNAWAY`."""
    n = chain.dof
    geometry = chain  # the closures hold the geometry; params arrive as the argument
    bounds = jnp.asarray(state_bounds(chain))  # (2n, 2)

    def dynamics(params, x, u, d):
        q, qd = _split(x, n)
        qdd = forward(geometry, params, q, qd, u, d)
        return jnp.stack([qd, qdd], axis=1).reshape(2 * n)

    def inverse(params, x, v):
        q, qd = _split(x, n)
        return rnea(geometry, params, q, qd, jnp.asarray(v))

    def response(params, x, w):
        q, _ = _split(x, n)
        return input_response(geometry, params, q, w)

    def out_of_range(x):
        xs = jnp.stack(list(x)) if isinstance(x, tuple) else jnp.asarray(x)
        beyond = jnp.any(xs < bounds[:, 0]) | jnp.any(xs > bounds[:, 1])
        return beyond | (jnp.max(jnp.abs(xs)) > RUNAWAY)

    # Each function is a ``jax.jit``: a rollout step calls them a dozen times (the plant at
    # every stage, the controller's model, the anti-windup), and a jitted function is traced,
    # differentiated and batched once per argument shape instead of at every call. XLA inlines
    # the calls, so the compiled step is the same. The integrator's later stages are one loop
    # (``rolled_stages``): the chain's dynamics are compiled once for them, not three times.
    axes = chain.names if len(chain.names) == n else ()
    made = make_plant(name, n, jax.jit(dynamics), jax.jit(inverse), axes=axes,
                      out_of_range=out_of_range, input_response=jax.jit(response),
                      rolled_stages=True)  # fmt: skip
    return made, chain.params
