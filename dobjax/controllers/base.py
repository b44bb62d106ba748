"""The controller interface shared by every controller and observer in this package.

A controller is a pair of pure functions, ``Controller(init, step)``:

- ``init(gains, t0, x0, reference0) -> state``: the controller's internal state at the start
  (observer states, estimates; ``()`` for a static law);
- ``step(gains, state, t, x, reference) -> ControlOutput``: the control law at one instant. It
  returns the plant input ``u`` (2,), the time derivative of the controller state (the observers
  and estimation laws are continuous-time, Eqs. 2-3 and 8-10) and the estimates to record.
  The plant state ``x = [phi, phi', l, l']`` comes as a (4,) array or, from the rollout, as the
  tuple of its four components: read it with :func:`split_axes`, ``fastmath.unstack`` or
  ``x[i]``, and hand it on to the plant's functions, which take either.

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

    u: Array  # (2,) plant input [u1, u2]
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
    """``[phi, phi', l, l']`` -> positions ``q = [phi, l]`` and velocities ``dq = [phi', l']``."""
    phi, dphi, l, dl = unstack(x)
    return stack([phi, l]), stack([dphi, dl])


def pd_acceleration(k: Array, q: Array, dq: Array, r: ReferenceSample) -> Array:
    """Computed-torque desired acceleration ``q_d'' - k_v e' - k_p e`` per axis (Section 3.2).

    ``k = [k1, k2, k3, k4]``: (k1, k2) are the velocity and position gains of phi, (k3, k4)
    those of l; ``e = q - q_d``. The error dynamics ``e'' + k_v e' + k_p e = 0`` are Hurwitz for
    positive gains (docs/conventions.md#error-sign on the sign of Section 4.4).
    """
    k1, k2, k3, k4 = unstack(k)
    kv = stack([k1, k3])
    kp = stack([k2, k4])
    return r.ddq - kv * (dq - r.dq) - kp * (q - r.q)
