"""Closed-loop simulation: plant (Section 4.1) and controller integrated by one ``lax.scan``.

:func:`simulate` is the one entry point, in the manner of diffrax's ``diffeqsolve``::

    simulate(loop, gains, scenario, *, horizon, dt, integrator="rk4",
             record=SaveTrajectory(), adjoint=Checkpoint("none"))

- ``loop`` (:class:`dobjax.loop.ClosedLoop`): the controller, the plant (the telescopic arm by
  default: docs/plants.md) and the parts between them (a noisy sensor, a sampled-data controller
  with its period and delay, the actuator's limit; docs/deployment.md);
- ``record``: what to keep, a fold over the samples (:mod:`dobjax.record`): the trajectory, a
  running summary, the input's peak and time at its limit, the end state, or a dict of these;
- ``adjoint``: how to differentiate, the reverse-mode checkpoint policy (:class:`Checkpoint`).

The continuous-time loop is one ODE in ``y = (x, controller_state)``, advanced by a fixed-step
explicit Runge-Kutta method (RK4 by default). Written for one scenario; batch it with
``jax.vmap`` over the scenario (and, if wanted, the gains). :func:`rollout`,
:func:`rollout_summary` and :func:`rollout_final` are the keyword forms of :func:`simulate` with
:class:`~dobjax.record.SaveTrajectory`, :class:`~dobjax.record.SaveSummary` and
:class:`~dobjax.record.SaveFinal`.

A rollout whose state stops being finite or leaves the plant's valid region has diverged
(docs/conventions.md#divergence): from that step on the state is frozen at its last valid value
and ``diverged`` is set, so a batch never fills with NaN and every consumer can tell. The arm's
region ends where its length falls to ``min_length`` (1 mm) or exceeds ``max_length`` (100 m
for a 1 m arm: an unstable loop growing exponentially); :func:`dobjax.plants.arm.plant` builds
the arm with other bounds.

Sampled-data control (:class:`~dobjax.loop.SampledData`, period ``T``, a whole number ``m`` of
steps ``dt``). The controller runs at the sample instants ``t_j = j T`` only, as an embedded one
does: at ``t_j`` its ``step`` is evaluated on that sample's measurement ``y_j`` (one noise draw
per sample), and

    c_{j+1} = c_j + Gamma f_c(c_j, y_j, r(t_j))  (Gamma = T I: forward Euler, the default)
    u(t) = u_j  for t in [t_j, t_{j+1})           (zero-order hold; with delay = 1,
                                                   u_{j-1}, and 0 before the first sample)

where ``f_c`` is the controller's continuous-time state equation (the observer, Eq. 2, and the
estimation law, Eq. 3, of the DOB; Eqs. 8-10 of the adaptive controller). Forward Euler is what
the ZOH's order allows: the hold alone makes the sampled loop differ from the continuous one by
O(T), so a higher-order update of ``c`` with the measurement frozen would not raise that order
(tests/test_deploy.py measures first order: period = dt against the continuous loop, 0.3 s,
max state difference halving with dt). The plant is integrated by the rollout's integrator at
``dt`` with the held input. A controller pole ``-p`` becomes ``1 - p T`` per sample, stable for
``p T < 2``; the tuner keeps ``p T <= 0.5`` (``tuning.parameterisation.MAX_POLE_PERIOD``).
``SampledData(..., discretisation="exact")`` takes ``Gamma = int_0^T exp(A s) ds`` with
``A = df_c/dc`` at the first sample, the zero-order-hold exact update of the part of ``f_c``
linear in ``c`` (the pole becomes ``exp(-p T)``, stable for any ``p T``), and ``"tustin"`` the
bilinear ``Gamma = (I - A T/2)^-1 T`` (:func:`state_update_gain`, :func:`sample_update`;
docs/deployment.md#discretisation).

Actuator saturation (:class:`~dobjax.loop.ActuatorLimit`, (n,) > 0): the plant receives
``clip(u, -limit, limit)`` (:func:`~dobjax.loop.saturate`), in either loop; ``u`` in the records
is that input. The controller is not told unless its factory was given the limit (the DOB's
anti-windup, docs/deployment.md#anti-windup).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax import Array
from jax.flatten_util import ravel_pytree

from dobjax import integrate
from dobjax.controllers.base import Controller
from dobjax.fastmath import sum_last, unstack
from dobjax.loop import (
    ActuatorLimit,
    ClosedLoop,
    NoisySensor,
    SampledData,
    check_loop,
    measurement,
    parts,
    saturate,
    update_gain,
)
from dobjax.plants.arm import ARM
from dobjax.plants.base import Plant
from dobjax.record import (
    End,
    FinalState,
    InputSummary,
    Run,
    Sample,
    SaveFinal,
    SaveInputs,
    SaveSummary,
    SaveTrajectory,
    Summary,
    Trajectory,
    as_record,
    step_summary,
)
from dobjax.scenario import (
    DisturbanceSum,
    MeasurementNoise,
    Reference,
    ReferenceSample,
    Scenario,
    disturbance_at,
    initial_state,
    reference_at,
    reference_axes,
    terms_at,
)

__all__ = [
    "BLOCK_STEPS",
    "CHECKPOINTS",
    "POLICIES",
    "ActuatorLimit",
    "Checkpoint",
    "ClosedLoop",
    "FinalState",
    "InputSummary",
    "NoisySensor",
    "SampledData",
    "SaveFinal",
    "SaveInputs",
    "SaveSummary",
    "SaveTrajectory",
    "Summary",
    "Trajectory",
    "closed_loop",
    "num_steps",
    "period_steps",
    "rollout",
    "rollout_final",
    "rollout_summary",
    "saturate",
    "simulate",
    "step_summary",
]


def num_steps(horizon: float, dt: float) -> int:
    """The number of steps ``N``; the horizon must be a whole number of steps."""
    if not (horizon > 0 and dt > 0):
        raise ValueError(f"horizon and dt must be positive, got horizon={horizon}, dt={dt}")
    n = round(horizon / dt)
    if abs(n * dt - horizon) > 1e-9 * horizon:
        raise ValueError(f"horizon {horizon} is not a whole number of steps dt={dt}")
    return n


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


class Checkpoint(NamedTuple):
    """How reverse mode differentiates the scan: the policy of :data:`POLICIES`.

    ``"none"`` stores every step's residuals; ``"steps"`` stores one carry per step and
    recomputes each step; ``"segments"`` also nests the scan in segments of about sqrt(n) steps
    recomputed in reverse mode, so the gradient's memory grows as sqrt(n) instead of n, for one
    more forward pass; ``"blocks"`` stores one carry per block of :data:`BLOCK_STEPS` steps and
    recomputes each block keeping its steps' residuals: a tenth of the carries of ``"steps"``,
    and on this CPU a faster gradient from a few hundred scenarios up
    (``tuning.checkpointing.checkpoint_policy``).
    """

    policy: str = "none"

    @classmethod
    def of(cls, value) -> Checkpoint:
        """A :class:`Checkpoint` from itself or any value of :data:`CHECKPOINTS`."""
        if isinstance(value, Checkpoint):
            return cls(_policy(value.policy))
        return cls(_policy(value))


def simulate(
    loop: ClosedLoop,
    gains: Any,
    scenario: Scenario,
    *,
    horizon: float = 5.0,
    dt: float = 1e-3,
    integrator: str = "rk4",
    record=None,
    adjoint: Checkpoint | None = None,
):
    """Simulates one closed-loop scenario and returns what ``record`` keeps.

    Args:
      loop: the :class:`~dobjax.loop.ClosedLoop` (controller, plant, parts); static but for the
        parts' arrays (the sensor's noise, the actuator's limit).
      gains: the controller's gains pytree.
      scenario: the plant's parameters, reference and disturbance (one scenario, no batch axis).
      horizon: simulated time [s], a whole number of steps; static.
      dt: integration step [s]; static.
      integrator: ``"rk4"`` (default), ``"heun"`` or ``"euler"``; static.
      record: a record of :mod:`dobjax.record` or a dict of them; the
        :class:`~dobjax.record.SaveTrajectory` by default.
      adjoint: the reverse-mode :class:`Checkpoint` policy (``"none"`` by default).

    Returns:
      The record's result (a dict of results for a dict of records), each with the divergence
      flags.
    """
    record = as_record(SaveTrajectory() if record is None else record)
    policy = Checkpoint.of(Checkpoint() if adjoint is None else adjoint).policy
    check_loop(loop)
    plant = loop.plant
    n = num_steps(horizon, dt)
    sampled = loop.part(SampledData)
    m = None if sampled is None else period_steps(sampled.period, dt)
    if integrator not in integrate.INTEGRATORS:
        raise ValueError(
            f"integrator must be one of {sorted(integrate.INTEGRATORS)}, got {integrator!r}"
        )
    _check_scenario(plant, scenario)
    tableau = integrate.TABLEAUS[integrator]
    sensor, actuator = loop.part(NoisySensor), loop.part(ActuatorLimit)
    limit = None if actuator is None else jnp.asarray(actuator.limit)
    if m is None:
        kernel = _continuous(loop.controller, gains, scenario, plant, tableau, dt, sensor, limit)
    else:
        kernel = _sampled(
            loop.controller, gains, scenario, plant, tableau, dt, m, sampled, sensor, limit
        )
    dtype = kernel.y0[0].dtype
    run = Run(n, dt, horizon, plant.dof, m, limit, dtype)
    return _scan(kernel, gains, scenario, plant, tableau, run, record, policy)


class _Kernel(NamedTuple):
    """How one kind of loop advances by a step; :func:`_scan` runs every kind.

    ``step(y, t, k, inputs, with_sample) -> (y_next, sample or None)`` with ``inputs`` the
    reference sample, its time derivative and the disturbance at each node of the tableau;
    ``sample(y, t, k, inputs)`` the sample at ``y`` alone, or None where every sample is a
    step's (the scan then runs ``N + 1`` steps, the last one's state dropped); ``end(y)`` the
    closed loop's ``(x, controller_state)``.
    """

    y0: Any
    step: Callable
    sample: Callable | None
    end: Callable


def _continuous(controller, gains, scenario, plant, tableau, dt, sensor, limit) -> _Kernel:
    """The continuous-time loop: ``(x, c)`` integrated together as one ODE."""
    noise = None if sensor is None else sensor.noise
    x0 = initial_state(scenario)
    c0 = controller.init(
        gains, 0.0, measurement(noise, 0, x0), reference_at(scenario.reference, 0.0)
    )
    dynamics = _field(controller, gains, scenario.params, noise, plant, limit)

    def step(y, t, k, inputs, with_sample):
        if plant.rolled_stages and len(tableau.nodes) > 1:
            later = jax.tree.map(lambda *a: jnp.stack(a), *(inputs[c] for c in tableau.nodes[1:]))
            return integrate.explicit_rk_rolled(
                tableau, lambda t_, y_: dynamics(t_, y_, inputs[tableau.nodes[0]], k, with_sample),
                lambda t_, y_, x: dynamics(t_, y_, x, k, False)[0], t, y, dt, later,
            )  # fmt: skip
        return integrate.explicit_rk(
            tableau,
            lambda i, t_, y_: dynamics(t_, y_, inputs[tableau.nodes[i]], k, with_sample and i == 0),
            t, y, dt,
        )  # fmt: skip

    def sample(y, t, k, inputs):
        return dynamics(t, y, inputs, k, True)[1]

    return _Kernel((x0, c0), step, sample, lambda y: y)


class Hold(NamedTuple):
    """What the sampled-data controller's output stage holds between samples."""

    u: Array  # (n,) the command applied since the last sample (before saturation)
    pending: Array | tuple  # (n,) the command computed at the last sample, with a delay; else ()
    estimate: Any  # the estimates of the last sample


