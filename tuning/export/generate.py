"""The sampled-data controller of a closed loop, generated as C99 from its traced JAX step.

:func:`generate` traces what :func:`dobjax.simulate` runs at each sample of a
:class:`~dobjax.loop.SampledData` loop, :func:`dobjax.simulation.sample_update` (the controller's
``step``, its state advanced over the period by the loop's discretisation, the command latched
with the loop's delay) followed by the actuator's saturation, and the controller's ``init``.
:mod:`tuning.export.jaxpr_c` translates both jaxprs: the gains and ``Gamma`` are ``static
const`` arrays, everything that depends on them alone is folded, the rest is one C statement
per scalar. So the C is the Python controller itself, for every controller and plant whose
primitives the translator knows, and cannot drift from it.

The C interface (``dobjax_controller.h``) is fixed: ``dobjax_init(s, x0)`` and
``dobjax_step(s, x, ref, u)`` with the measured state interleaved as in dobjax
(``q_1, q_1', q_2, q_2', ...``), ``ref[3 i + j]`` axis ``i``'s ``q_d, q_d', q_d''`` and ``u``
the (saturated) command to hold until the next call. What cannot be exported is refused with
:class:`ExportError`, in one line naming the reason (a primitive the translator does not know,
a controller that reads the time or an initial state that reads the reference).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from dobjax import simulation
from dobjax.fastmath import unstack
from dobjax.loop import ActuatorLimit, ClosedLoop, SampledData, saturate
from dobjax.scenario import ReferenceSample
from tuning.errors import UserError
from tuning.export.jaxpr_c import Const, Translator, UnsupportedPrimitiveError, literal


class ExportError(UserError, ValueError):
    """A controller, plant or gain file that cannot be exported; the message says why."""


#: The C names of the generated arrays.
PREFIX = "dobjax_"


class Generated(NamedTuple):
    """The generated C and what it holds."""

    header: str  # dobjax_controller.h
    source: str  # dobjax_controller.c
    constants: dict[str, np.ndarray]  # the static const arrays by C name (gains, Gamma, limit)
    state_layout: list[str]  # the controller state's components, in the C state's order
    gamma: np.ndarray | None  # the update matrix (exact, tustin), None for forward Euler
    statements: int  # C statements of dobjax_step
    # what was translated, with the gains bound: init(x0) -> c (nc,) and
    # step(c, pending, x, ref) -> (c_next, pending_next, u)
    init: Any = None
    step: Any = None


def reference_sample(ref, n: int) -> ReferenceSample:
    """``ref[3 i + j]`` (axis ``i``'s ``q_d, q_d', q_d''``) as a :class:`ReferenceSample`."""
    r = jnp.asarray(ref).reshape(n, 3)
    return ReferenceSample(q=r[:, 0], dq=r[:, 1], ddq=r[:, 2])


def flat_reference(r: ReferenceSample) -> np.ndarray:
    """A :class:`ReferenceSample` (fields (..., n)) as ``ref[..., 3 i + j]``."""
    q, dq, ddq = (np.asarray(v) for v in r)
    return np.stack([q, dq, ddq], axis=-1).reshape(*q.shape[:-1], 3 * q.shape[-1])


def _names(tree, prefix: str) -> list[tuple[str, Any]]:
    """``(C name, leaf)`` of each leaf of a pytree of arrays (a NamedTuple's field names)."""
    out = []
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        keys = [getattr(k, "name", getattr(k, "key", getattr(k, "idx", k))) for k in path]
        out.append((prefix + "_".join(str(k) for k in keys), leaf))
    return out


def _layout(c0) -> list[str]:
    """The flattened controller state's components, named (``x_hat[0,1]``)."""
    out = []
    for path, leaf in jax.tree_util.tree_flatten_with_path(c0)[0]:
        name = ".".join(str(getattr(k, "name", getattr(k, "idx", k))) for k in path)
        shape = np.shape(leaf)
        for idx in np.ndindex(*shape):
            out.append(name + (f"[{','.join(map(str, idx))}]" if idx else ""))
    return out


def _translate(what: str, fn, translator: Translator, *args):
    """Traces ``fn`` at ``args`` (pytrees of element arrays' example values) and runs it."""
    closed = jax.make_jaxpr(fn)(*(a[0] for a in args))
    elements = [e for a in args for e in a[1]]
    try:
        return translator.run_closed(closed, elements)
    except UnsupportedPrimitiveError as e:
        raise ExportError(f"{what}: the C generator does not know {e}") from None


def generate(
    loop: ClosedLoop, gains, x0, r0: ReferenceSample, *, description: str = ""
) -> Generated:
    """The C of ``loop``'s sampled-data controller with ``gains`` (module docstring).

    ``x0`` and ``r0`` are an example initial state and reference (the shapes, and the point
    where ``Gamma`` is formed: it must not depend on it). ``ExportError`` if the loop has no
    :class:`~dobjax.loop.SampledData` part or the controller cannot be translated.
    """
    sampled = loop.part(SampledData)
    if sampled is None:
        raise ExportError("the loop has no control period: a sampled-data controller is needed")
    controller, plant = loop.controller, loop.plant
    actuator = loop.part(ActuatorLimit)
    limit = None if actuator is None else np.asarray(actuator.limit, dtype=np.float64)
    n = plant.dof
    period = float(sampled.period)
    delay = int(sampled.delay)
    x0 = jnp.asarray(x0, jnp.float64)
    c0 = controller.init(gains, 0.0, x0, r0)
    flat0, unravel = ravel_pytree(c0)
    nc = int(flat0.size)
    ref0 = jnp.asarray(flat_reference(r0))

    # Gamma, from the gains alone: formed here and folded, or refused
    gamma = None
    if sampled.discretisation != "euler" and nc:
        t = Translator(prefix="g")

        def gamma_of(x0_, ref_):
            r_ = reference_sample(ref_, n)
            c_ = controller.init(gains, 0.0, x0_, r_)
            return simulation.state_update_gain(
                controller, gains, sampled.discretisation, period, c_, unstack(x0_), r_
            )

        why = (
            f"the {sampled.discretisation} discretisation of this controller forms its update "
            "matrix from the state Jacobian at the first sample, which here depends on the "
            "measured state (it is not a matrix of the gains alone); export it with "
            "simulation.discretisation \"euler\""
        )  # fmt: skip
        try:
            closed = jax.make_jaxpr(gamma_of)(x0, ref0)
            (g,) = t.run_closed(
                closed, [Translator.symbolic("x0", (2 * n,)), Translator.symbolic("ref", (3 * n,))]
            )
        except UnsupportedPrimitiveError:
            raise ExportError(why) from None
        if not all(isinstance(v, Const) for v in g.reshape(-1)):
            raise ExportError(why)
        gamma = np.asarray([v.value for v in g.reshape(-1)], dtype=np.float64).reshape(nc, nc)

    hold0 = simulation.initial_hold(
        controller.step(gains, c0, 0.0, unstack(x0), r0).u,
        controller.step(gains, c0, 0.0, unstack(x0), r0).estimate, delay,
    )  # fmt: skip

    gain_leaves = _names(gains, PREFIX)
    constants: dict[str, np.ndarray] = {
        name: np.asarray(leaf, dtype=np.float64) for name, leaf in gain_leaves
    }
    if gamma is not None:
        constants[PREFIX + "gamma"] = gamma
    if limit is not None:
        constants[PREFIX + "limit"] = limit

    def step_fn(g_, gamma_, c_, pending_, t_, x_, ref_):
        c = unravel(c_)
        hold = hold0._replace(pending=pending_ if delay else ())
        if gamma is not None:
            upd = simulation.sample_update(controller, g_, jnp.asarray(period), delay, gamma_)
        else:
            upd = simulation.sample_update(controller, g_, jnp.asarray(period), delay, None)
        c_next, hold_next = upd(c, hold, t_, unstack(x_), reference_sample(ref_, n))
        u = hold_next.u if limit is None else saturate(hold_next.u, jnp.asarray(limit))
        return ravel_pytree(c_next)[0], hold_next.pending if delay else jnp.zeros(0), u

    step_t = Translator(prefix="t")
    g_in = jax.tree.unflatten(
        jax.tree.structure(gains),
        [Translator.constant(np.asarray(leaf, np.float64), name) for name, leaf in gain_leaves],
    )
    gamma_ex = jnp.zeros((nc, nc)) if gamma is None else jnp.asarray(gamma)
    gamma_in = Translator.constant(gamma_ex, PREFIX + "gamma" if gamma is not None else None)
    c_in = Translator.symbolic("c", (nc,))
    pend_in = Translator.symbolic("pending", (n if delay else 0,))
    t_in = Translator.symbolic("t", ())
    x_in = Translator.symbolic("x", (2 * n,))
    ref_in = Translator.symbolic("ref", (3 * n,))
    pending_ex = jnp.zeros(n) if delay else jnp.zeros(0)
    c_next, pending_next, u = _translate(
        "the controller's step", step_fn, step_t,
        (gains, jax.tree.leaves(g_in)), (gamma_ex, [gamma_in]), (flat0, [c_in]),
        (pending_ex, [pend_in]), (jnp.zeros(()), [t_in]), (x0, [x_in]), (ref0, [ref_in]),
    )  # fmt: skip
    outputs = [*c_next.reshape(-1), *pending_next.reshape(-1), *u.reshape(-1)]
    if "t[0]" in step_t.reads(outputs):
        raise ExportError("the controller's step reads the time t, which the C interface lacks")

    def init_fn(g_, x_, ref_):
        return ravel_pytree(controller.init(g_, 0.0, x_, reference_sample(ref_, n)))[0]

    init_t = Translator(prefix="t")
    (c_init,) = _translate(
        "the controller's init", init_fn, init_t,
        (gains, jax.tree.leaves(g_in)), (x0, [Translator.symbolic("x0", (2 * n,))]),
        (ref0, [Translator.symbolic("ref", (3 * n,))]),
    )  # fmt: skip
    init_out = list(c_init.reshape(-1))
    if any(r.startswith("ref[") for r in init_t.reads(init_out)):
        raise ExportError(
            "the controller's init reads the reference, which dobjax_init(s, x0) is not given"
        )

    step_lines = step_t.statements(outputs)
    used = {r.split("[")[0] for r in step_t.reads(outputs) | init_t.reads(init_out)}
    used |= {_origin_name(v) for v in [*outputs, *init_out] if isinstance(v, Const)}
    source = _source(
        description, constants, used, nc, n, delay,
        init_t.statements(init_out), init_out, step_lines, c_next, pending_next, u,
        "x0" in {r.split("[")[0] for r in init_t.reads(init_out)},
    )  # fmt: skip
    header = _header(description, n, period, nc, delay, _layout(c0), plant)
    gamma_j = jnp.zeros((nc, nc)) if gamma is None else jnp.asarray(gamma)
    return Generated(
        header, source, constants, _layout(c0), gamma, len(step_lines),
        init=lambda x_: init_fn(gains, x_, ref0),
        step=lambda c_, p_, x_, ref_: step_fn(gains, gamma_j, c_, p_, jnp.zeros(()), x_, ref_),
    )  # fmt: skip


def _origin_name(v: Const) -> str | None:
    return None if v.origin is None else v.origin.split("[")[0]


def _value(v) -> str:
    if isinstance(v, Const):
        return v.origin if v.origin is not None else literal(v.value, np.float64)
    return v.expr


def _array_decl(name: str, a: np.ndarray) -> str:
    flat = np.asarray(a, dtype=np.float64).reshape(-1)
    shape = "x".join(map(str, np.shape(a))) or "scalar"
    body = ",\n    ".join(
        ", ".join(literal(v) for v in flat[i : i + 4]) for i in range(0, flat.size, 4)
    )
    decl = f"static const double {name}[{max(flat.size, 1)}]"
    return f"/* {shape}, row-major */\n{decl} = {{\n    {body}\n}};"


def _source(
    description, constants, used, nc, n, delay, init_lines, init_out, step_lines, c_next,
    pending_next, u, init_reads_x0,
) -> str:  # fmt: skip
    out = [
        "/* dobjax_controller.c: the sampled-data controller, generated by `dobjax export` from",
        f" * {description}." if description else " * its traced JAX step.",
        " * Generated code: regenerate it rather than edit it (docs/export.md). */",
        "#include <math.h>",
        "#include <stddef.h>",
        "#include <string.h>",
        "",
        '#include "dobjax_controller.h"',
        "",
    ]
    for name, a in constants.items():
        if name in used:
            out += [_array_decl(name, a), ""]
    out += ["size_t dobjax_state_size(void)", "{", "    return sizeof(dobjax_state);", "}", ""]
    out += ["void dobjax_init(dobjax_state *s, const double *x0)", "{"]
    if not init_reads_x0:
        out.append("    (void)x0;")
    out += ["    " + line for line in init_lines]
    for i, v in enumerate(init_out):
        out.append(f"    s->c[{i}] = {_value(v)};")
    if delay:
        out += [f"    s->pending[{i}] = 0.0;" for i in range(n)]
    if not nc and not delay:
        out.append("    s->unused = 0;")
    out += ["}", ""]
    out += ["void dobjax_step(dobjax_state *s, const double *x, const double *ref, double *u)", "{"]
    if nc:
        out += [f"    double c[{nc}];", "    memcpy(c, s->c, sizeof c);"]
    if delay:
        out += [f"    double pending[{n}];", "    memcpy(pending, s->pending, sizeof pending);"]
    if not nc and not delay:
        out.append("    (void)s;")
    out += ["    (void)x;", "    (void)ref;"]
    out += ["    " + line for line in step_lines]
    for i, v in enumerate(c_next.reshape(-1)):
        out.append(f"    s->c[{i}] = {_value(v)};")
    for i, v in enumerate(pending_next.reshape(-1)):
        out.append(f"    s->pending[{i}] = {_value(v)};")
    for i, v in enumerate(u.reshape(-1)):
        out.append(f"    u[{i}] = {_value(v)};")
    out += ["}", ""]
    return "\n".join(out)


def _units(plant) -> tuple[list[str], list[str]]:
    """Per state component and per input, its unit in words."""
    from tuning import plants

    try:
        spec = plants.get(plant.name)
        units = spec.units if spec.plant is plant else None
    except ValueError:
        units = None
    axes = plant.axis_names()
    state = []
    for i, a in enumerate(axes):
        unit = units[i] if units else "rad or m"
        state += [f"{a} [{unit}]", f"{a}' [{unit}/s]"]
    inputs = [
        f"u{i + 1}: axis {a}'s input, in the plant model's unit of u (a joint torque [N m] "
        "or force [N]; the arm's u1, u2 act as alpha_m u1, k_m u2: docs/plants.md)"
        for i, a in enumerate(axes)
    ]
    return state, inputs


def _header(description, n, period, nc, delay, layout, plant) -> str:
    state, inputs = _units(plant)
    lines = [
        "/* dobjax_controller.h: the sampled-data controller generated by `dobjax export`"
        + (f" from\n * {description}." if description else "."),
        " *",
        " * Call dobjax_init once with the first measured state, then dobjax_step once per period",
        " * DOBJAX_PERIOD, at each sample instant, and hold u until the next call (zero-order",
        " * hold). Re-entrant: all state lives in the dobjax_state the caller provides; x, ref",
        " * and u must not overlap.",
        " *",
        f" * x[{2 * n}]: the measured state, interleaved as in dobjax (q_1, q_1', q_2, q_2', ...):",
    ]
    lines += [f" *   x[{i}] {s}" for i, s in enumerate(state)]
    lines += [f" * ref[{3 * n}]: ref[3*i + j] is axis i's q_d, q_d', q_d'' at this sample:"]
    for i in range(n):
        a = state[2 * i].split(" [")[0]
        unit = state[2 * i].split(" [")[1].rstrip("]")
        lines.append(
            f" *   ref[{3 * i}] {a}_d [{unit}], ref[{3 * i + 1}] {a}_d' [{unit}/s], "
            f"ref[{3 * i + 2}] {a}_d'' [{unit}/s^2]"
        )
    lines += [f" * u[{n}]: the command to hold until the next call (after the actuator limit):"]
    lines += [f" *   u[{i}] {s}" for i, s in enumerate(inputs)]
    if nc:
        lines += [f" * The controller state c[{nc}]: " + ", ".join(layout) + "."]
    if delay:
        lines += [" * pending[]: the command of the last sample, applied at this one (delay 1)."]
    lines += [
        " */",
        "#ifndef DOBJAX_CONTROLLER_H",
        "#define DOBJAX_CONTROLLER_H",
        "",
        "#include <stddef.h>",
        "",
        f"#define DOBJAX_AXES {n}          /* number of axes/inputs */",
        f"#define DOBJAX_PERIOD {literal(period)}    /* the control period [s] */",
        f"#define DOBJAX_STATES {nc}       /* controller state components */",
        "",
        "struct dobjax_state {",
    ]
    if nc:
        lines.append(f"    double c[{nc}];  /* the controller state (layout above) */")
    if delay:
        lines.append(f"    double pending[{n}];  /* the command computed at the last sample */")
    if not nc and not delay:
        lines.append("    int unused;  /* this controller has no state */")
    lines += [
        "};",
        "typedef struct dobjax_state dobjax_state;   /* complete: callers may allocate it "
        "statically */",
        "",
        "size_t dobjax_state_size(void);             /* bytes of state the caller provides */",
        "void dobjax_init(dobjax_state *s, const double *x0);",
        "void dobjax_step(dobjax_state *s, const double *x, const double *ref, double *u);",
        "",
        "#endif",
        "",
    ]
    return "\n".join(lines)
