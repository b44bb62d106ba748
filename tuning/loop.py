"""The closed loop a config describes, for :func:`dobjax.simulate`: the one place that maps the
config's ``controller``, ``plant``, ``simulation`` and ``actuator`` sections onto a
:class:`dobjax.loop.ClosedLoop` and its parts (docs/deployment.md).

:func:`closed_loop` is what the objective, the held-out metrics of ``dobjax tune`` and
``dobjax evaluate`` all simulate; the measurement noise, drawn per scenario, is added inside the
batched function (:func:`with_noise`).
"""

from __future__ import annotations

from dobjax.loop import ActuatorLimit, ClosedLoop, NoisySensor, SampledData
from dobjax.scenario import MeasurementNoise
from tuning import plants, registry
from tuning.schema import ActuatorConfig, Config, SimulationConfig


def parts(simulation: SimulationConfig, actuator: ActuatorConfig) -> tuple:
    """The sampled-data controller and the actuator's limit of a config's sections (none in the
    ideal loop)."""
    s, lim = simulation, actuator.limit
    out = []
    if s.control_period is not None:
        out.append(
            SampledData(float(s.control_period), int(s.control_delay), str(s.discretisation))
        )
    if lim is not None:
        out.append(ActuatorLimit(tuple(float(v) for v in lim)))
    return tuple(out)


def closed_loop(cfg: Config) -> ClosedLoop:
    """The config's controller (designed on the plant's nominal model, with its anti-windup
    reading ``actuator.limit`` where ``actuator.anti_windup`` holds), plant and parts."""
    return loop_of(cfg.controller, cfg.plant, cfg.simulation, cfg.actuator)


def loop_of(
    controller: str, plant: str, simulation: SimulationConfig, actuator: ActuatorConfig
) -> ClosedLoop:
    """:func:`closed_loop` from the four entries of a config it reads (hashable: a cache key)."""
    ctl = registry.controller(controller, plant=plant, input_limit=actuator.observer_limit())
    return ClosedLoop(ctl, plants.get(plant).plant, parts(simulation, actuator))


def with_noise(loop: ClosedLoop, noise: MeasurementNoise | None) -> ClosedLoop:
    """``loop`` with a noisy sensor (``noise`` None: the loop itself)."""
    if noise is None:
        return loop
    return loop._replace(parts=(NoisySensor(noise), *loop.parts))