def state_update_gain(
    controller: Controller, gains: Any, discretisation: str, period, c0, x0, r0
) -> Array | None:
    """``Gamma`` of the sampled-data controller's update ``c_{j+1} = c_j + Gamma f(c_j, y_j)``
    (:func:`dobjax.loop.update_gain`), or None for forward Euler (``c + T f``, leaf by leaf)
    and for a controller without a state.

    ``A = df/dc`` is taken once, at the first sample (``c0``, the measurement ``x0`` and the
    reference ``r0`` at t = 0), so ``Gamma`` is one matrix per rollout, differentiable in the
    gains. Where ``f`` is affine in ``c`` with a Jacobian of the gains alone (the DOB with the
    steady ``K_o``, unsaturated at t = 0: docs/deployment.md#discretisation) that is the
    update exact under the zero-order hold; elsewhere (the adaptive law, whose Jacobian moves
    with its estimates) it is the first sample's linearisation, a first-order update still.
    """
    if discretisation == "euler" or not jax.tree.leaves(c0):
        return None
    flat0, unravel = ravel_pytree(c0)
    t0 = jnp.asarray(0.0, flat0.dtype)

    def f(flat):
        return ravel_pytree(controller.step(gains, unravel(flat), t0, x0, r0).state_dot)[0]

    return update_gain(discretisation, period, jax.jacfwd(f)(flat0))


