"""Closed-loop rollout: plant (Section 4.1) and controller integrated together by one ``lax.scan``.

The closed loop is one ODE in ``y = (x, controller_state)``; a fixed-step integrator (RK4 by
default) advances it. Written for one scenario; batch it with ``jax.vmap`` over the scenario (and,
if wanted, the gains). Three entry points share one scan: :func:`rollout` returns the sampled
:class:`Trajectory`; :func:`rollout_final` only the end state (:class:`FinalState`);
:func:`rollout_summary` keeps only running integrals (a :class:`Summary`, the same numbers the
metrics of a trajectory give) so that memory does not grow with the horizon and, with
``checkpoint="steps"``, reverse-mode gradients store only the carry per step (with
``checkpoint="blocks"``, one per block of 10 steps; with ``checkpoint=True``, one per
sqrt(n)-step segment).

The plant is an argument (``plant=``, a :class:`dobjax.plants.Plant`; the telescopic arm by
default), so the same rollout runs any fully actuated mechanical system (docs/plants.md).

A rollout whose state stops being finite or leaves the plant's valid region has diverged
(docs/conventions.md#divergence): from that step on the state is frozen at its last valid value
and ``diverged`` is set, so a batch never fills with NaN and every consumer can tell. The arm's
region ends where its length falls to ``min_length`` (1 mm) or exceeds ``max_length`` (100 m
for a 1 m arm: an unstable loop growing exponentially); :func:`dobjax.plants.arm.plant` builds
the arm with other bounds.

Sampled-data control (``control_period=T``, a whole number ``m`` of steps ``dt``; ``None``, the
default, is the continuous-time loop above, whose code path is unchanged). The controller runs
at the sample instants ``t_j = j T`` only, as an embedded one does: at ``t_j`` its ``step`` is
evaluated on that sample's measurement ``y_j`` (one noise draw per sample), and

    c_{j+1} = c_j + T f_c(c_j, y_j, r(t_j))      (forward Euler over the period)
    u(t) = u_j  for t in [t_j, t_{j+1})           (zero-order hold; with control_delay = 1,
                                                   u_{j-1}, and 0 before the first sample)

where ``f_c`` is the controller's continuous-time state equation (the observer, Eq. 2, and the
estimation law, Eq. 3, of the DOB; Eqs. 8-10 of the adaptive controller). Forward Euler is what
the ZOH's order allows: the hold alone makes the sampled loop differ from the continuous one by
O(T), so a higher-order update of ``c`` with the measurement frozen would not raise that order
(tests/test_deploy.py measures first order: period = dt against the continuous loop, 0.3 s,
max state difference halving with dt). The plant is integrated by the rollout's integrator at
``dt`` with the held input. A controller pole ``-p`` becomes ``1 - p T`` per sample, stable for
``p T < 2``; the tuner keeps ``p T <= 0.5`` (``tuning.parameterisation.MAX_POLE_PERIOD``).

Actuator saturation (``input_limit``, (n,) > 0): the plant receives ``clip(u, -limit, limit)``
(:func:`saturate`), in either loop; ``u`` in the trajectory and the metrics is that input. The
controller is not told (no anti-windup): it is the paper's design, saturated.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from dobjax import hermite, integrate
from dobjax.controllers.base import Controller, split_axes
from dobjax.fastmath import sum_last, unstack
from dobjax.plants.arm import ARM
from dobjax.plants.base import Plant
from dobjax.scenario import (
    MeasurementNoise,
    ReferenceSample,
    Scenario,
    disturbance_at,
    initial_state,
    reference_at,
)


class Trajectory(NamedTuple):
    """A rollout sampled at ``N + 1`` instants ``t = 0, dt, ..., N dt``."""

    t: Array  # (N+1,)
    x: Array  # (N+1, 2n) plant state (the arm's [phi, phi', l, l'])
    reference: ReferenceSample  # fields (N+1, n)
    u: Array  # (N+1, n) plant input
    u_dot: Array  # (N+1, n) its time derivative along the closed-loop flow
    estimate: Any  # controller estimates, leading axis N+1
    diverged: Array  # () bool: the state became non-finite or left the plant's valid region
    diverged_at: Array  # () time of divergence, +inf if it never diverged


def num_steps(horizon: float, dt: float) -> int:
    """The number of steps ``N``; the horizon must be a whole number of steps."""
    if not (horizon > 0 and dt > 0):
        raise ValueError(f"horizon and dt must be positive, got horizon={horizon}, dt={dt}")
    n = round(horizon / dt)
    if abs(n * dt - horizon) > 1e-9 * horizon:
        raise ValueError(f"horizon {horizon} is not a whole number of steps dt={dt}")
    return n


def closed_loop(controller: Controller, gains: Any, scenario: Scenario, *, plant: Plant = ARM):
    """The closed-loop vector field ``f(t, (x, c)) -> ((x', c'), Sample)``, from ``t`` alone.

    The sample records the control, its time derivative along the closed-loop flow (one
    forward-mode product), the estimates and the reference. ``f.dynamics(t, y) -> (x', c')`` is
    the same field without the sample, for the integrator's later stages. It is the field the
    rollout integrates (:func:`_field`), fed with the reference and the disturbance evaluated
    at ``t`` instead of advanced by rotations.
    """
    _check_scenario(plant, scenario)
    field = _field(controller, gains, scenario.params, None, plant)

    def inputs(t):
        ref = lambda t_: reference_at(scenario.reference, t_)  # noqa: E731
        r, r_dot = jax.jvp(ref, (t,), (jnp.ones_like(t),))
        return r, r_dot, disturbance_at(scenario.disturbance, t)

    def f(t, y):
        return field(t, y, inputs(t), None, True)

    f.dynamics = lambda t, y: field(t, y, inputs(t), None, False)[0]
    return f


def _field(
    controller: Controller, gains: Any, params, noise: MeasurementNoise | None, plant, limit=None
):
    """The closed-loop field at one instant from its inputs there:
    ``dynamics(t, y, (r, r_dot, d), k, with_sample) -> (y_dot, Sample or None)``, ``k`` the step
    (for the measurement noise). With ``limit`` the plant gets the saturated input
    (:func:`saturate`), and the sample records it."""

    if limit is None:

        def law(t_, x_, c_, r_):
            return controller.step(gains, c_, t_, x_, r_)

    else:

        def law(t_, x_, c_, r_):
            out = controller.step(gains, c_, t_, x_, r_)
            return out._replace(u=saturate(out.u, limit))

    def dynamics(t, y, inputs, k, with_sample):
        x, c = y
        r, r_dot, d = inputs
        # The plant and the controller get the state as its components, split once per stage:
        # each split is one concatenation in reverse mode (fastmath.unstack).
        xs = unstack(x)
        xm = xs if noise is None else unstack(_measurement(noise, k, x))
        out = law(t, xm, c, r)
        x_dot = plant.dynamics(params, xs, out.u, d)
        y_dot = (x_dot, out.state_dot)
        if not with_sample:
            return y_dot, None
        one = jnp.ones_like(t)
        tangents = (one, unstack(x_dot), out.state_dot, r_dot)
        _, u_dot = jax.jvp(lambda *a: law(*a).u, (t, xm, c, r), tangents)
        return y_dot, _Sample(out.u, u_dot, out.estimate, r)

    return dynamics


class _Sample(NamedTuple):
    u: Array
    u_dot: Array
    estimate: Any
    reference: ReferenceSample


def saturate(u, limit):
    """The actuator's saturation ``clip(u, -limit, limit)`` per input (``limit`` (n,) > 0).

    Differentiable almost everywhere: the derivative is 1 inside the limits and 0 beyond them
    (at exactly ``|u| = limit`` JAX's ``clip`` picks one side), so a gradient through a saturated
    interval carries nothing of that interval's input.
    """
    limit = jnp.asarray(limit)
    return jnp.clip(u, -limit, limit)


class _Options(NamedTuple):
    """The static options the three entry points pass to :func:`_scan`, checked."""

    n: int  # steps
    dt: float
    integrator: str
    plant: Plant
    period_steps: int | None = None  # steps per control period; None: the continuous loop
    delay: int = 0  # control delay in periods (0 or 1)


def period_steps(control_period: float | None, dt: float) -> int | None:
    """The number of integration steps per control period (a whole number), or None."""
    if control_period is None:
        return None
    if not control_period > 0:
        raise ValueError(f"control_period must be positive, got {control_period}")
    m = round(control_period / dt)
    if m < 1 or abs(m * dt - control_period) > 1e-9 * control_period:
        raise ValueError(f"control_period {control_period} is not a whole number of steps dt={dt}")
    return m


def _options(
    horizon, dt, integrator, plant, scenario, control_period=None, control_delay=0
) -> _Options:
    n = num_steps(horizon, dt)
    m = period_steps(control_period, dt)
    if control_delay not in (0, 1):
        raise ValueError(f"control_delay must be 0 or 1 period, got {control_delay!r}")
    if control_delay and m is None:
        raise ValueError("control_delay needs a control_period (the sampled-data loop)")
    if integrator not in integrate.INTEGRATORS:
        raise ValueError(
            f"integrator must be one of {sorted(integrate.INTEGRATORS)}, got {integrator!r}"
        )
    if not isinstance(plant, Plant):
        raise TypeError(f"plant must be a dobjax.plants.Plant, got {type(plant).__name__}")
    _check_scenario(plant, scenario)
    return _Options(n, dt, integrator, plant, m, int(control_delay))


def _check_scenario(plant: Plant, scenario: Scenario) -> None:
    """The scenario's per-axis arrays must have one entry per degree of freedom of the plant."""
    n = plant.dof
    axes = jnp.shape(scenario.reference.offset)[-1:]
    offset = jnp.shape(scenario.initial_offset)[-1:]
    if axes != (n,) or offset != (2 * n,):
        raise ValueError(
            f"plant {plant.name!r} has {n} degrees of freedom, but the scenario's reference has "
            f"{axes[0] if axes else 1} axes and its initial offset {offset[0] if offset else 1} "
            f"components (expected {n} and {2 * n})"
        )


class _Signals(NamedTuple):
    """``sin`` and ``cos`` of every sinusoid's phase at the current instant."""

    reference: tuple[Array, Array]  # (n,) each
    disturbance: tuple[Array, Array]  # (n, J) each


def _rotation(omega, dt, dtype):
    """``(cos, sin)`` of ``omega dt``: the rotation that advances a phase by one interval."""
    a = jnp.asarray(omega, dtype) * jnp.asarray(dt, dtype)
    return jnp.cos(a), jnp.sin(a)


def _rotate(sc, rot):
    s, c = sc
    cr, sr = rot
    return s * cr + c * sr, c * cr - s * sr


class _TimeSignals(NamedTuple):
    """The time-only part of the closed loop, advanced by rotations instead of ``sin`` calls.

    A sinusoid's phase at ``t + dt/2`` and ``t + dt`` follows from its ``(sin, cos)`` at ``t`` by
    two fixed rotations, computed once per rollout. Each step starts from the end of the last, so
    a step costs no transcendental call for the reference and the disturbance (the rounding
    error grows by about one ulp per step: ~1e-12 relative after 10^4 steps).
    """

    omega_ref: Array  # (n,)
    omega_dist: Array  # (n, J)
    rotations: tuple  # per node offset (0.5, 1.0): ((ref cos, sin), (dist cos, sin))


def _time_signals(scenario: Scenario, dt: float, dtype) -> tuple[_TimeSignals, _Signals]:
    ref, dist = scenario.reference, scenario.disturbance
    w_ref = 2.0 * jnp.pi * jnp.asarray(ref.frequency, dtype)
    w_dist = 2.0 * jnp.pi * jnp.asarray(dist.frequency, dtype)
    rotations = tuple(
        (_rotation(w_ref, c * dt, dtype), _rotation(w_dist, c * dt, dtype)) for c in (0.5, 1.0)
    )
    p_ref = jnp.asarray(ref.phase, dtype)
    p_dist = jnp.asarray(dist.phase, dtype)
    sig0 = _Signals((jnp.sin(p_ref), jnp.cos(p_ref)), (jnp.sin(p_dist), jnp.cos(p_dist)))
    return _TimeSignals(w_ref, w_dist, rotations), sig0


def _advance(ts: _TimeSignals, sig: _Signals, node: float) -> _Signals:
    rot_ref, rot_dist = ts.rotations[(0.5, 1.0).index(node)]
    return _Signals(_rotate(sig.reference, rot_ref), _rotate(sig.disturbance, rot_dist))


def _inputs(scenario: Scenario, ts: _TimeSignals, sig: _Signals):
    """The reference sample, its time derivative (a tangent) and the disturbance at ``sig``."""
    ref, dist = scenario.reference, scenario.disturbance
    s, c = sig.reference
    a, w = jnp.asarray(ref.amplitude), ts.omega_ref
    aw, aww = a * w, a * w * w
    r = ReferenceSample(q=ref.offset + a * s, dq=aw * c, ddq=-aww * s)
    r_dot = ReferenceSample(q=aw * c, dq=-aww * s, ddq=-aww * w * c)
    d = dist.bias + sum_last(jnp.asarray(dist.amplitude) * sig.disturbance[0])
    return r, r_dot, d


def _measurement(noise: MeasurementNoise | None, k, x):
    """What the controller sees of ``x`` during step ``k``: ``x`` plus the step's noise draw."""
    if noise is None:
        return x
    key = jax.random.fold_in(noise.key, jnp.asarray(k).astype(jnp.uint32))
    z = jax.random.normal(key, x.shape, x.dtype)
    return x + noise.std * z


class _ScanResult(NamedTuple):
    """What :func:`_scan` returns."""

    acc: Any  # emit's accumulator after the last sample
    outs: Any  # emit's outputs stacked over the steps 0..N-1
    final: Any  # emit's output for the sample at t = N dt (None without samples)
    diverged: Array  # () bool
    diverged_at: Array  # () time of divergence, +inf if none
    end: Any  # the closed loop's state (x, controller state) at t = N dt


def _scan(
    controller,
    gains,
    scenario,
    opts: _Options,
    *,
    emit,
    emit_init,
    checkpoint: str = "none",
    noise=None,
    samples=True,
    limit=None,
) -> _ScanResult:
    """The shared scan: integrates, flags divergence and folds ``emit`` over the samples.

    ``emit(acc, k, t, x, sample) -> (acc, out)`` sees the sample at the start of each step and
    the final one, at t = N dt; ``out`` is stacked over the steps (the final one apart). With
    ``samples=False`` no sample is built (``emit`` gets ``None``, and is not called for a final
    one: the final output is ``None``), for a rollout that wants only its end state.
    ``checkpoint`` (see :data:`CHECKPOINTS`) is the reverse-mode policy: ``"steps"``
    rematerialises every step; ``"segments"`` (``True``) does too and nests the scan in
    segments of about sqrt(n) steps recomputed in reverse mode, so the gradient stores
    O(sqrt(n)) carries instead of O(n); ``"blocks"`` nests it in blocks of :data:`BLOCK_STEPS`
    steps, each recomputed whole in reverse mode with its steps' residuals.
    ``limit`` (n,) saturates the plant input (:func:`saturate`). A control period
    (``opts.period_steps``) runs the sampled-data loop instead (:func:`_scan_sampled`).
    """
    if opts.period_steps is not None:
        return _scan_sampled(
            controller, gains, scenario, opts, emit=emit, emit_init=emit_init,
            checkpoint=checkpoint, noise=noise, samples=samples, limit=limit,
        )  # fmt: skip
    n, dt, plant = opts.n, opts.dt, opts.plant
    tableau = integrate.TABLEAUS[opts.integrator]
    x0 = initial_state(scenario)
    dtype = x0.dtype
    ts, sig0 = _time_signals(scenario, dt, dtype)
    c0 = controller.init(
        gains, 0.0, _measurement(noise, 0, x0), reference_at(scenario.reference, 0.0)
    )
    y0 = (x0, c0)

    dynamics = _field(controller, gains, scenario.params, noise, plant, limit)

    def is_bad(y):
        finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(v)) for v in jax.tree.leaves(y)]))
        if plant.out_of_range is None:
            return ~finite
        return ~finite | plant.out_of_range(y[0])

    def step(y, sig, t, k):
        nodes = {0.0: sig}
        for node in tableau.nodes:
            if node not in nodes:
                nodes[node] = _advance(ts, sig, node)
        inputs = {node: _inputs(scenario, ts, s) for node, s in nodes.items()}
        return integrate.explicit_rk(
            tableau,
            lambda i, t_, y_: dynamics(t_, y_, inputs[tableau.nodes[i]], k, samples and i == 0),
            t, y, dt,
        ), nodes[1.0] if 1.0 in nodes else _advance(ts, sig, 1.0)  # fmt: skip

    # With one carry per step (or none), the sample at t = N dt is the scan's own last
    # iteration, N + 1: its step is integrated and dropped. One copy of the step to trace and
    # compile instead of the step and a separate final evaluation (the tuning step's cold
    # compile: 0.7 s less), for 1/N more work. Nested segments keep the separate evaluation,
    # as N + 1 steps have no segment length that divides them.
    fold = samples and checkpoint in ("none", "steps")

    def body(carry, k):
        y, sig, diverged, diverged_at, acc = carry
        t = k * jnp.asarray(dt, dtype)
        (y_new, sample), sig_next = step(y, sig, t, k)
        acc, out = emit(acc, k, t, y[0], sample)
        bad = is_bad(y_new)
        if fold:
            bad = bad & (k < n)
        diverged_at = jnp.where(bad & ~diverged, t + dt, diverged_at)
        diverged = diverged | bad
        keep = (diverged | (k >= n)) if fold else diverged
        y_next = jax.tree.map(lambda a, b: jnp.where(keep, a, b), y, y_new)
        return (y_next, sig_next, diverged, diverged_at, acc), out

    init = _initial_carry(y0, sig0, is_bad, gains, emit_init(dtype), dtype)
    steps = jnp.arange(n + 1 if fold else n, dtype=dtype)
    carry, outs = _scan_with_policy(body, init, steps, checkpoint, n)
    y_final, sig_final, diverged, diverged_at, acc = carry
    if not samples:
        return _ScanResult(acc, outs, None, diverged, diverged_at, y_final)
    if fold:
        out_final = jax.tree.map(lambda o: o[n], outs)
        outs = jax.tree.map(lambda o: o[:n], outs)
        return _ScanResult(acc, outs, out_final, diverged, diverged_at, y_final)
    t_final = jnp.asarray(n, dtype) * jnp.asarray(dt, dtype)  # as the scan's k * dt
    _, sample_final = dynamics(
        t_final, y_final, _inputs(scenario, ts, sig_final), jnp.asarray(n, dtype), True
    )
    acc, out_final = emit(acc, jnp.asarray(n, dtype), t_final, y_final[0], sample_final)
    return _ScanResult(acc, outs, out_final, diverged, diverged_at, y_final)


