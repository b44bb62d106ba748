"""Closed-loop rollout: plant (Section 4.1) and controller integrated together by one ``lax.scan``.

The closed loop is one ODE in ``y = (x, controller_state)``; a fixed-step integrator (RK4 by
default) advances it. Written for one scenario; batch it with ``jax.vmap`` over the scenario (and,
if wanted, the gains). A rollout whose state stops being finite or whose arm length falls to
``min_length`` has diverged (NOTES.md §7): from that step on the state is frozen at its last valid
value and ``diverged`` is set, so a batch never fills with NaN and every consumer can tell. An arm
longer than ``max_length`` (100 m for a 1 m arm by default) counts as diverged too: the state is
finite but has left every meaningful regime (an unstable loop growing exponentially).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from dobjax import integrate
from dobjax.controllers.base import Controller
from dobjax.plant import arm_dynamics
from dobjax.scenario import ReferenceSample, Scenario, disturbance_at, initial_state, reference_at


class Trajectory(NamedTuple):
    """A rollout sampled at ``N + 1`` instants ``t = 0, dt, ..., N dt``."""

    t: Array  # (N+1,)
    x: Array  # (N+1, 4) plant state [phi, phi', l, l']
    reference: ReferenceSample  # fields (N+1, 2)
    u: Array  # (N+1, 2) plant input
    u_dot: Array  # (N+1, 2) its time derivative along the closed-loop flow
    estimate: Any  # controller estimates, leading axis N+1
    diverged: Array  # () bool: the state became non-finite or l reached min_length
    diverged_at: Array  # () time of divergence, +inf if it never diverged


def num_steps(horizon: float, dt: float) -> int:
    """The number of steps ``N``; the horizon must be a whole number of steps."""
    if not (horizon > 0 and dt > 0):
        raise ValueError(f"horizon and dt must be positive, got horizon={horizon}, dt={dt}")
    n = round(horizon / dt)
    if abs(n * dt - horizon) > 1e-9 * horizon:
        raise ValueError(f"horizon {horizon} is not a whole number of steps dt={dt}")
    return n


def closed_loop(controller: Controller, gains: Any, scenario: Scenario):
    """The closed-loop vector field ``f(t, (x, c)) -> ((x', c'), Sample)``.

    The sample records the control, its time derivative along the closed-loop flow (one
    forward-mode product; dead code where unused), the estimates and the reference.
    """

    def law(t, x, c):
        r = reference_at(scenario.reference, t)
        return controller.step(gains, c, t, x, r), r

    def f(t, y):
        x, c = y
        out, r = law(t, x, c)
        d = disturbance_at(scenario.disturbance, t)
        x_dot = arm_dynamics(scenario.params, x, out.u, d)
        _, u_dot = jax.jvp(
            lambda t_, x_, c_: law(t_, x_, c_)[0].u,
            (t, x, c),
            (jnp.ones_like(t), x_dot, out.state_dot),
        )
        return (x_dot, out.state_dot), _Sample(out.u, u_dot, out.estimate, r)

    return f


class _Sample(NamedTuple):
    u: Array
    u_dot: Array
    estimate: Any
    reference: ReferenceSample


def rollout(
    controller: Controller,
    gains: Any,
    scenario: Scenario,
    *,
    horizon: float = 5.0,
    dt: float = 1e-3,
    integrator: str = "rk4",
    min_length: float = 1e-3,
    max_length: float = 100.0,
) -> Trajectory:
    """Simulates one closed-loop scenario.

    Args:
      controller: an ``(init, step)`` pair from :mod:`dobjax.controllers`.
      gains: that controller's gains pytree.
      scenario: the plant, reference and disturbance (one scenario, no batch axis).
      horizon: simulated time [s]; static.
      dt: integration step [s]; static.
      integrator: ``"rk4"`` (default), ``"heun"`` or ``"euler"``; static.
      min_length: arm length [m] at or below which the rollout counts as diverged; static.
      max_length: arm length [m] above which the rollout counts as diverged; static.

    Returns:
      The :class:`Trajectory` with its divergence flag.
    """
    n = num_steps(horizon, dt)
    if integrator not in integrate.INTEGRATORS:
        raise ValueError(f"integrator must be one of {sorted(integrate.INTEGRATORS)}")
    step_fn = integrate.INTEGRATORS[integrator]
    f = closed_loop(controller, gains, scenario)
    x0 = initial_state(scenario)
    c0 = controller.init(gains, 0.0, x0, reference_at(scenario.reference, 0.0))
    y0 = (x0, c0)
    dtype = x0.dtype

    def body(carry, k):
        y, diverged, diverged_at = carry
        t = k * jnp.asarray(dt, dtype)
        y_new, aux = step_fn(f, t, y, dt)
        x_new = y_new[0]
        finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(v)) for v in jax.tree.leaves(y_new)]))
        bad = ~finite | (x_new[2] <= min_length) | (x_new[2] > max_length)
        newly = bad & ~diverged
        diverged_at = jnp.where(newly, t + dt, diverged_at)
        diverged = diverged | bad
        y_next = jax.tree.map(lambda a, b: jnp.where(diverged, a, b), y, y_new)
        return (y_next, diverged, diverged_at), (y[0], aux)

    init = (y0, jnp.asarray(False), jnp.asarray(jnp.inf, dtype))
    (y_final, diverged, diverged_at), (xs, aux) = jax.lax.scan(
        body, init, jnp.arange(n, dtype=dtype)
    )
    t_final = jnp.asarray(n * dt, dtype)
    _, aux_final = f(t_final, y_final)

    def append(seq, last):
        return jax.tree.map(lambda s, v: jnp.concatenate([s, v[None]], axis=0), seq, last)

    x = append(xs, y_final[0])
    sample = append(aux, aux_final)
    t = jnp.arange(n + 1, dtype=dtype) * jnp.asarray(dt, dtype)
    return Trajectory(
        t, x, sample.reference, sample.u, sample.u_dot, sample.estimate, diverged, diverged_at
    )