def sample_update(controller: Controller, gains: Any, period, delay: int, gamma: Array | None):
    """The sampled-data controller at one sample instant:
    ``update(c, hold, t, x, r) -> (c_next, hold_next)``, ``x`` the measurement.

    The controller's ``step`` is evaluated once; its state advances over the period by forward
    Euler (``gamma`` None: ``c + T f``) or by ``c + Gamma f`` (:func:`state_update_gain`), and
    its command is latched: applied from now on (``delay`` 0) or from the next sample
    (``delay`` 1, ``hold.pending``). ``hold_next.u`` is the command to hold until the next
    sample, before any saturation. It is what :func:`dobjax.simulate` runs at each sample of a
    :class:`~dobjax.loop.SampledData` loop, and what ``dobjax export`` translates to C.
    """

    def advance(c, c_dot):
        if gamma is None:
            return jax.tree.map(lambda a, b: a + period * b, c, c_dot)
        flat, unravel = ravel_pytree(c)
        return unravel(flat + gamma @ ravel_pytree(c_dot)[0])

    def update(c, hold, t, x, r):
        out = controller.step(gains, c, t, x, r)
        c_next = advance(c, out.state_dot)
        if delay:
            return c_next, Hold(hold.pending, out.u, out.estimate)
        return c_next, Hold(out.u, (), out.estimate)

    return update