class _Hold(NamedTuple):
    """What the sampled-data controller's output stage holds between samples."""

    u: Array  # (n,) the command applied since the last sample (before saturation)
    pending: Array | tuple  # (n,) the command computed at the last sample, with a delay; else ()
    estimate: Any  # the estimates of the last sample


def _scan_sampled(
    controller,
    gains,
    scenario,
    opts: _Options,
    *,
    emit,
    emit_init,
    checkpoint,
    noise,
    samples,
    limit,
) -> _ScanResult:
    """:func:`_scan` for the sampled-data loop (the module docstring, "Sampled-data control").

    Step ``k`` of the plant (``t = k dt``) is a sample instant when ``k`` is a multiple of the
    period's ``m`` steps. There the controller's ``step`` is evaluated on the measurement of
    sample ``j = k / m`` (its own noise draw), its state advanced by forward Euler over the
    period ``T = m dt``, and its command latched: applied at once (``delay`` 0) or at the next
    sample (``delay`` 1; zero before the first). Between samples the command is held (ZOH) and
    the controller state does not change. The plant is integrated by the rollout's integrator at
    ``dt`` with the held, saturated input. The sample passed to ``emit`` records that input and
    ``u_dot = 0`` (the input is piecewise constant), and the estimates of the last sample.
    The scan runs ``n + 1`` steps, the last being the final sample (its step is dropped).
    """
    n, dt, plant, m = opts.n, opts.dt, opts.plant, opts.period_steps
    tableau = integrate.TABLEAUS[opts.integrator]
    x0 = initial_state(scenario)
    dtype = x0.dtype
    period = jnp.asarray(m * dt, dtype)
    ts, sig0 = _time_signals(scenario, dt, dtype)
    r0 = reference_at(scenario.reference, 0.0)
    c0 = controller.init(gains, 0.0, _measurement(noise, 0, x0), r0)
    out0 = controller.step(gains, c0, jnp.asarray(0.0, dtype), unstack(x0), r0)
    zeros_u = jnp.zeros_like(out0.u)
    hold0 = _Hold(
        zeros_u, zeros_u if opts.delay else (), jax.tree.map(jnp.zeros_like, out0.estimate)
    )
    y0 = (x0, c0, hold0)
    params = scenario.params

    def is_bad(y):
        finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(v)) for v in jax.tree.leaves(y)]))
        if plant.out_of_range is None:
            return ~finite
        return ~finite | plant.out_of_range(y[0])

    def controller_update(y, t, k, r):
        """The output stage and the controller state after step ``k``'s (possible) sample."""
        x, c, hold = y
        j = jnp.floor(k / m)
        is_sample = k - j * m == 0
        out = controller.step(gains, c, t, unstack(_measurement(noise, j, x)), r)
        c_euler = jax.tree.map(lambda a, b: a + period * b, c, out.state_dot)
        c_new = jax.tree.map(lambda a, b: jnp.where(is_sample, a, b), c_euler, c)
        if opts.delay:
            u = jnp.where(is_sample, hold.pending, hold.u)
            pending = jnp.where(is_sample, out.u, hold.pending)
        else:
            u = jnp.where(is_sample, out.u, hold.u)
            pending = ()
        est = jax.tree.map(lambda a, b: jnp.where(is_sample, a, b), out.estimate, hold.estimate)
        return c_new, _Hold(u, pending, est)

    def body(carry, k):
        y, sig, diverged, diverged_at, acc = carry
        t = k * jnp.asarray(dt, dtype)
        nodes = {0.0: sig}
        for node in tableau.nodes:
            if node not in nodes:
                nodes[node] = _advance(ts, sig, node)
        inputs = {node: _inputs(scenario, ts, s_) for node, s_ in nodes.items()}
        r = inputs[0.0][0]
        c_new, hold = controller_update(y, t, k, r)
        u = hold.u if limit is None else saturate(hold.u, limit)

        def f(i, t_, x_):
            d = inputs[tableau.nodes[i]][2]
            return plant.dynamics(params, unstack(x_), u, d), None

        x_new, _ = integrate.explicit_rk(tableau, f, t, y[0], dt)
        sig_next = nodes[1.0] if 1.0 in nodes else _advance(ts, sig, 1.0)
        if samples:
            sample = _Sample(u, jnp.zeros_like(u), hold.estimate, r)
            acc, out = emit(acc, k, t, y[0], sample)
        else:
            out = ()
        y_new = (x_new, c_new, hold)
        bad = is_bad(y_new) & (k < n)
        diverged_at = jnp.where(bad & ~diverged, t + dt, diverged_at)
        diverged = diverged | bad
        keep = diverged | (k >= n)
        y_next = jax.tree.map(lambda a, b: jnp.where(keep, a, b), y, y_new)
        return (y_next, sig_next, diverged, diverged_at, acc), out

    init = _initial_carry(y0, sig0, is_bad, gains, emit_init(dtype), dtype)
    steps = jnp.arange(n + 1 if samples else n, dtype=dtype)
    carry, outs = _scan_with_policy(body, init, steps, checkpoint, n)
    y_final, _, diverged, diverged_at, acc = carry
    end = y_final[:2]
    if not samples:
        return _ScanResult(acc, outs, None, diverged, diverged_at, end)
    out_final = jax.tree.map(lambda o: o[n], outs)
    outs = jax.tree.map(lambda o: o[:n], outs)
    return _ScanResult(acc, outs, out_final, diverged, diverged_at, end)


