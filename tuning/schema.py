"""The validated job configuration as typed, frozen objects: a :class:`Config` of one section each.

:func:`tuning.config.load` checks a JSON config and returns a :class:`Config`; its JSON form, what
files record, is :meth:`Config.to_dict` (exactly the validated dict: the values as written, with
their ints and floats, and the keys in the order of the defaults). :meth:`Config.from_dict`
builds the objects back from such a dict without checking it (use :func:`tuning.config.load`
for a dict of unknown origin). Field names are the JSON keys; a JSON list is a tuple here and a
JSON object that is not a section (a range, the per-component noise, the plant's parameters) a
read-only :class:`FrozenDict`. This module imports nothing of the project's.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass, fields, is_dataclass
from typing import Any, TypeVar

#: A range as the JSON writes it: a number (fixed), ``(low, high)`` (uniform) or
#: ``{"low": .., "high": .., "log": ..}`` (log-uniform where ``log`` is true).
RangeSpec = float | tuple[float, float] | Mapping[str, Any]


class FrozenDict(Mapping[str, Any]):
    """A read-only, hashable mapping in its keys' order (a JSON object inside a :class:`Config`);
    equal to a dict of the same items."""

    __slots__ = ("_items",)

    def __init__(self, items: Mapping[str, Any] | None = None) -> None:
        self._items = dict(items or {})

    def __getitem__(self, key: str) -> Any:
        return self._items[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._items)

    def __len__(self) -> int:
        return len(self._items)

    def __hash__(self) -> int:
        return hash(frozenset(self._items.items()))

    def __repr__(self) -> str:
        return f"FrozenDict({self._items!r})"


def freeze(value: Any) -> Any:
    """A JSON value with its lists as tuples and its objects as :class:`FrozenDict`."""
    if isinstance(value, Mapping):
        return FrozenDict({k: freeze(v) for k, v in value.items()})
    if isinstance(value, list | tuple):
        return tuple(freeze(v) for v in value)
    return value


def to_json(value: Any) -> Any:
    """The JSON form of a section or a frozen value: dicts and lists, new ones every call."""
    if is_dataclass(value):
        return {f.name: to_json(getattr(value, f.name)) for f in fields(value)}
    if isinstance(value, Mapping):
        return {k: to_json(v) for k, v in value.items()}
    if isinstance(value, tuple):
        return [to_json(v) for v in value]
    return value


S = TypeVar("S", bound="Section")


@dataclass(frozen=True)
class Section:
    """A section of the config; its fields are the section's JSON keys, in their order."""

    @classmethod
    def from_dict(cls: type[S], d: Mapping[str, Any]) -> S:
        """The section of a validated dict (no checks beyond its keys)."""
        names = [f.name for f in fields(cls)]
        if set(d) != set(names):
            extra, missing = sorted(set(d) - set(names)), sorted(set(names) - set(d))
            raise ValueError(
                f"not a validated config section {cls.__name__}: unknown keys {extra}, "
                f"missing keys {missing}"
            )
        return cls(**{n: _build(cls, n, d[n]) for n in names})

    def to_dict(self) -> dict[str, Any]:
        """The section's JSON form."""
        return to_json(self)


def _build(cls, name: str, value):
    section = _SECTIONS.get(name) if cls is Config else None
    return section.from_dict(value) if section is not None else freeze(value)


@dataclass(frozen=True)
class SimulationConfig(Section):
    horizon: float  # [s]
    dt: float  # [s]; the controller's default filled in
    checkpoint: bool | str  # the reverse-mode policy, or "auto"
    control_period: float | None  # [s]; None: the continuous-time controller
    control_delay: int  # periods, 0 or 1


@dataclass(frozen=True)
class ActuatorConfig(Section):
    limit: tuple[float, ...] | None  # one positive bound per input
    anti_windup: bool


@dataclass(frozen=True)
class ObjectiveConfig(Section):
    error_weights: tuple[float, ...]  # one per axis
    control_weight: float
    smoothness_weight: float
    aggregate: str  # "mean", "cvar" or "max"
    cvar_alpha: float
    divergence_penalty: float


@dataclass(frozen=True)
class TrainingConfig(Section):
    batch: int
    heldout_batch: int
    measurement_noise: Mapping[str, RangeSpec]  # state component -> standard deviation
    continuation: bool  # tune the ideal loop first (tuning.config.ideal_loop)


@dataclass(frozen=True)
class OptimizerConfig(Section):
    """The method, the budget of Adam and CMA-ES (``steps``), and Adam's settings."""

    method: str  # "lbfgs", "adam" or "cmaes"
    steps: int
    learning_rate: float
    schedule: str  # "constant" or "cosine"
    warmup_steps: int
    clip_norm: float
    checkpoint_every: int


@dataclass(frozen=True)
class LbfgsConfig(Section):
    iterations: int
    memory: int
    linesearch_steps: int
    first_step: float
    grad_tol: float
    stall_tol: float
    stall_iterations: int
    starts: int
    start_spread: float


@dataclass(frozen=True)
class CmaesConfig(Section):
    popsize: int
    sigma0: float


@dataclass(frozen=True)
class ConstraintsConfig(Section):
    max_pole: float  # [1/s]
    min_margin: float
    barrier: float


@dataclass(frozen=True)
class DistributionConfig(Section):
    """The scenario distribution as written; :func:`tuning.config.distribution` gives the
    :class:`~dobjax.sampling.ScenarioDistribution`."""

    params: Mapping[str, RangeSpec]  # plant parameter -> range
    amplitude_scale: RangeSpec
    frequency_scale: RangeSpec
    phase: RangeSpec
    bias: RangeSpec
    initial_offset: Mapping[str, RangeSpec]  # state component -> range


@dataclass(frozen=True)
class EvaluationConfig(Section):
    scenarios: int
    seed: int
    chunk: int | None  # None: derived from memory_budget_mib
    memory_budget_mib: float
    include_paper: bool
    measurement_noise: Mapping[str, RangeSpec]  # state component -> standard deviation


@dataclass(frozen=True)
class Config(Section):
    """A validated job configuration (:func:`tuning.config.load`)."""

    plant: str
    controller: str
    seed: int
    simulation: SimulationConfig
    actuator: ActuatorConfig
    objective: ObjectiveConfig
    training: TrainingConfig
    optimizer: OptimizerConfig
    lbfgs: LbfgsConfig
    cmaes: CmaesConfig
    constraints: ConstraintsConfig
    distribution: DistributionConfig
    evaluation: EvaluationConfig


_SECTIONS: dict[str, type[Section]] = {
    "simulation": SimulationConfig,
    "actuator": ActuatorConfig,
    "objective": ObjectiveConfig,
    "training": TrainingConfig,
    "optimizer": OptimizerConfig,
    "lbfgs": LbfgsConfig,
    "cmaes": CmaesConfig,
    "constraints": ConstraintsConfig,
    "distribution": DistributionConfig,
    "evaluation": EvaluationConfig,
}
