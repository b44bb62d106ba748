"""A traced JAX function (its jaxpr) translated to C99, one statement per scalar element.

The controllers and plants of :mod:`dobjax` work on a handful of scalars (a state of 2n
components, gains of a few entries per axis), so every array of their jaxprs is small and known
in shape. :class:`Translator` runs a jaxpr on *values* instead of arrays: every array becomes a
numpy array (dtype ``object``) of its elements, each a :class:`Const` (a number known now: a
gain, a literal, anything computed from them alone) or a :class:`Sym` (a C expression: an input
element, or a local variable the translator declared). Then

- an arithmetic primitive on constants is evaluated now (constant folding, in float64 as JAX
  evaluates it); on symbols it emits one C statement per element (``const double t12 = t7 *
  x[3];``);
- a primitive that only moves elements (slice, squeeze, reshape, broadcast, concatenate, split,
  stack, transpose, gather and scatter at constant indices, ...) emits nothing: it is applied
  to the elements' *indices* (the primitive run on an array of ids) and the result picks the
  elements it names, so its semantics are JAX's own;
- ``jit``, ``custom_jvp_call``, ``custom_vjp_call``, ``remat`` and ``closed_call`` are inlined,
  ``scan`` is unrolled, ``cond`` on a constant index takes its branch, and any primitive whose
  inputs are all constants is evaluated whatever it is (a matrix exponential of the gains);
- anything else is refused: :class:`UnsupportedPrimitiveError` names the primitive.

A constant that is an element of a named input array (a gain) keeps that name (its *origin*),
so the C refers to ``dobjax_K_o[1]`` rather than to the number. :meth:`Translator.statements`
returns only the statements an output needs (dead code is dropped), in order.

Arithmetic follows C99 with ``<math.h>``: ``fmax``/``fmin`` for ``max``/``min`` (XLA's
propagate NaN, ``fmax`` does not: the results differ only on NaN), ``rint`` for round to
nearest even, ``round`` for away from zero. Floating-point contraction must be off
(``-ffp-contract=off``) for the C to round as XLA's CPU code does.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend import core as jcore


class UnsupportedPrimitiveError(Exception):
    """A primitive the translator does not know, on a value it cannot fold."""

    def __init__(self, name: str, why: str = ""):
        self.primitive = name
        super().__init__(f"primitive {name!r}" + (f" ({why})" if why else ""))


@dataclass(frozen=True)
class Const:
    """A scalar known at translation time; ``origin`` the C name of the input element it is."""

    value: Any  # a numpy scalar of the element's dtype
    origin: str | None = None


@dataclass(frozen=True)
class Sym:
    """A scalar C expression: an input element or a declared local."""

    expr: str
    dtype: np.dtype


@dataclass
class _Statement:
    name: str
    ctype: str
    expr: str
    reads: frozenset


# -- C spelling


def ctype(dtype) -> str:
    """The C type of a JAX dtype."""
    dtype = np.dtype(dtype)
    if dtype == np.float64:
        return "double"
    if dtype == np.float32:
        return "float"
    if dtype == np.bool_:
        return "int"
    if dtype == np.int64:
        return "long long"
    if dtype == np.int32:
        return "int"
    if dtype == np.uint32:
        return "unsigned int"
    raise UnsupportedPrimitiveError("convert_element_type", f"no C type for dtype {dtype}")


def literal(value, dtype=None) -> str:
    """A C literal for a number: doubles with 17 significant digits (exact round trip)."""
    dtype = np.dtype(dtype if dtype is not None else np.asarray(value).dtype)
    if dtype == np.bool_:
        return "1" if bool(value) else "0"
    if np.issubdtype(dtype, np.integer):
        v = int(value)
        return str(v) if v >= 0 else f"({v})"
    v = float(value)
    if math.isnan(v):
        return "NAN"
    if math.isinf(v):
        return "HUGE_VAL" if v > 0 else "(-HUGE_VAL)"
    text = format(v, ".17g")
    if not any(c in text for c in ".en"):
        text += ".0"
    if dtype == np.float32:
        text += "f"
    return f"({text})" if v < 0 or text.startswith("-") else text


def _expr(v, dtype) -> str:
    """How an element reads in an expression."""
    if isinstance(v, Sym):
        return v.expr
    if v.origin is not None:
        return v.origin
    return literal(v.value, dtype)


def _reads(values) -> frozenset:
    """What an expression of ``values`` reads: symbols, and the named constants (origins)."""
    return frozenset(
        v.expr if isinstance(v, Sym) else v.origin
        for v in values
        if isinstance(v, Sym) or v.origin is not None
    )


# -- primitives: which only move elements, and which operands carry data

#: Primitives that only move elements; the operand positions that carry data (the others, such
#: as gather's indices, must be constants). ``None``: every operand.
MOVES: dict[str, tuple[int, ...] | None] = {
    "slice": (0,), "squeeze": (0,), "reshape": (0,), "broadcast_in_dim": (0,),
    "expand_dims": (0,), "transpose": (0,), "rev": (0,), "copy": (0,), "copy_p": (0,),
    "concatenate": None, "stack": None, "split": (0,), "pad": (0, 1), "gather": (0,),
    "dynamic_slice": (0,), "scatter": (0, 2), "dynamic_update_slice": (0, 1),
    "optimization_barrier": None,
}  # fmt: skip

#: Elementwise functions of one argument: (C spelling, numpy function for folding).
UNARY: dict[str, tuple[Callable[[str], str], Callable]] = {
    "neg": (lambda a: f"(-{a})", np.negative),
    "sin": (lambda a: f"sin({a})", np.sin),
    "cos": (lambda a: f"cos({a})", np.cos),
    "tan": (lambda a: f"tan({a})", np.tan),
    "asin": (lambda a: f"asin({a})", np.arcsin),
    "acos": (lambda a: f"acos({a})", np.arccos),
    "atan": (lambda a: f"atan({a})", np.arctan),
    "sinh": (lambda a: f"sinh({a})", np.sinh),
    "cosh": (lambda a: f"cosh({a})", np.cosh),
    "tanh": (lambda a: f"tanh({a})", np.tanh),
    "exp": (lambda a: f"exp({a})", np.exp),
    "exp2": (lambda a: f"exp2({a})", np.exp2),
    "log": (lambda a: f"log({a})", np.log),
    "log1p": (lambda a: f"log1p({a})", np.log1p),
    "expm1": (lambda a: f"expm1({a})", np.expm1),
    "sqrt": (lambda a: f"sqrt({a})", np.sqrt),
    "rsqrt": (lambda a: f"(1.0 / sqrt({a}))", lambda a: 1.0 / np.sqrt(a)),
    "cbrt": (lambda a: f"cbrt({a})", np.cbrt),
    "abs": (lambda a: f"fabs({a})", np.abs),
    "floor": (lambda a: f"floor({a})", np.floor),
    "ceil": (lambda a: f"ceil({a})", np.ceil),
    "is_finite": (lambda a: f"(isfinite({a}) != 0)", np.isfinite),
    "not": (lambda a: f"(!{a})", np.logical_not),
    "square": (lambda a: f"({a} * {a})", np.square),
    "logistic": (lambda a: f"(1.0 / (1.0 + exp(-{a})))", lambda a: 1.0 / (1.0 + np.exp(-a))),
    "erf": (lambda a: f"erf({a})", None),
    "sign": (
        lambda a: f"(({a} > 0.0) ? 1.0 : (({a} < 0.0) ? -1.0 : {a}))",
        np.sign,
    ),
}

#: Elementwise functions of two arguments.
BINARY: dict[str, tuple[Callable[[str, str], str], Callable]] = {
    "add": (lambda a, b: f"({a} + {b})", np.add),
    "sub": (lambda a, b: f"({a} - {b})", np.subtract),
    "mul": (lambda a, b: f"({a} * {b})", np.multiply),
    "div": (lambda a, b: f"({a} / {b})", np.divide),
    "rem": (lambda a, b: f"fmod({a}, {b})", np.fmod),
    "pow": (lambda a, b: f"pow({a}, {b})", np.power),
    "atan2": (lambda a, b: f"atan2({a}, {b})", np.arctan2),
    "max": (lambda a, b: f"fmax({a}, {b})", np.maximum),
    "min": (lambda a, b: f"fmin({a}, {b})", np.minimum),
    "eq": (lambda a, b: f"({a} == {b})", np.equal),
    "ne": (lambda a, b: f"({a} != {b})", np.not_equal),
    "lt": (lambda a, b: f"({a} < {b})", np.less),
    "le": (lambda a, b: f"({a} <= {b})", np.less_equal),
    "gt": (lambda a, b: f"({a} > {b})", np.greater),
    "ge": (lambda a, b: f"({a} >= {b})", np.greater_equal),
    "and": (lambda a, b: f"({a} && {b})", np.logical_and),
    "or": (lambda a, b: f"({a} || {b})", np.logical_or),
    "xor": (lambda a, b: f"({a} != {b})", np.logical_xor),
    "nextafter": (lambda a, b: f"nextafter({a}, {b})", np.nextafter),
}

#: Call-like primitives, inlined: the parameter that holds the body.
CALLS = {
    "jit": "jaxpr", "pjit": "jaxpr", "closed_call": "call_jaxpr", "core_call": "call_jaxpr",
    "custom_jvp_call": "call_jaxpr", "custom_vjp_call": "call_jaxpr",
    "custom_vjp_call_jaxpr": "fun_jaxpr", "remat": "jaxpr", "checkpoint": "jaxpr",
    "custom_lin": None,
}  # fmt: skip


def _body(eqn):
    """``(jaxpr, consts)`` of a call-like equation."""
    key = CALLS[eqn.primitive.name]
    if key is None:
        raise UnsupportedPrimitiveError(eqn.primitive.name)
    body = eqn.params[key]
    if isinstance(body, jcore.ClosedJaxpr):
        return body.jaxpr, list(body.consts)
    return body, []


def _aval(var):
    return var.aval


@dataclass
class Translator:
    """Runs jaxprs on element arrays and collects the C statements they need (module
    docstring). ``prefix`` names the locals (``t0``, ``t1``, ...)."""

    prefix: str = "t"
    _statements: list = field(default_factory=list)
    _count: itertools.count = field(default_factory=itertools.count)

    # -- values

    def local(self, expr: str, dtype, reads: frozenset) -> Sym:
        name = f"{self.prefix}{next(self._count)}"
        self._statements.append(_Statement(name, ctype(dtype), expr, reads))
        return Sym(name, np.dtype(dtype))

    @staticmethod
    def constant(array, name: str | None = None) -> np.ndarray:
        """The elements of a known array; with ``name`` each keeps its C name (``name[i]``,
        row-major)."""
        a = np.asarray(array)
        flat = [
            Const(a.dtype.type(v), None if name is None else f"{name}[{i}]")
            for i, v in enumerate(a.reshape(-1))
        ]
        return _array(flat, a.shape)

    @staticmethod
    def symbolic(name: str, shape, dtype=np.float64, offset: int = 0) -> np.ndarray:
        """The elements of an input array read as ``name[offset + i]`` (row-major)."""
        n = int(np.prod(shape, dtype=int))
        return _array([Sym(f"{name}[{offset + i}]", np.dtype(dtype)) for i in range(n)], shape)

    # -- running a jaxpr

    def run(self, jaxpr, consts: Sequence, args: Sequence[np.ndarray]) -> list[np.ndarray]:
        """The element arrays of ``jaxpr``'s outputs for those of its inputs."""
        env: dict = {}

        def read(atom):
            if isinstance(atom, jcore.Literal):
                return self.constant(np.asarray(atom.val, dtype=atom.aval.dtype))
            return env[atom]

        for v, c in zip(jaxpr.constvars, consts, strict=True):
            env[v] = c if isinstance(c, np.ndarray) and c.dtype == object else self.constant(c)
        for v, a in zip(jaxpr.invars, args, strict=True):
            env[v] = a
        for eqn in jaxpr.eqns:
            outs = self.equation(eqn, [read(a) for a in eqn.invars])
            for v, o in zip(eqn.outvars, outs, strict=True):
                if not isinstance(v, jcore.DropVar):
                    env[v] = o
        return [read(v) for v in jaxpr.outvars]

    def run_closed(self, closed, args) -> list[np.ndarray]:
        return self.run(closed.jaxpr, closed.consts, args)

    def equation(self, eqn, ins: list[np.ndarray]) -> list[np.ndarray]:
        name = eqn.primitive.name
        out_avals = [_aval(v) for v in eqn.outvars]
        if name in CALLS:
            body, consts = _body(eqn)
            if name == "custom_jvp_call" or name == "custom_vjp_call":
                pass  # the primal body; the derivative rules are not needed in C
            return self.run(body, consts, ins)
        if name in MOVES:
            return self._move(eqn, ins, out_avals)
        if all(_is_const(a) for a in ins):
            return self._fold(eqn, ins, out_avals)
        if name == "scan":
            return self._scan(eqn, ins)
        if name == "cond":
            index = ins[0]
            if _is_const(index):
                branch = eqn.params["branches"][int(_values(index).reshape(()))]
                return self.run_closed(branch, ins[1:])
            raise UnsupportedPrimitiveError(name, "a branch chosen at run time")
        if name == "select_n":
            return [self._select(ins, out_avals[0])]
        if name in UNARY:
            return [self._elementwise(name, ins, out_avals[0])]
        if name in BINARY:
            return [self._elementwise(name, ins, out_avals[0])]
        if name == "integer_pow":
            return [self._integer_pow(ins[0], int(eqn.params["y"]), out_avals[0])]
        if name == "round":
            return [self._round(ins[0], int(eqn.params["rounding_method"]), out_avals[0])]
        if name == "clamp":
            lo, x, hi = np.broadcast_arrays(*ins)
            dt = out_avals[0].dtype
            return [
                _map3(
                    lambda a, b, c: self._binary("min", self._binary("max", b, a, dt), c, dt),
                    lo, x, hi,
                )
            ]  # fmt: skip
        if name == "convert_element_type":
            return [self._convert(ins[0], out_avals[0].dtype)]
        if name == "dot_general":
            return [self._dot(ins, eqn.params["dimension_numbers"], out_avals[0])]
        if name in ("reduce_sum", "reduce_max", "reduce_min", "reduce_prod"):
            return [self._reduce(name, ins[0], eqn.params["axes"], out_avals[0])]
        if name == "cholesky":
            return [self._cholesky(ins[0], out_avals[0])]
        if name == "triangular_solve":
            return [self._triangular_solve(*ins, eqn.params, out_avals[0])]
        if name in ("cumsum", "cumprod", "cummax", "cummin"):
            p = eqn.params
            return [self._cumulative(name, ins[0], p["axis"], p["reverse"], out_avals[0])]
        raise UnsupportedPrimitiveError(name)

    # -- what each kind of primitive does

    def _fold(self, eqn, ins, out_avals):
        """Evaluates the primitive now, on the constants' values."""
        args = [jnp.asarray(_values(a)) for a in ins]
        with jax.default_device(jax.devices("cpu")[0]):
            out = eqn.primitive.bind(*args, **eqn.params)
        outs = out if eqn.primitive.multiple_results else [out]
        return [
            self.constant(np.asarray(o, dtype=av.dtype).reshape(av.shape))
            for o, av in zip(outs, out_avals, strict=True)
        ]

    def _move(self, eqn, ins, out_avals):
        """Applies a moving primitive to the elements' ids (module docstring)."""
        data = MOVES[eqn.primitive.name]
        data = range(len(ins)) if data is None else data
        pool: list = []
        args = []
        for i, a in enumerate(ins):
            if i in data:
                ids = np.arange(len(pool), len(pool) + a.size, dtype=np.float64)
                pool.extend(a.reshape(-1))
                args.append(jnp.asarray(ids.reshape(a.shape)))
            else:
                if not _is_const(a):
                    raise UnsupportedPrimitiveError(
                        eqn.primitive.name, "an index known only at run time"
                    )
                args.append(jnp.asarray(_values(a)))
        if len(pool) >= 2**53:
            raise UnsupportedPrimitiveError(eqn.primitive.name, "too many elements")
        params = dict(eqn.params)
        if eqn.primitive.name == "pad" or eqn.primitive.name == "concatenate":
            pass
        with jax.default_device(jax.devices("cpu")[0]):
            out = eqn.primitive.bind(*args, **_float_params(eqn.primitive.name, params))
        outs = out if eqn.primitive.multiple_results else [out]
        result = []
        for o, av in zip(outs, out_avals, strict=True):
            ids = np.asarray(o).reshape(-1)
            elems = []
            for v in ids:
                if np.isfinite(v) and v == int(v) and 0 <= int(v) < len(pool):
                    elems.append(pool[int(v)])
                else:  # a fill value (gather or scatter out of bounds): not an element
                    elems.append(Const(np.dtype(av.dtype).type(0)))
            result.append(_array(elems, av.shape))
        return result

    def _scan(self, eqn, ins):
        """``scan`` unrolled: its body run ``length`` times on the carry and each slice."""
        p = eqn.params
        n_consts, n_carry, length = p["num_consts"], p["num_carry"], p["length"]
        consts, carry, xs = (
            ins[:n_consts],
            ins[n_consts : n_consts + n_carry],
            ins[n_consts + n_carry :],
        )
        body = p["jaxpr"]
        ys_steps = []
        order = range(length - 1, -1, -1) if p["reverse"] else range(length)
        for i in order:
            out = self.run_closed(body, [*consts, *carry, *(x[i] for x in xs)])
            carry, ys = out[:n_carry], out[n_carry:]
            ys_steps.append((i, ys))
        ys_steps.sort(key=lambda t: t[0])
        stacked = []
        for j in range(len(eqn.outvars) - n_carry):
            parts = [ys[j] for _, ys in ys_steps]
            flat = [e for part in parts for e in part.reshape(-1)]
            shape = (length, *parts[0].shape) if parts else (0,)
            stacked.append(_array(flat, shape))
        return [*carry, *stacked]

    def _select(self, ins, aval):
        pred, *cases = np.broadcast_arrays(*ins)
        dt = aval.dtype

        def one(p, *cs):
            if isinstance(p, Const):
                return cs[int(p.value)]
            if len(cs) == 2:
                if cs[0] == cs[1]:
                    return cs[0]
                expr = f"({p.expr} ? {_expr(cs[1], dt)} : {_expr(cs[0], dt)})"
                return self.local(expr, dt, _reads([p, *cs]))
            expr = _expr(cs[-1], dt)
            for k in range(len(cs) - 2, -1, -1):
                expr = f"({p.expr} == {k} ? {_expr(cs[k], dt)} : {expr})"
            return self.local(expr, dt, _reads([p, *cs]))

        flat = [one(*els) for els in zip(*(a.reshape(-1) for a in (pred, *cases)), strict=True)]
        return _array(flat, pred.shape)

    def _elementwise(self, name, ins, aval):
        dt = aval.dtype
        if name in UNARY:
            (a,) = ins
            return _map1(lambda x: self._unary(name, x, dt), a)
        a, b = np.broadcast_arrays(*ins)
        return _map2(lambda x, y: self._binary(name, x, y, dt), a, b)

    def _unary(self, name, x, dt):
        spell, fn = UNARY[name]
        if isinstance(x, Const):
            if fn is None:
                raise UnsupportedPrimitiveError(name, "no constant folding")
            with np.errstate(all="ignore"):
                return Const(np.dtype(dt).type(fn(x.value)))
        return self.local(spell(x.expr), dt, _reads([x]))

    def _binary(self, name, x, y, dt):
        spell, fn = BINARY[name]
        if isinstance(x, Const) and isinstance(y, Const):
            with np.errstate(all="ignore"):
                return Const(np.dtype(dt).type(fn(x.value, y.value)))
        # exact for every finite operand: x + 0, x - 0, x * 1, x / 1
        if name in ("add", "sub") and _is_zero(y):
            return x
        if name == "add" and _is_zero(x):
            return y
        if name in ("mul", "div") and _is_one(y):
            return x
        if name == "mul" and _is_one(x):
            return y
        if name in ("max", "min") and np.issubdtype(dt, np.integer):
            op = ">" if name == "max" else "<"
            xe, ye = _expr(x, dt), _expr(y, dt)
            return self.local(f"(({xe} {op} {ye}) ? {xe} : {ye})", dt, _reads([x, y]))
        return self.local(spell(_expr(x, _dtype_of(x, dt)), _expr(y, _dtype_of(y, dt))), dt,
                          _reads([x, y]))  # fmt: skip

    def _integer_pow(self, a, y, aval):
        dt = aval.dtype

        def one(x):
            if isinstance(x, Const):
                return Const(np.dtype(dt).type(x.value**y))
            if y == 0:
                return Const(np.dtype(dt).type(1))
            # binary powering, as lax.integer_pow does it
            acc, base, k = None, x, abs(y)
            while k:
                if k & 1:
                    acc = base if acc is None else self._binary("mul", acc, base, dt)
                k >>= 1
                if k:
                    base = self._binary("mul", base, base, dt)
            if y < 0:
                acc = self._binary("div", Const(np.dtype(dt).type(1)), acc, dt)
            return acc

        return _map1(one, a)

    def _round(self, a, method, aval):
        dt = aval.dtype
        fn = "rint" if method == 1 else "round"  # lax.RoundingMethod: 0 away from zero, 1 even

        def one(x):
            if isinstance(x, Const):
                v = (
                    np.round(x.value)
                    if method == 1
                    else np.sign(x.value) * np.floor(np.abs(x.value) + 0.5)
                )
                return Const(np.dtype(dt).type(v))
            return self.local(f"{fn}({x.expr})", dt, _reads([x]))

        return _map1(one, a)

    def _convert(self, a, dtype):
        dtype = np.dtype(dtype)

        def one(x):
            src = _dtype_of(x, dtype)
            if isinstance(x, Const):
                return Const(dtype.type(x.value), x.origin if src == dtype else None)
            if src == dtype:
                return x
            if dtype == np.bool_:
                return self.local(f"({x.expr} != 0)", dtype, _reads([x]))
            return self.local(f"(({ctype(dtype)}){x.expr})", dtype, _reads([x]))

        return _map1(one, a)

    def _dot(self, ins, dimension_numbers, aval):
        (lc, rc), (lb, rb) = dimension_numbers
        lhs, rhs = ins
        lf = [d for d in range(lhs.ndim) if d not in lc and d not in lb]
        rf = [d for d in range(rhs.ndim) if d not in rc and d not in rb]
        L = np.transpose(lhs, (*lb, *lf, *lc))
        R = np.transpose(rhs, (*rb, *rf, *rc))
        B = int(np.prod([lhs.shape[d] for d in lb], dtype=int))
        M = int(np.prod([lhs.shape[d] for d in lf], dtype=int))
        N = int(np.prod([rhs.shape[d] for d in rf], dtype=int))
        K = int(np.prod([lhs.shape[d] for d in lc], dtype=int))
        L, R = L.reshape(B, M, K), R.reshape(B, N, K)
        dt = aval.dtype
        flat = [
            self._sum_of_products([(L[b, m, k], R[b, n, k]) for k in range(K)], dt)
            for b in range(B) for m in range(M) for n in range(N)
        ]  # fmt: skip
        return _array(flat, aval.shape)

    def _sum_of_products(self, pairs, dt):
        """``sum_k a_k b_k`` left to right, terms with a constant zero factor left out."""
        terms = []
        const = np.dtype(dt).type(0)
        for a, b in pairs:
            if _is_zero(a) or _is_zero(b):
                continue
            if isinstance(a, Const) and isinstance(b, Const):
                const = const + a.value * b.value
                continue
            terms.append(self._binary("mul", a, b, dt))
        if not terms:
            return Const(np.dtype(dt).type(const))
        acc = terms[0]
        for t in terms[1:]:
            acc = self._binary("add", acc, t, dt)
        return self._binary("add", acc, Const(np.dtype(dt).type(const)), dt)

    def _reduce(self, name, a, axes, aval):
        keep = [d for d in range(a.ndim) if d not in axes]
        moved = np.transpose(a, (*keep, *axes))
        moved = moved.reshape(int(np.prod([a.shape[d] for d in keep], dtype=int)), -1)
        dt = aval.dtype
        op = {"reduce_sum": "add", "reduce_max": "max", "reduce_min": "min",
              "reduce_prod": "mul"}[name]  # fmt: skip
        flat = []
        for row in moved:
            acc = row[0]
            for v in row[1:]:
                acc = self._binary(op, acc, v, dt)
            flat.append(acc)
        return _array(flat, aval.shape)

    def _cholesky(self, a, aval):
        """``L`` with ``a = L L^T`` (lower; the upper part zero), row by row, per batch."""
        dt = aval.dtype
        out = np.empty(a.shape, dtype=object)
        n = a.shape[-1]
        for idx in np.ndindex(*a.shape[:-2]):
            m, L = a[idx], np.empty((n, n), dtype=object)
            for i in range(n):
                for j in range(n):
                    if j > i:
                        L[i, j] = Const(np.dtype(dt).type(0))
                        continue
                    acc = m[i, j]
                    for k in range(j):
                        acc = self._binary(
                            "sub", acc, self._binary("mul", L[i, k], L[j, k], dt), dt
                        )
                    L[i, j] = (
                        self._unary("sqrt", acc, dt) if i == j
                        else self._binary("div", acc, L[j, j], dt)
                    )  # fmt: skip
            out[idx] = L
        return out

    def _triangular_solve(self, a, b, params, aval):
        """``op(a) x = b`` (``left_side``) or ``x op(a) = b`` by substitution, per batch."""
        dt = aval.dtype
        lower, left = bool(params["lower"]), bool(params["left_side"])
        transpose, unit = bool(params["transpose_a"]), bool(params["unit_diagonal"])
        out = np.empty(b.shape, dtype=object)
        n = a.shape[-1]
        for idx in np.ndindex(*b.shape[:-2]):
            m = a[idx] if a.ndim == b.ndim else a
            m = m.T if transpose else m
            low = lower != transpose  # op(a) is lower triangular
            rhs = b[idx]
            if not left:  # x M = B  <=>  M^T x^T = B^T
                m, low, rhs = m.T, not low, rhs.T
            x = np.empty(rhs.shape, dtype=object)
            order = range(n) if low else range(n - 1, -1, -1)
            for col in range(rhs.shape[1]):
                for i in order:
                    acc = rhs[i, col]
                    others = range(i) if low else range(i + 1, n)
                    for k in others:
                        acc = self._binary(
                            "sub", acc, self._binary("mul", m[i, k], x[k, col], dt), dt
                        )
                    x[i, col] = acc if unit else self._binary("div", acc, m[i, i], dt)
            out[idx] = x if left else x.T
        return out

    def _cumulative(self, name, a, axis, reverse, aval):
        """Prefix sums (products, maxima, minima) along ``axis``, in order."""
        op = {"cumsum": "add", "cumprod": "mul", "cummax": "max", "cummin": "min"}[name]
        moved = np.moveaxis(a, axis, 0).copy()
        order = range(moved.shape[0] - 1, -1, -1) if reverse else range(moved.shape[0])
        prev = None
        for i in order:
            row = moved[i : i + 1]
            if prev is not None:
                row = _map2(lambda x, y: self._binary(op, x, y, aval.dtype), prev, row)
                moved[i : i + 1] = row
            prev = row
        return np.moveaxis(moved, 0, axis)

    # -- the C

    def statements(self, outputs: Sequence) -> list[str]:
        """The declarations the ``outputs`` (elements) need, in order, dead ones left out."""
        live = set(_reads(outputs))
        keep = []
        for s in reversed(self._statements):
            if s.name in live:
                keep.append(s)
                live |= s.reads
        return [f"const {s.ctype} {s.name} = {s.expr};" for s in reversed(keep)]

    def reads(self, outputs: Sequence) -> set[str]:
        """Every expression the ``outputs`` read, through the statements they need (the inputs
        they depend on among them)."""
        live = set(_reads(outputs))
        for s in reversed(self._statements):
            if s.name in live:
                live |= s.reads
        return live