def _initial_carry(y0, sig0, is_bad, gains, acc0, dtype):
    """The scan's first carry ``(y, signals, diverged, diverged_at, acc)``; an initial state
    outside the valid region has diverged at t = 0 (it is frozen there)."""
    bad0 = is_bad(y0)
    at0 = jnp.where(bad0, jnp.asarray(0.0, dtype), jnp.asarray(jnp.inf, dtype))
    return (_tie(y0, gains), sig0, bad0, at0, _tie(acc0, gains))


def _scan_with_policy(body, init, steps, checkpoint: str, n: int):
    """``lax.scan(body, init, steps)`` under the reverse-mode policy ``checkpoint``
    (:data:`POLICIES`)."""
    if checkpoint == "steps":
        return jax.lax.scan(jax.checkpoint(body), init, steps)
    if checkpoint == "blocks":
        return _nested_scan(body, init, steps, _divisor_near(n, BLOCK_STEPS))
    if checkpoint == "segments":
        return _nested_scan(jax.checkpoint(body), init, steps, _segment_length(n))
    return jax.lax.scan(body, init, steps)


@jax.custom_jvp
def _tie(x, z):
    """``x`` itself; differentiated, its floating tangents depend on ``z``'s (times zero).

    ``lax.scan``'s linearisation finds which carries have a nonzero tangent by a fixed point,
    linearising the whole step once per round (0.7 s for the tuning step's scan). The state and
    the running metrics start with none, as the initial state does not depend on the gains, and
    have one after the first step. Tied to the gains they start with one, the first round is
    the fixed point, and the scan's program is the same. Under a ``vmap`` of the differentiated
    rollout the tangents are batched wherever the gains are, so batching's fixed point, of the
    same kind, takes one round too (a rollout that is not differentiated is not affected).
    The transpose adds ``0 * cotangent`` to the gains' cotangent: nothing, for a finite one.
    """
    return x


