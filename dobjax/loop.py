"""The closed loop and the parts between controller and plant (docs/deployment.md).

A :class:`ClosedLoop` is a controller (an ``(init, step)`` pair of :mod:`dobjax.controllers`), the
plant it drives (:mod:`dobjax.plants`; the telescopic arm of Section 4.1 by default) and the parts
that sit between them, each an object of its own rather than a keyword of every rollout:

- :class:`NoisySensor`: the controller sees ``x + std * N(0, 1)`` (one draw per integration step,
  or per sample of a sampled-data controller); the plant and the metrics use the true ``x``;
- :class:`SampledData`: the controller runs at the sample instants ``t_j = j T`` only, its state
  advanced over the period by forward Euler (the default), the zero-order-hold exact update of
  its linear part or the bilinear (Tustin) one (``discretisation``, :func:`update_gain`), and
  its command held (zero-order hold), applied at once or one period later (``delay``);
- :class:`ActuatorLimit`: the plant receives ``clip(u, -limit, limit)`` (:func:`saturate`).

The signal path is always sensor -> controller -> (hold) -> limit -> plant, whatever the order of
``parts``; each kind appears at most once. :func:`dobjax.simulate` integrates the loop.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import jax.scipy.linalg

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


#: How a sampled-data controller's own state advances over one period (:func:`update_gain`).
DISCRETISATIONS = ("euler", "exact", "tustin")


class SampledData(NamedTuple):
    """A sampled-data controller: ``period`` [s], a whole number of steps ``dt``; ``delay`` 0 or
    1 period between a sample and the command it gives; ``discretisation`` one of
    :data:`DISCRETISATIONS` (forward Euler by default)."""

    period: float
    delay: int = 0
    discretisation: str = "euler"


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
    if s is not None and s.discretisation not in DISCRETISATIONS:
        raise ValueError(
            f"discretisation must be one of {DISCRETISATIONS}, got {s.discretisation!r}"
        )


def parts(
    *, noise: MeasurementNoise | None = None, control_period: float | None = None,
    control_delay: int = 0, discretisation: str = "euler", input_limit=None,
) -> tuple:  # fmt: skip
    """The parts of the keyword form (``noise=``, ``control_period=``, ``control_delay=``,
    ``discretisation=``, ``input_limit=``; ``None`` leaves a part out)."""
    if control_delay not in (0, 1):
        raise ValueError(f"control_delay must be 0 or 1 period, got {control_delay!r}")
    if control_delay and control_period is None:
        raise ValueError("control_delay needs a control_period (the sampled-data loop)")
    if discretisation not in DISCRETISATIONS:
        raise ValueError(f"discretisation must be one of {DISCRETISATIONS}, got {discretisation!r}")
    if discretisation != "euler" and control_period is None:
        raise ValueError("discretisation needs a control_period (the sampled-data loop)")
    out = []
    if noise is not None:
        out.append(NoisySensor(noise))
    if control_period is not None:
        out.append(SampledData(control_period, control_delay, discretisation))
    if input_limit is not None:
        out.append(ActuatorLimit(input_limit))
    return tuple(out)


def update_gain(discretisation: str, period, jacobian):
    """The matrix ``Gamma`` of the controller-state update ``c_{j+1} = c_j + Gamma f(c_j, y_j)``.

    ``f`` is the controller's continuous-time state equation (``state_dot``), ``c`` its state
    flattened (``jax.flatten_util.ravel_pytree``), ``jacobian`` ``A = df/dc`` (k, k) and
    ``period`` ``T``:

    - ``"euler"``: ``Gamma = T I``, forward Euler;
    - ``"exact"``: ``Gamma = int_0^T exp(A s) ds`` (exponential Euler), the top right block of
      ``exp([[A, I], [0, 0]] T)`` (Van Loan). For ``f = A c + b(y)`` with ``y`` held over the
      period this is the exact solution: a pole ``-p`` of ``A`` becomes ``exp(-p T)`` per
      sample, stable for every ``p T``;
    - ``"tustin"``: ``Gamma = (I - A T / 2)^-1 T``, the bilinear (trapezoidal) form, which maps
      the pole to ``(1 - p T / 2) / (1 + p T / 2)``, stable for every ``p T`` too.

    Differentiable in ``jacobian`` (and so in the gains it is computed from).
    """
    A = jnp.asarray(jacobian)
    k = A.shape[0]
    T = jnp.asarray(period, A.dtype)
    eye = jnp.eye(k, dtype=A.dtype)
    if discretisation == "euler":
        return T * eye
    if discretisation == "exact":
        top = jnp.concatenate([A * T, eye * T], axis=1)
        block = jnp.concatenate([top, jnp.zeros_like(top)], axis=0)
        return jax.scipy.linalg.expm(block)[:k, k:]
    if discretisation == "tustin":
        return jnp.linalg.solve(eye - 0.5 * T * A, T * eye)
    raise ValueError(f"discretisation must be one of {DISCRETISATIONS}, got {discretisation!r}")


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
