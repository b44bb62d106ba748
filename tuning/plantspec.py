"""What the commands need of a plant: :class:`PlantSpec` (the shipped ones and a user's are
in :mod:`tuning.plants`; a URDF robot's is built by :func:`tuning.urdf.plant_spec`)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

from dobjax.plants import Plant
from dobjax.scenario import Scenario


class PlantSpec(NamedTuple):
    name: str
    plant: Plant
    nominal: Any  # parameters of the model the controllers are designed on (a NamedTuple)
    scenario: Callable[[], Scenario]  # the default scenario: the distribution's centre
    distribution: dict  # JSON defaults of the config's "distribution" section
    positive: frozenset  # parameters whose range must be positive (the others non-negative)
    error_weights: tuple  # per-axis weights of the tuning cost (config objective.error_weights)
    description: str = ""
    implied: bool = False  # what a gain file naming no plant means (the arm: files before plants)
    # the unit of each axis's error in reports (dobjax evaluate's labels); None: none shown
    units: tuple[str, ...] | None = None
    # checks of the config's distribution (a ScenarioDistribution, centred on the scenario):
    # each returns None, or the one-line problem naming the config key
    checks: tuple[Callable[[Any], str | None], ...] = ()
    # the diagonal of the nominal mass matrix at the default scenario's start (kg m^2 or kg per
    # joint), from which the controllers' per-joint start gains are derived (tuning.registry);
    # None: the paper's per-axis design on every axis
    inertia: tuple[float, ...] | None = None

    @property
    def axes(self) -> tuple[str, ...]:
        return self.plant.axis_names()

    @property
    def components(self) -> tuple[str, ...]:
        """Names of the state components ``[q1, dq1, ...]`` (the arm's phi, dphi, l, dl)."""
        return tuple(n for a in self.axes for n in (a, "d" + a))

    @property
    def axis_labels(self) -> list[str]:
        """Each axis's name with its unit (``"phi [rad]"``), or the bare name without units."""
        if self.units is None:
            return list(self.axes)
        return [f"{a} [{u}]" for a, u in zip(self.axes, self.units, strict=True)]