def initial_hold(u, estimate, delay: int) -> Hold:
    """The output stage before the first sample: zeros (``u`` and ``estimate`` give the
    shapes)."""
    zeros_u = jnp.zeros_like(u)
    return Hold(zeros_u, zeros_u if delay else (), jax.tree.map(jnp.zeros_like, estimate))


def _sampled(controller, gains, scenario, plant, tableau, dt, m, sampled, sensor, limit) -> _Kernel:
    """The sampled-data loop (the module docstring, "Sampled-data control").

    Step ``k`` of the plant (``t = k dt``) is a sample instant when ``k`` is a multiple of the
    period's ``m`` steps. There the controller's ``step`` is evaluated on the measurement of
    sample ``j = k / m`` (its own noise draw), its state advanced over the period ``T = m dt``
    (:func:`sample_update`: forward Euler, or the ``exact`` or ``tustin`` update of
    ``sampled.discretisation``), and its command latched: applied at once (``delay`` 0) or at
    the next sample (``delay`` 1; zero before the first). Between samples the command is held
    (ZOH) and the controller state does not change. The plant is integrated at ``dt`` with the
    held, saturated input. The sample records that input and ``u_dot = 0`` (the input is
    piecewise constant), and the estimates of the last sample.
    """
    noise = None if sensor is None else sensor.noise
    delay = sampled.delay
    x0 = initial_state(scenario)
    dtype = x0.dtype
    period = jnp.asarray(m * dt, dtype)
    r0 = reference_at(scenario.reference, 0.0)
    x0m = measurement(noise, 0, x0)
    c0 = controller.init(gains, 0.0, x0m, r0)
    out0 = controller.step(gains, c0, jnp.asarray(0.0, dtype), unstack(x0), r0)
    hold0 = initial_hold(out0.u, out0.estimate, delay)
    gamma = state_update_gain(
        controller, gains, sampled.discretisation, period, c0, unstack(x0m), r0
    )
    update = sample_update(controller, gains, period, delay, gamma)
    params = scenario.params

    def controller_update(y, t, k, r):
        """The output stage and the controller state after step ``k``'s (possible) sample."""
        x, c, hold = y
        j = jnp.floor(k / m)
        is_sample = k - j * m == 0
        c_next, hold_next = update(c, hold, t, unstack(measurement(noise, j, x)), r)
        keep = lambda a, b: jnp.where(is_sample, a, b)  # noqa: E731
        return jax.tree.map(keep, c_next, c), jax.tree.map(keep, hold_next, hold)

    def step(y, t, k, inputs, with_sample):
        r = inputs[0.0][0]
        c_new, hold = controller_update(y, t, k, r)
        u = hold.u if limit is None else saturate(hold.u, limit)

        def f(i, t_, x_):
            d = inputs[tableau.nodes[i]][2]
            return plant.dynamics(params, unstack(x_), u, d), None

        if plant.rolled_stages and len(tableau.nodes) > 1:
            later = jnp.stack([inputs[c][2] for c in tableau.nodes[1:]])
            x_new, _ = integrate.explicit_rk_rolled(
                tableau, lambda t_, x_: f(0, t_, x_),
                lambda t_, x_, d: plant.dynamics(params, unstack(x_), u, d), t, y[0], dt, later,
            )  # fmt: skip
        else:
            x_new, _ = integrate.explicit_rk(tableau, f, t, y[0], dt)
        sample = Sample(u, jnp.zeros_like(u), hold.estimate, r) if with_sample else None
        return (x_new, c_new, hold), sample

    return _Kernel((x0, c0, hold0), step, None, lambda y: y[:2])


