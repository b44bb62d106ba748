"""``sin`` and ``cos`` of one angle from one range reduction, as plain vectorisable arithmetic.

XLA's float64 ``sin`` and ``cos`` on the CPU keep the loop they are fused into from being
vectorised: in the closed-loop rollout they cost several times the rest of the vector field.
:func:`sincos` computes both with a Cody-Waite reduction by pi/2 (pi/2 split into three parts,
accurate for |x| well beyond 1e5 rad) and the minimax polynomials of fdlibm's kernels on
[-pi/4, pi/4], in multiplies, adds and selects that fuse and vectorise with their neighbours.
Measured against numpy over [-50, 50] the error is at most 2.3e-16 (tests/test_fastmath.py).
Derivatives are the exact ones (``custom_jvp``): d sin = cos, d cos = -sin. Other precisions
use ``jnp.sin`` and ``jnp.cos``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array

_INV_PIO2 = 6.36619772367581382433e-01
_PIO2 = (1.57079632673412561417e00, 6.07710050630396597660e-11, 2.02226624879595063154e-21)
# sin(r) = r + r z S(z) and cos(r) = 1 - z/2 + z^2 C(z), z = r^2, |r| <= pi/4 (fdlibm).
_S = (
    -1.66666666666666324348e-01,
    8.33333333332248946124e-03,
    -1.98412698298579493134e-04,
    2.75573137070700676789e-06,
    -2.50507602534068634195e-08,
    1.58969099521155010221e-10,
)
_C = (
    4.16666666666666019037e-02,
    -1.38888888888741095749e-03,
    2.48015872894767294178e-05,
    -2.75573143513906633035e-07,
    2.08757232129817482790e-09,
    -1.13596475577881948265e-11,
)


def _horner(coefficients, z):
    p = coefficients[-1]
    for c in coefficients[-2::-1]:
        p = c + z * p
    return p


def _sincos64(x: Array) -> tuple[Array, Array]:
    k = jnp.round(x * _INV_PIO2)
    r = ((x - k * _PIO2[0]) - k * _PIO2[1]) - k * _PIO2[2]
    z = r * r
    s = r + r * z * _horner(_S, z)
    c = 1.0 - 0.5 * z + z * z * _horner(_C, z)
    quadrant = k - 4.0 * jnp.floor(0.25 * k)  # 0, 1, 2 or 3
    odd = (quadrant == 1.0) | (quadrant == 3.0)
    sin = jnp.where(odd, c, s)
    cos = jnp.where(odd, s, c)
    sin = jnp.where(quadrant >= 2.0, -sin, sin)
    cos = jnp.where((quadrant == 1.0) | (quadrant == 2.0), -cos, cos)
    return sin, cos


@jax.custom_jvp
def sincos(x: Array) -> tuple[Array, Array]:
    """``(sin(x), cos(x))`` elementwise; see the module docstring."""
    x = jnp.asarray(x)
    if x.dtype == jnp.float64:
        return _sincos64(x)
    return jnp.sin(x), jnp.cos(x)


@sincos.defjvp
def _sincos_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    s, c = sincos(x)
    return (s, c), (c * dx, -s * dx)


def unstack(a: Array, axis: int = -1) -> tuple[Array, ...]:
    """The slices of ``a`` along ``axis``, as ``tuple(jnp.moveaxis(a, axis, 0))`` gives them.

    One ``lax.split`` instead of an indexing per component: in reverse mode the cotangents of
    the parts are joined by one concatenation, where indexing gives each its own zero-padded
    copy of ``a`` to add up (inside a batched scan that is most of the backward pass).
    A tuple is taken to be unstacked already and returned as it is, so a function may be
    handed either the array or its components.
    """
    if isinstance(a, tuple):
        return a
    a = jnp.asarray(a)
    axis = axis % a.ndim
    parts = jax.lax.split(a, (1,) * a.shape[axis], axis=axis)
    return tuple(jax.lax.squeeze(p, (axis,)) for p in parts)


def stack(arrays, axis: int = 0) -> Array:
    """``jnp.stack(arrays, axis)``, written as a concatenation of the expanded arrays.

    Under ``vmap``, ``jnp.stack`` stacks on a new leading axis and then transposes the batch
    axis back to the front: a copy of the result inside the closed-loop step, for each stack. A
    concatenation keeps the batch axis where it is.
    """
    arrays = [jnp.asarray(a) for a in arrays]
    dtype = jnp.result_type(*arrays)
    axis = axis % (arrays[0].ndim + 1)
    return jax.lax.concatenate([jnp.expand_dims(a.astype(dtype), axis) for a in arrays], axis)


def sum_last(a: Array) -> Array:
    """``jnp.sum(a, axis=-1)`` written as adds of the slices, for short last axes.

    XLA's CPU backend hands small reductions to a library call that, batched by ``vmap`` inside
    a scan, costs more than the rest of the closed-loop step; unrolled adds fuse with their
    neighbours instead. The order of the adds is left to right, as a sequential sum.
    """
    parts = unstack(a, -1)
    out = parts[0]
    for p in parts[1:]:
        out = out + p
    return out
