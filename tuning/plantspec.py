"""What the commands need of a plant: :class:`PlantSpec` (the shipped ones and a user's are
in :mod:`tuning.plants`; a URDF robot's is built by :func:`tuning.urdf.plant_spec`)."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np

from dobjax.plants import Plant
from dobjax.scenario import Scenario

#: The unit of the generalised force that drives an axis of each unit.
_EFFORT = {"rad": "N m", "m": "N"}


def input_labels(units, per: str = "") -> list[str]:
    """The inputs ``u1, u2, ...`` of axes in ``units`` (one per axis, "" or None where an axis
    has none) with their units, or with their rates' for ``per="/s"`` (``[1/s]`` where the
    input has no unit): the labels of :attr:`PlantSpec.input_labels` and ``rate_labels``."""
    return [
        f"u{i + 1} [{_EFFORT[u]}{per}]" if u in _EFFORT else f"u{i + 1}" + (" [1/s]" if per else "")
        for i, u in enumerate(units)
    ]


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
    # the default actuator.limit, one bound per input (a URDF robot's effort limits); None: none
    input_limit: tuple[float, ...] | None = None
    # the box of valid states [q1, q1', ...] as (low, high) per component, +-inf where open:
    # the region plant.out_of_range tests (besides its run-away bound), for messages that name
    # the component (violation); None: the plant's region is not a box (out_of_range only)
    bounds: tuple[tuple[float, float], ...] | None = None
    # a URDF robot's resolved options (tuning.urdf.Options): kept joints, locks, gravity, tool,
    # payload, the file's SHA-256; None for the other plants
    urdf_options: Any = None
    # notes for the user on stderr once the config is valid (what the file has that the model
    # does not use, a default stated): tuning.urdf.print_notes
    notes: tuple[str, ...] = ()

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

    @property
    def input_labels(self) -> list[str]:
        """Each input ``u1, u2, ...`` with its unit (``"u1 [N m]"``): the generalised force of
        its axis, a torque for an angle and a force for a length; the bare name where the axis
        has no unit of those two."""
        return input_labels(self.units or ("",) * len(self.axes))

    @property
    def rate_labels(self) -> list[str]:
        """Each input with the unit of its rate of change (``"u1 [N m/s]"``; ``[1/s]`` where
        the input has no unit): a control variation per second."""
        return input_labels(self.units or ("",) * len(self.axes), "/s")

    def violation(self, times, states, what: str = "the reference") -> str | None:
        """The first state of a trajectory outside the plant's valid region, as one line naming
        the joint (or component), its value, the bound and the time; None if every state is
        inside. ``times`` (T,) [s], ``states`` (T, 2n) ``[q1, q1', ...]``. Uses :attr:`bounds`
        where the plant has them and ``plant.out_of_range`` otherwise (then the line names the
        time only)."""
        x = np.asarray(states, dtype=float)
        t = np.asarray(times, dtype=float)
        if self.bounds is None:
            if self.plant.out_of_range is None:
                return None
            import jax

            flags = np.asarray(jax.vmap(self.plant.out_of_range)(x))
            if not flags.any():
                return None
            k = int(np.argmax(flags))
            return f"{what} leaves the valid region of plant {self.name!r} at t = {t[k]:.4g} s"
        box = np.asarray(self.bounds, dtype=float)
        out = (x < box[:, 0]) | (x > box[:, 1])
        if not out.any():
            return None
        k, c = np.unravel_index(int(np.argmax(out.reshape(-1))), out.shape)
        axis, rate = self.axes[c // 2], c % 2 == 1
        unit = (self.units or ("",) * len(self.axes))[c // 2]
        unit = f"{unit}/s" if rate and unit else unit
        low, high = box[c]
        bound = high if x[k, c] > high else low
        kind = "speed" if rate else "position"
        limit = "limit" if math.isfinite(bound) else "bound"
        return (
            f"{what} takes joint {axis!r} to the {kind} {x[k, c]:.4g} {unit} at t = {t[k]:.4g} s, "
            f"beyond its {limit} {bound:.4g} {unit}"
        ).replace("  ", " ")