def _scan(kernel: _Kernel, gains, scenario, plant, tableau, run: Run, record, policy: str):
    """The one scan: integrates, flags divergence and folds ``record`` over the samples.

    The record sees the sample at the start of each step and the final one, at t = N dt.
    Without samples (``record.samples`` false) none is built. ``policy`` (:data:`POLICIES`) is
    the reverse-mode checkpoint policy (:class:`Checkpoint`).
    """
    n, dt, dtype = run.steps, run.dt, run.dtype
    samples = bool(record.samples)
    ts, sig0 = _time_signals(scenario, dt, dtype)

    def is_bad(y):
        finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(v)) for v in jax.tree.leaves(y)]))
        if plant.out_of_range is None:
            return ~finite
        return ~finite | plant.out_of_range(y[0])

    # With one carry per step (or none), the sample at t = N dt is the scan's own last
    # iteration, N + 1: its step is integrated and dropped. One copy of the step to trace and
    # compile instead of the step and a separate final evaluation (the tuning step's cold
    # compile: 0.7 s less), for 1/N more work. Nested segments keep the separate evaluation,
    # as N + 1 steps have no segment length that divides them, except in the sampled-data loop,
    # whose samples are all a step's.
    fold = samples and (kernel.sample is None or policy in ("none", "steps"))

    def body(carry, k):
        y, sig, diverged, diverged_at, acc = carry
        t = k * jnp.asarray(dt, dtype)
        nodes = {0.0: sig}
        for node in tableau.nodes:
            if node not in nodes:
                nodes[node] = _advance(ts, sig, node)
        inputs = {node: _inputs(scenario, ts, s, t + node * dt) for node, s in nodes.items()}
        y_new, sample = kernel.step(y, t, k, inputs, samples)
        sig_next = nodes[1.0] if 1.0 in nodes else _advance(ts, sig, 1.0)
        out = ()
        if samples:
            acc, out = record.update(run, acc, k, t, y[0], sample)
        bad = is_bad(y_new)
        if fold:
            bad = bad & (k < n)
        diverged_at = jnp.where(bad & ~diverged, t + dt, diverged_at)
        diverged = diverged | bad
        keep = (diverged | (k >= n)) if fold else diverged
        y_next = jax.tree.map(lambda a, b: jnp.where(keep, a, b), y, y_new)
        return (y_next, sig_next, diverged, diverged_at, acc), out

    init = _initial_carry(kernel.y0, sig0, is_bad, gains, record.init(run), dtype)
    steps = jnp.arange(n + 1 if fold else n, dtype=dtype)
    carry, outs = _scan_with_policy(body, init, steps, policy, n)
    y_final, sig_final, diverged, diverged_at, acc = carry
    final = None
    if fold:
        final = jax.tree.map(lambda o: o[n], outs)
        outs = jax.tree.map(lambda o: o[:n], outs)
    elif samples:
        t_final = jnp.asarray(n, dtype) * jnp.asarray(dt, dtype)  # as the scan's k * dt
        k_final = jnp.asarray(n, dtype)
        inputs = _inputs(scenario, ts, sig_final, t_final)
        sample = kernel.sample(y_final, t_final, k_final, inputs)
        acc, final = record.update(run, acc, k_final, t_final, y_final[0], sample)
    x, c = kernel.end(y_final)
    return record.finish(run, acc, outs, final, End(x, c, diverged, diverged_at))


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
        xm = xs if noise is None else unstack(measurement(noise, k, x))
        out = law(t, xm, c, r)
        x_dot = plant.dynamics(params, xs, out.u, d)
        y_dot = (x_dot, out.state_dot)
        if not with_sample:
            return y_dot, None
        one = jnp.ones_like(t)
        tangents = (one, unstack(x_dot), out.state_dot, r_dot)
        _, u_dot = jax.jvp(lambda *a: law(*a).u, (t, xm, c, r), tangents)
        return y_dot, Sample(out.u, u_dot, out.estimate, r)

    return dynamics