@_tie.defjvp
def _tie_jvp(primals, tangents):
    x, _ = primals
    dx, dz = tangents
    inexact = [t for t in jax.tree.leaves(dz) if jnp.issubdtype(t.dtype, jnp.inexact)]
    # An added constant zero would be found to be zero again, so the zero is 0 * dz.
    zero = 0.0 * sum(jnp.sum(t) for t in inexact) if inexact else 0.0

    def tie(t):
        return t + jnp.asarray(zero).astype(t.dtype) if jnp.issubdtype(t.dtype, jnp.inexact) else t

    return x, jax.tree.map(tie, dx)


#: Reverse-mode policies of :func:`rollout_summary` by name: ``"none"`` stores every step's
#: residuals, ``"steps"`` one carry per step, ``"blocks"`` one per block of
#: :data:`BLOCK_STEPS` steps, ``"segments"`` one per segment of about sqrt(n) steps.
POLICIES = ("none", "steps", "blocks", "segments")

#: Every value ``checkpoint=`` takes: the names, and ``False`` / ``True`` for ``"none"`` /
#: ``"segments"``.
CHECKPOINTS = (False, True, *POLICIES)


def _policy(checkpoint) -> str:
    """The policy's name for any value of :data:`CHECKPOINTS`."""
    if checkpoint is False:
        return "none"
    if checkpoint is True:
        return "segments"
    if isinstance(checkpoint, str) and checkpoint in POLICIES:
        return checkpoint
    raise ValueError(f"checkpoint must be one of {CHECKPOINTS}, got {checkpoint!r}")


