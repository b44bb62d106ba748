"""The closed loop and the parts between controller and plant (docs/deployment.md).

A :class:`ClosedLoop` is a controller (an ``(init, step)`` pair of :mod:`dobjax.controllers`), the
plant it drives (:mod:`dobjax.plants`; the telescopic arm of Section 4.1 by default) and the parts
that sit between them, each an object of its own rather than a keyword of every rollout:

- :class:`NoisySensor`: the controller sees ``x + std * N(0, 1)`` (one draw per integration step,
  or per sample of a sampled-data controller); the plant and the metrics use the true ``x``;
- :class:`SampledData`: the controller runs at the sample instants ``t_j = j T`` only, its state
  advanced by forward Euler over the period and its command held (zero-order hold), applied at
  once or one period later (``delay``);
- :class:`ActuatorLimit`: the plant receives ``clip(u, -limit, limit)`` (:func:`saturate`).

The signal path is always sensor -> controller -> (hold) -> limit -> plant, whatever the order of
``parts``; each kind appears at most once. :func:`dobjax.simulate` integrates the loop.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from dobjax.controllers.base import Controller
from dobjax.plants.arm import ARM
from dobjax.plants.base import Plant
from dobjax.scenario import MeasurementNoise


class NoisySensor(NamedTuple):
    """Gaussian measurement noise on the state the controller sees (a pytree: batch it)."""

    noise: MeasurementNoise

    def measure(self, x, index):
        """``x`` plus draw ``index`` of the noise (the step's, or the sample's)."""
        return measurement(self.noise, index, x)


class SampledData(NamedTuple):
    """A sampled-data controller: ``period`` [s], a whole number of steps ``dt``; ``delay`` 0 or
    1 period between a sample and the command it gives."""

    period: float
    delay: int = 0


class ActuatorLimit(NamedTuple):
    """The actuator's saturation: ``limit`` (n,) > 0, one bound per input."""

    limit: Any

    def actuate(self, u):
        return saturate(u, self.limit)


class ClosedLoop(NamedTuple):
    """A controller, the plant it drives and the parts between them (module docstring)."""

    controller: Controller
    plant: Plant = ARM
    parts: tuple = ()

    def part(self, kind: type):
        """The part of that kind, or None."""
        found = [p for p in self.parts if isinstance(p, kind)]
        return found[0] if found else None


_KINDS = (NoisySensor, SampledData, ActuatorLimit)


def check_loop(loop: ClosedLoop) -> None:
    """Raises ``TypeError`` / ``ValueError`` naming what is wrong with ``loop``."""
    if not isinstance(loop, ClosedLoop):
        raise TypeError(f"loop must be a dobjax.ClosedLoop, got {type(loop).__name__}")
    if not isinstance(loop.plant, Plant):
        raise TypeError(f"plant must be a dobjax.plants.Plant, got {type(loop.plant).__name__}")
    for p in loop.parts:
        if not isinstance(p, _KINDS):
            raise TypeError(
                f"a loop part must be one of {', '.join(k.__name__ for k in _KINDS)}, got "
                f"{type(p).__name__}"
            )
    for kind in _KINDS:
        if sum(isinstance(p, kind) for p in loop.parts) > 1:
            raise ValueError(f"a loop takes at most one {kind.__name__}")
    s = loop.part(SampledData)
    if s is not None and s.delay not in (0, 1):
        raise ValueError(f"control_delay must be 0 or 1 period, got {s.delay!r}")


def parts(
    *, noise: MeasurementNoise | None = None, control_period: float | None = None,
    control_delay: int = 0, input_limit=None,
) -> tuple:  # fmt: skip
    """The parts of the keyword form (``noise=``, ``control_period=``, ``control_delay=``,
    ``input_limit=``; ``None`` leaves a part out)."""
    if control_delay not in (0, 1):
        raise ValueError(f"control_delay must be 0 or 1 period, got {control_delay!r}")
    if control_delay and control_period is None:
        raise ValueError("control_delay needs a control_period (the sampled-data loop)")
    out = []
    if noise is not None:
        out.append(NoisySensor(noise))
    if control_period is not None:
        out.append(SampledData(control_period, control_delay))
    if input_limit is not None:
        out.append(ActuatorLimit(input_limit))
    return tuple(out)


def saturate(u, limit):
    """The actuator's saturation ``clip(u, -limit, limit)`` per input (``limit`` (n,) > 0).

    Differentiable almost everywhere: the derivative is 1 inside the limits and 0 beyond them
    (at exactly ``|u| = limit`` JAX's ``clip`` picks one side), so a gradient through a saturated
    interval carries nothing of that interval's input.
    """
    limit = jnp.asarray(limit)
    return jnp.clip(u, -limit, limit)


def measurement(noise: MeasurementNoise | None, k, x):
    """What the controller sees of ``x`` during step (or sample) ``k``: ``x`` plus that draw."""
    if noise is None:
        return x
    key = jax.random.fold_in(noise.key, jnp.asarray(k).astype(jnp.uint32))
    z = jax.random.normal(key, x.shape, x.dtype)
    return x + noise.std * z