def _check_scenario(plant: Plant, scenario: Scenario) -> None:
    """The scenario's per-axis arrays must have one entry per degree of freedom of the plant."""
    n = plant.dof
    k = reference_axes(scenario.reference)
    axes = () if k is None else (k,)
    offset = jnp.shape(scenario.initial_offset)[-1:]
    if axes != (n,) or offset != (2 * n,):
        raise ValueError(
            f"plant {plant.name!r} has {n} degrees of freedom, but the scenario's reference has "
            f"{axes[0] if axes else 1} axes and its initial offset {offset[0] if offset else 1} "
            f"components (expected {n} and {2 * n})"
        )


class _Signals(NamedTuple):
    """``sin`` and ``cos`` of every sinusoid's phase at the current instant (``()`` for a
    reference that is not a sinusoid: it is evaluated at each node's time instead)."""

    reference: tuple  # (n,) each, or ()
    disturbance: tuple[Array, Array]  # (n, J) each


def _rotation(omega, dt, dtype):
    """``(cos, sin)`` of ``omega dt``: the rotation that advances a phase by one interval."""
    a = jnp.asarray(omega, dtype) * jnp.asarray(dt, dtype)
    return jnp.cos(a), jnp.sin(a)


def _rotate(sc, rot):
    if not sc:
        return sc
    s, c = sc
    cr, sr = rot
    return s * cr + c * sr, c * cr - s * sr


class _TimeSignals(NamedTuple):
    """The time-only part of the closed loop, advanced by rotations instead of ``sin`` calls.

    A sinusoid's phase at ``t + dt/2`` and ``t + dt`` follows from its ``(sin, cos)`` at ``t`` by
    two fixed rotations, computed once per rollout. Each step starts from the end of the last, so
    a step costs no transcendental call for the reference and the disturbance (the rounding
    error grows by about one ulp per step: ~1e-12 relative after 10^4 steps).

    Only the sinusoids take this path: a :class:`~dobjax.scenario.Piecewise` reference is
    evaluated at each node's time by :func:`~dobjax.scenario.reference_at`, its time derivative
    by a forward-mode product, and the terms of a :class:`~dobjax.scenario.DisturbanceSum`
    (steps, ramps, traces) at each node's time, added to its sinusoids' rotations.
    """

    omega_ref: Array | None  # (n,), None for a reference that is not a sinusoid
    omega_dist: Array  # (n, J)
    rotations: tuple  # per node offset (0.5, 1.0): ((ref cos, sin) or (), (dist cos, sin))


def _base(disturbance):
    return disturbance.base if isinstance(disturbance, DisturbanceSum) else disturbance


def _time_signals(scenario: Scenario, dt: float, dtype) -> tuple[_TimeSignals, _Signals]:
    ref, dist = scenario.reference, _base(scenario.disturbance)
    sinusoid = isinstance(ref, Reference)
    w_ref = 2.0 * jnp.pi * jnp.asarray(ref.frequency, dtype) if sinusoid else None
    w_dist = 2.0 * jnp.pi * jnp.asarray(dist.frequency, dtype)
    rotations = tuple(
        (_rotation(w_ref, c * dt, dtype) if sinusoid else (), _rotation(w_dist, c * dt, dtype))
        for c in (0.5, 1.0)
    )
    p_dist = jnp.asarray(dist.phase, dtype)
    sig_ref = ()
    if sinusoid:
        p_ref = jnp.asarray(ref.phase, dtype)
        sig_ref = (jnp.sin(p_ref), jnp.cos(p_ref))
    sig0 = _Signals(sig_ref, (jnp.sin(p_dist), jnp.cos(p_dist)))
    return _TimeSignals(w_ref, w_dist, rotations), sig0