#: Steps per block of the ``"blocks"`` policy (a divisor of the step count where one is near).
BLOCK_STEPS = 10


def _divisor_near(n: int, target: float) -> int:
    """A divisor of ``n`` in ``[target / 2, 2 target]``, the nearest to ``target``, or
    ``int(target)`` (at most ``n``) if there is none.

    A divisor leaves no remainder segment, which would be a second copy of the step for XLA
    to compile, forward and backward: 5000 steps are 50 segments of 100, or 500 blocks of 10.
    """
    base = max(1, min(int(target), n))
    divisors = [d for d in range(max(1, base // 2), 2 * base + 1) if n % d == 0]
    return min(divisors, key=lambda d: abs(d - target)) if divisors else base


def _segment_length(n: int) -> int:
    """About sqrt(n) steps (:func:`_divisor_near`)."""
    return _divisor_near(n, math.sqrt(n))


def _nested_scan(body, init, xs, seg):
    """``lax.scan(body, init, xs)`` in checkpointed segments of ``seg`` steps (same result).

    In reverse mode the outer scan stores one carry per segment, and each segment is run again
    for its VJP. With the body checkpointed too (``"segments"``, ``seg`` about sqrt(n)) that
    run stores one carry per step and each step is run a third time for its own VJP: one more
    forward pass than storing every step's residuals, and cheaper on the CPU, where writing and
    reading those residuals costs more than recomputing them (the gradient of a 20 s rollout at
    batch 1024 peaks near 0.2 GiB of XLA buffers). With a plain body (``"blocks"``, ``seg`` =
    :data:`BLOCK_STEPS`) the run keeps its steps' residuals, a few blocks' worth of memory.
    """
    n = xs.shape[0]
    whole, rest = divmod(n, seg)

    @jax.checkpoint
    def segment(carry, xs_seg):
        return jax.lax.scan(body, carry, xs_seg)

    carry, outs = jax.lax.scan(segment, init, xs[: whole * seg].reshape(whole, seg))
    outs = jax.tree.map(lambda o: o.reshape(whole * seg, *o.shape[2:]), outs)
    if rest:
        carry, outs_rest = segment(carry, xs[whole * seg :])
        outs = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), outs, outs_rest)
    return carry, outs


def rollout(
    controller: Controller,
    gains: Any,
    scenario: Scenario,
    *,
    horizon: float = 5.0,
    dt: float = 1e-3,
    integrator: str = "rk4",
    plant: Plant = ARM,
    noise: MeasurementNoise | None = None,
    control_period: float | None = None,
    control_delay: int = 0,
    input_limit=None,
) -> Trajectory:
    """Simulates one closed-loop scenario and returns its sampled trajectory.

    Args:
      controller: an ``(init, step)`` pair from :mod:`dobjax.controllers`.
      gains: that controller's gains pytree.
      scenario: the plant, reference and disturbance (one scenario, no batch axis).
      horizon: simulated time [s]; static.
      dt: integration step [s]; static.
      integrator: ``"rk4"`` (default), ``"heun"`` or ``"euler"``; static.
      plant: the :class:`~dobjax.plants.Plant` (its dynamics and valid region); static. The
        telescopic arm by default; ``scenario.params`` are its parameters.
      noise: optional measurement noise: the controller sees ``x + std * N(0, 1)``, one draw per
        step held over the step (a sampled sensor), or per sample with a ``control_period``;
        the plant and the metrics use the true ``x``. ``None`` (default): noise-free.
      control_period: the sampled-data controller's period [s], a whole number of steps
        ``dt``; static. ``None`` (default): the continuous-time loop. See the module docstring.
      control_delay: 0 (default) or 1: the command computed at a sample is applied at once or
        one period later (a computation delay); static.
      input_limit: optional (n,) positive bound per input: the plant gets
        :func:`saturate` ``(u, input_limit)``, and ``u`` records that input.

    Returns:
      The :class:`Trajectory` with its divergence flag.
    """
    opts = _options(horizon, dt, integrator, plant, scenario, control_period, control_delay)
    n = opts.n

    def emit(acc, k, t, x, sample):
        return acc, (x, sample)

    res = _scan(
        controller, gains, scenario, opts, emit=emit, emit_init=lambda dtype: (), noise=noise,
        limit=input_limit,
    )  # fmt: skip
    xs, samples = res.outs
    x_final, sample_final = res.final
    diverged, diverged_at = res.diverged, res.diverged_at

    def append(seq, last):
        return jax.tree.map(lambda s, v: jnp.concatenate([s, v[None]], axis=0), seq, last)

    x = append(xs, x_final)
    sample = append(samples, sample_final)
    t = jnp.arange(n + 1, dtype=x.dtype) * jnp.asarray(dt, x.dtype)
    return Trajectory(
        t, x, sample.reference, sample.u, sample.u_dot, sample.estimate, diverged, diverged_at
    )


class FinalState(NamedTuple):
    """Where a rollout ends: the closed loop's state at ``t = N dt`` and its divergence flag."""

    x: Array  # (2n,) plant state (frozen at the divergence if it diverged)
    controller_state: Any  # the controller's state (observer states, estimates)
    diverged: Array  # () bool
    diverged_at: Array  # () time of divergence, +inf if it never diverged


def rollout_final(
    controller: Controller,
    gains: Any,
    scenario: Scenario,
    *,
    horizon: float = 5.0,
    dt: float = 1e-3,
    integrator: str = "rk4",
    plant: Plant = ARM,
    noise: MeasurementNoise | None = None,
    control_period: float | None = None,
    control_delay: int = 0,
    input_limit=None,
) -> FinalState:
    """Integrates one closed-loop scenario to the horizon and keeps only its end state.

    Arguments as for :func:`rollout`. The cheapest rollout: no sample is recorded or
    accumulated (no control derivative, no metric), so it is the same work as a plain ODE
    solve of the closed loop, plus the divergence flags. For terminal costs and sets of end
    states; ``dobjax bench`` times it against the baselines that integrate the same loop.
    """
    opts = _options(horizon, dt, integrator, plant, scenario, control_period, control_delay)
    res = _scan(
        controller, gains, scenario, opts, emit=lambda acc, k, t, x, sample: (acc, ()),
        emit_init=lambda dtype: (), noise=noise, samples=False, limit=input_limit,
    )  # fmt: skip
    x, c = res.end
    return FinalState(x, c, res.diverged, res.diverged_at)


class Summary(NamedTuple):
    """Running integrals of one rollout over the Hermite-cubic interpolant (``dobjax.hermite``).

    ``dobjax.metrics.summarize`` computes the same from a :class:`Trajectory`.
    """

    horizon: Array  # () T
    settle_span: Array  # () length of the interval t >= settle_time
    sq_error: Array  # (n,) integral of e^2 over [0, T]
    sq_error_after: Array  # (n,) integral of e^2 over t >= settle_time
    error_after: Array  # (n,) integral of e over t >= settle_time
    max_abs_error: Array  # (n,)
    sq_control: Array  # (n,) integral of u^2
    control_variation: Array  # (n,) integral of |u'|
    sq_control_rate: Array  # (n,) integral of u'^2
    diverged: Array  # () bool
    diverged_at: Array  # () time of divergence, +inf if none


def step_summary(h, e0, de0, e1, de1, u0, du0, u1, du1, after):
    """One step's contributions to a :class:`Summary` (``after``: 1 if the step counts as
    t >= settle_time, else 0). Broadcasts over leading axes (axis 0 = steps for a trajectory)."""
    ce = hermite.cubic(h, e0, de0, e1, de1)
    cu = hermite.cubic(h, u0, du0, u1, du1)
    sq_e = hermite.integral_of_power(h, ce, 2)
    return dict(
        sq_error=sq_e,
        sq_error_after=after * sq_e,
        error_after=after * hermite.integral_of_power(h, ce, 1),
        max_abs_error=hermite.max_abs(ce),
        sq_control=hermite.integral_of_power(h, cu, 2),
        control_variation=hermite.total_variation(cu),
        sq_control_rate=0.5 * h * (du0**2 + du1**2),
        settle_span=after * h,
    )


def _errors(x, r: ReferenceSample):
    q, dq = split_axes(x)
    return q - r.q, dq - r.dq


class InputSummary(NamedTuple):
    """What a rollout's plant input did (``rollout_summary(..., inputs=True)``); kept apart from
    :class:`Summary`, whose fields the recorded regression data fix."""

    max_abs_control: Array  # (n,) largest |u| of the plant input
    saturated_time: Array  # (n,) time the input spent at its limit (0 without a limit)


def rollout_summary(
    controller: Controller,
    gains: Any,
    scenario: Scenario,
    *,
    horizon: float = 5.0,
    dt: float = 1e-3,
    settle_time: float = 1.0,
    integrator: str = "rk4",
    plant: Plant = ARM,
    checkpoint: bool | str = False,
    noise: MeasurementNoise | None = None,
    control_period: float | None = None,
    control_delay: int = 0,
    input_limit=None,
    inputs: bool = False,
) -> Summary | tuple[Summary, InputSummary]:
    """Simulates one closed-loop scenario keeping only its :class:`Summary`.

    Arguments as for :func:`rollout`; ``settle_time`` starts the "after transients" interval.
    ``checkpoint`` is the reverse-mode policy (same values; :data:`CHECKPOINTS`): ``False``
    stores every step's residuals; ``"steps"`` stores one carry per step and recomputes each
    step; ``True`` (or ``"segments"``) also recomputes segments of about sqrt(n) steps, so the
    gradient's memory grows as sqrt(n) instead of n, for one more forward pass; ``"blocks"``
    stores one carry per block of :data:`BLOCK_STEPS` steps and recomputes each block keeping
    its steps' residuals: a tenth of the carries of ``"steps"``, and on this CPU a faster
    gradient from a few hundred scenarios up (``tuning.objective.checkpoint_policy``).
    ``sq_control_rate`` uses the trapezoidal rule (it needs ``u''``, which is not recorded).

    With a ``control_period`` the input is piecewise constant (ZOH) and its integrals are exact:
    ``sq_control`` sums ``dt u^2`` of each held value, ``control_variation`` sums the jumps at
    the sample instants inside ``(0, T)``, and ``sq_control_rate`` is the discrete rate's
    ``sum (delta u / T_s)^2 T_s`` over those jumps (``T_s`` the period; the derivative of a
    held input is zero between samples and a Dirac at them). The error integrals keep the
    Hermite cubics of ``e`` (the plant state stays smooth).

    With ``inputs=True`` it returns ``(Summary, InputSummary)``: the largest ``|u|`` (the
    Hermite cubic's maximum, at most ``input_limit``, in the continuous loop; the largest held
    value with a period) and the time at the limit (trapezoidal rule on the indicator
    ``|u| >= limit`` of the samples in the continuous loop; exact with a period).
    """
    policy = _policy(checkpoint)
    opts = _options(horizon, dt, integrator, plant, scenario, control_period, control_delay)
    n = opts.n
    h = dt
    held = opts.period_steps is not None
    limit = None if input_limit is None else jnp.asarray(input_limit)

    def at_limit(u):
        if limit is None:
            return jnp.zeros_like(u)
        return (jnp.abs(u) >= limit.astype(u.dtype)).astype(u.dtype)

    def emit(acc, k, t, x, sample):
        prev, sums = acc
        e, de = _errors(x, sample.reference)
        cur = (e, de, sample.u, sample.u_dot)
        after = (t - h >= settle_time - 1e-9 * horizon).astype(t.dtype)
        terms = step_summary(h, *prev[:2], *cur[:2], *prev[2:], *cur[2:], after)
        if held:
            u0, u1 = prev[2], cur[2]
            inside = (k < n).astype(t.dtype)  # a jump at t = T is outside the horizon
            jump = u1 - u0
            period = opts.period_steps * h
            terms["sq_control"] = h * u0 * u0
            terms["control_variation"] = inside * jnp.abs(jump)
            terms["sq_control_rate"] = inside * jump * jump / period
        if inputs:
            if held:
                terms["max_abs_control"] = jnp.abs(prev[2])
                terms["saturated_time"] = h * at_limit(prev[2])
            else:
                cu = hermite.cubic(h, prev[2], prev[3], cur[2], cur[3])
                peak = hermite.max_abs(cu)
                terms["max_abs_control"] = peak if limit is None else jnp.minimum(peak, limit)
                terms["saturated_time"] = 0.5 * h * (at_limit(prev[2]) + at_limit(cur[2]))
        use = (k > 0).astype(t.dtype)
        new = {
            key: (
                jnp.maximum(sums[key], use * v)
                if key in ("max_abs_error", "max_abs_control")
                else sums[key] + use * v
            )
            for key, v in terms.items()
            if key in sums
        }
        return (cur, new), ()

    def emit_init(dtype):
        z2 = jnp.zeros(plant.dof, dtype)
        sums = dict(
            sq_error=z2,
            sq_error_after=z2,
            error_after=z2,
            max_abs_error=z2,
            sq_control=z2,
            control_variation=z2,
            sq_control_rate=z2,
        )
        if inputs:
            sums.update(max_abs_control=z2, saturated_time=z2)
        return (z2, z2, z2, z2), sums

    res = _scan(
        controller, gains, scenario, opts, emit=emit, emit_init=emit_init, checkpoint=policy,
        noise=noise, limit=limit,
    )  # fmt: skip
    _, sums = res.acc
    diverged, diverged_at = res.diverged, res.diverged_at
    dtype = diverged_at.dtype
    extra = {k: sums.pop(k) for k in ("max_abs_control", "saturated_time") if k in sums}
    summary = Summary(
        horizon=jnp.asarray(n * dt, dtype),
        settle_span=_settle_span(n, dt, settle_time, horizon, dtype),
        diverged=diverged,
        diverged_at=diverged_at,
        **sums,
    )
    return (summary, InputSummary(**extra)) if inputs else summary


def _settle_span(n, dt, settle_time, horizon, dtype):
    """``settle_span`` of :func:`rollout_summary`, known before the rollout: the sum, in order
    and in ``dtype``, of ``h`` over the steps ``k = 1..n`` whose start ``t_k - h`` is after
    ``settle_time``, with ``t_k`` as the scan computes it (not a carry of the scan, so the
    scan's fixed points need not find out that it depends on nothing)."""
    dtype = np.dtype(dtype)
    h = np.asarray(dt, dtype)
    t = np.arange(1, n + 1, dtype=dtype) * h
    after = (t - h >= np.asarray(settle_time - 1e-9 * horizon, dtype)).astype(dtype)
    return jnp.asarray(np.cumsum(after * h, dtype=dtype)[-1] if n else 0.0, dtype)