def _float_params(name: str, params: dict) -> dict:
    """A moving primitive's parameters for float64 ids instead of its own dtype."""
    if name == "scatter" and params.get("update_jaxpr") is not None:
        raise UnsupportedPrimitiveError(name, "a scatter that combines values")
    return params


def _array(flat: list, shape) -> np.ndarray:
    out = np.empty(len(flat), dtype=object)
    for i, v in enumerate(flat):
        out[i] = v
    return out.reshape(tuple(shape))


def _is_const(a: np.ndarray) -> bool:
    return all(isinstance(v, Const) for v in a.reshape(-1))


def _values(a: np.ndarray) -> np.ndarray:
    vals = [v.value for v in a.reshape(-1)]
    dtype = np.asarray(vals[0]).dtype if vals else np.float64
    return np.asarray(vals, dtype=dtype).reshape(a.shape)


def _is_zero(v) -> bool:
    return isinstance(v, Const) and np.asarray(v.value).dtype != np.bool_ and v.value == 0


def _is_one(v) -> bool:
    return isinstance(v, Const) and np.asarray(v.value).dtype != np.bool_ and v.value == 1


def _dtype_of(v, default) -> np.dtype:
    if isinstance(v, Sym):
        return v.dtype
    return np.asarray(v.value).dtype if v is not None else np.dtype(default)


def _map1(fn, a):
    return _array([fn(x) for x in a.reshape(-1)], a.shape)


def _map2(fn, a, b):
    return _array([fn(x, y) for x, y in zip(a.reshape(-1), b.reshape(-1), strict=True)], a.shape)


def _map3(fn, a, b, c):
    flat = [
        fn(x, y, z) for x, y, z in zip(a.reshape(-1), b.reshape(-1), c.reshape(-1), strict=True)
    ]
    return _array(flat, a.shape)


def trace(fn: Callable, *args):
    """The closed jaxpr of ``fn`` at example ``args`` (pytrees of arrays), its flattened
    inputs and the output tree: ``(closed_jaxpr, in_leaves, out_tree)``."""
    closed, out_shape = jax.make_jaxpr(fn, return_shape=True)(*args)
    return closed, jax.tree.leaves(args), jax.tree.structure(out_shape)