def _advance(ts: _TimeSignals, sig: _Signals, node: float) -> _Signals:
    rot_ref, rot_dist = ts.rotations[(0.5, 1.0).index(node)]
    return _Signals(_rotate(sig.reference, rot_ref), _rotate(sig.disturbance, rot_dist))


def _inputs(scenario: Scenario, ts: _TimeSignals, sig: _Signals, t):
    """The reference sample, its time derivative (a tangent) and the disturbance at ``sig``,
    the signals at time ``t`` (read only by the kinds that are not sinusoids)."""
    ref, dist = scenario.reference, scenario.disturbance
    base = _base(dist)
    if isinstance(ref, Reference):
        s, c = sig.reference
        a, w = jnp.asarray(ref.amplitude), ts.omega_ref
        aw, aww = a * w, a * w * w
        r = ReferenceSample(q=ref.offset + a * s, dq=aw * c, ddq=-aww * s)
        r_dot = ReferenceSample(q=aw * c, dq=-aww * s, ddq=-aww * w * c)
    else:
        t = jnp.asarray(t, ts.omega_dist.dtype)
        r, r_dot = jax.jvp(lambda t_: reference_at(ref, t_), (t,), (jnp.ones_like(t),))
    d = base.bias + sum_last(jnp.asarray(base.amplitude) * sig.disturbance[0])
    if isinstance(dist, DisturbanceSum) and dist.terms:
        d = d + terms_at(dist.terms, t)
    return r, r_dot, d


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
    controller: Controller, gains: Any, scenario: Scenario, *, horizon: float = 5.0,
    dt: float = 1e-3, integrator: str = "rk4", plant: Plant = ARM, **loop_parts,
) -> Trajectory:  # fmt: skip
    """The sampled :class:`Trajectory` of one scenario: :func:`simulate` with
    :class:`~dobjax.record.SaveTrajectory`, the loop's parts given as keywords
    (:func:`dobjax.loop.parts`: ``noise``, ``control_period``, ``control_delay``,
    ``input_limit``)."""
    loop = ClosedLoop(controller, plant, parts(**loop_parts))
    return simulate(loop, gains, scenario, horizon=horizon, dt=dt, integrator=integrator,
                    record=SaveTrajectory())  # fmt: skip


def rollout_final(
    controller: Controller, gains: Any, scenario: Scenario, *, horizon: float = 5.0,
    dt: float = 1e-3, integrator: str = "rk4", plant: Plant = ARM, **loop_parts,
) -> FinalState:  # fmt: skip
    """The :class:`FinalState` of one scenario: :func:`simulate` with
    :class:`~dobjax.record.SaveFinal` (no sample is built: the work of a plain ODE solve), the
    keywords as for :func:`rollout`."""
    loop = ClosedLoop(controller, plant, parts(**loop_parts))
    return simulate(loop, gains, scenario, horizon=horizon, dt=dt, integrator=integrator,
                    record=SaveFinal())  # fmt: skip


def rollout_summary(
    controller: Controller, gains: Any, scenario: Scenario, *, horizon: float = 5.0,
    dt: float = 1e-3, settle_time: float = 1.0, integrator: str = "rk4", plant: Plant = ARM,
    checkpoint: bool | str = False, inputs: bool = False, **loop_parts,
) -> Summary | tuple[Summary, InputSummary]:  # fmt: skip
    """The :class:`Summary` of one scenario: :func:`simulate` with
    :class:`~dobjax.record.SaveSummary` and ``adjoint=Checkpoint.of(checkpoint)``, the
    keywords as for :func:`rollout`; with ``inputs=True`` also the
    :class:`~dobjax.record.InputSummary` (``(summary, inputs)``; :func:`simulate` with a dict
    of records names them instead)."""
    loop = ClosedLoop(controller, plant, parts(**loop_parts))
    summary = SaveSummary(settle_time)
    record = {"summary": summary, "inputs": SaveInputs()} if inputs else summary
    out = simulate(loop, gains, scenario, horizon=horizon, dt=dt, integrator=integrator,
                   record=record, adjoint=Checkpoint.of(checkpoint))  # fmt: skip
    return (out["summary"], out["inputs"]) if inputs else out
