"""The controller interface shared by every controller and observer in this package.

A controller is a pair of pure functions, ``Controller(init, step)``:

- ``init(gains, t0, x0, reference0) -> state``: the controller's internal state at the start
  (observer states, estimates; ``()`` for a static law);
- ``step(gains, state, t, x, reference) -> ControlOutput``: the control law at one instant. It
  returns the plant input ``u`` (n,), the time derivative of the controller state (the observers
  and estimation laws are continuous-time, Eqs. 2-3 and 8-10) and the estimates to record.
  The plant state ``x = [q1, q1', ..., qn, qn']`` (the arm's ``[phi, phi', l, l']``) comes as a
  (2n,) array or, from the rollout, as the tuple of its components: read it with
  :func:`split_axes` or ``x[i]``, and hand it on to the plant's functions, which take either.

The rollout integrates plant and controller state together as one closed-loop ODE, so the
controller is exactly the paper's continuous-time design and converges with the integrator.
Static choices (the nominal model, variants) are closed over by the factory that builds the pair.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

from jax import Array

from dobjax.fastmath import stack, unstack
from dobjax.scenario import ReferenceSample


class ControlOutput(NamedTuple):
    """What a controller's ``step`` returns."""

    u: Array  # (n,) plant input [u1, ..., un]
    state_dot: Any  # time derivative of the controller state (same pytree as the state)
    estimate: Any  # what the controller estimates, recorded by the rollout


class Controller(NamedTuple):
    """An ``(init, step)`` pair; see the module docstring."""

    init: Callable[..., Any]
    step: Callable[..., ControlOutput]


def stateless_init(gains, t0, x0, r0) -> tuple:
    """``init`` of a static control law: it has no state."""
    del gains, t0, x0, r0
    return ()


def split_axes(x: Array) -> tuple[Array, Array]:
    """``[q1, q1', ..., qn, qn']`` -> positions ``q`` and velocities ``dq``, each (n,).

    For the arm: ``[phi, phi', l, l']`` -> ``[phi, l]`` and ``[phi', l']``.
    """
    xs = unstack(x)
    return stack(list(xs[0::2])), stack(list(xs[1::2]))


def pd_acceleration(k: Array, q: Array, dq: Array, r: ReferenceSample) -> Array:
    """Computed-torque desired acceleration ``q_d'' - k_v e' - k_p e`` per axis (Section 3.2).

    ``k = [k1, k2, ..., k_2n]``: (k1, k2) are the velocity and position gains of axis 1, (k3, k4)
    those of axis 2, and so on (the arm's phi, then l); ``e = q - q_d``. The error dynamics
    ``e'' + k_v e' + k_p e = 0`` are Hurwitz for positive gains (docs/conventions.md#error-sign
    on the sign of Section 4.4).
    """
    ks = unstack(k)
    kv = stack(list(ks[0::2]))
    kp = stack(list(ks[1::2]))
    return r.ddq - kv * (dq - r.dq) - kp * (q - r.q)
