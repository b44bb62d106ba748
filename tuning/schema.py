"""The job configuration, declared once: every key's default, type, range or choices and a
one-line description, the typed, frozen :class:`Config` they make, and the walker that checks a
JSON config against them.

Each field of a section is declared by :func:`key` (a :class:`Key`: its default, its
:class:`Check` and its description) or :func:`section`; :func:`walk` reads those declarations
and nothing else to check a merged JSON config (one-line :class:`ConfigError` messages naming
the key), to write whole numbers back as ints and fill the controller's ``dt``, and to parse
each leaf once into its domain type (a :class:`~dobjax.sampling.Range`, the
:class:`~dobjax.sampling.ScenarioDistribution`, a :class:`~dobjax.sampling.NoiseDistribution`);
:attr:`Config.parsed` holds those by dotted key. :func:`defaults` and :func:`markdown` (the
table of ``docs/config.md``: ``python -m tuning.schema --markdown``) read the same declarations.
The checks that relate several keys (steps per rollout, the pole bound and the step, the control
period) are :mod:`tuning.config`'s, run after the walk.

:meth:`Config.to_dict` is the JSON form files record (exactly the validated dict: the values as
written, with their ints and floats, and the keys in the order of the declarations);
:meth:`Config.from_dict` builds the objects back from such a dict without checking it (use
:func:`tuning.config.load` for a dict of unknown origin). Field names are the JSON keys; a JSON
list is a tuple here and a JSON object that is not a section (a range, the per-component noise,
the plant's parameters) a read-only :class:`FrozenDict`.
"""

# ruff: noqa: RUF009  (the fields' defaults are field() declarations, made by key() and section())
from __future__ import annotations

import functools
import inspect
import json
import sys
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, fields
from typing import Any

from dobjax import simulation
from dobjax.loop import DISCRETISATIONS
from dobjax.sampling import NoiseDistribution, Range, ScenarioDistribution, TaskJitter
from tuning import methods, plants, registry, tasks
from tuning.keys import (  # noqa: F401  (re-exported: the names other modules read here)
    _DOC,
    _KEY,
    _SECTION,
    MAX_INT,
    MAX_ITERATIONS,
    SPREAD,
    SPREAD_MAX,
    Among,
    Check,
    Choice,
    ConfigError,
    Context,
    Flag,
    FlagOrChoice,
    FrozenDict,
    Key,
    Nullable,
    Number,
    Section,
    _bounds,
    freeze,
    key,
    number,
    section,
    show,
    to_json,
    within,
)
from tuning.parameterisation import MAX_POLE_PERIOD, MAX_POLE_STEP

#: A range as the JSON writes it: a number (fixed), ``(low, high)`` (uniform) or
#: ``{"low": .., "high": .., "log": ..}`` (log-uniform where ``log`` is true).
RangeSpec = float | tuple[float, float] | Mapping[str, Any]

AGGREGATES = ("mean", "cvar", "max")
#: The tuning methods' names (:mod:`tuning.methods`, the one place that lists them).
METHODS = methods.NAMES
SCHEDULES = ("constant", "cosine")
# reverse-mode policies besides true / false: those of dobjax.simulation.rollout_summary, and
# "auto", which lets tuning.objective pick by the memory of the batch
CHECKPOINTS = ("auto", *(c for c in simulation.CHECKPOINTS if isinstance(c, str)))

# -- ranges that can be simulated (docs/validation.md)

#: The magnitudes a physical quantity of the distribution may take: beyond them a float64
#: rollout of this arm at dt ~ 1e-3 s loses all precision or overflows to NaN.
PHYSICAL_MAX = 1e6
#: The smallest a positive quantity (the mass M, the input gains alpha_m, k_m) may be: the
#: accelerations scale with its inverse.
PHYSICAL_MIN = 1e-6
#: The largest weight or penalty of the cost: a batch's sum of weighted squared errors and its
#: gradient stay far from float64's 1.8e308.
WEIGHT_MAX = 1e9

_SIMULABLE = "beyond it a float64 rollout overflows or loses all precision"
_OVERFLOW = "the cost of a batch and its gradient would overflow float64"


@dataclass(frozen=True)
class PlantChoice(Choice):
    """A plant's name (:class:`Choice`), or ``{"urdf": path}``: the robot of a URDF file
    (:func:`tuning.urdf.plant_spec`; the path relative to the current folder)."""

    def parse(self, v, key, ctx):
        if isinstance(v, Mapping):
            from tuning import urdf

            return urdf.resolve(v)  # the record with every default filled, and the spec
        return super().parse(v, key, ctx)

    def describe(self):
        return super().describe() + (
            ', or `{"urdf": "path/to/robot.urdf", ...}` (the keys below; docs/urdf.md)'
        )


@dataclass(frozen=True)
class PerAxis(Check):
    """A list of one ``item`` per axis (or input) of the plant; ``label(i, axis)`` names the
    entries in the message; ``nullable``: or ``null``."""

    item: Check
    what: str
    label: Callable[[int, str], str]
    nullable: bool = False

    def parse(self, v, key, ctx):
        if v is None and self.nullable:
            return None, None
        axes = ctx.plant.axes
        if not isinstance(v, list) or len(v) != len(axes):
            raise ConfigError(
                f"config key '{key}' must be {'null or ' if self.nullable else ''}{self.what} ["
                + ", ".join(self.label(i, a) for i, a in enumerate(axes)) + "]"
            )  # fmt: skip
        parsed = tuple(self.item.parse(x, f"{key}[{i}]", ctx)[1] for i, x in enumerate(v))
        return v, parsed

    def describe(self):
        return f"{'null or ' if self.nullable else ''}{self.what}, each a {self.item.describe()}"


@dataclass(frozen=True)
class GoalList(Check):
    """The hard goals (:mod:`tuning.goals`): a list of ``{"metric", "stat", "bound"}`` objects
    (``alpha`` with ``"cvar"``), a bound a positive number or one per axis/input; the domain value
    is a tuple of :class:`tuning.goals.Goal`."""

    def parse(self, v, key, ctx):
        from tuning import goals

        return v, goals.parse(v, key, len(ctx.plant.axes), ConfigError, number=number, show=show)

    def describe(self):
        from tuning import goals

        return (
            'list of `{"metric", "stat", "bound"}`: metric one of '
            + ", ".join(f"`{m}`" for m in goals.METRICS)
            + "; stat `mean`, `max`, `cvar` (with `alpha`, default 0.9) or `quantile` (with "
            "`alpha` in (0, 1): P(met on every axis/input, not diverged) >= alpha, certified on "
            "fresh scenarios); bound > 0, a number or one per axis/input; one goal per metric "
            "and stat"
        )


def parse_range(v, key: str, *, positive=False, nonneg=False) -> Range:
    """A range from its JSON form; errors name the key."""
    if isinstance(v, dict):
        unknown = set(v) - {"low", "high", "log"}
        if unknown:
            raise ConfigError(f"unknown config key '{key}.{sorted(unknown)[0]}'")
        if "low" not in v or "high" not in v:
            raise ConfigError(f"config key '{key}' needs both 'low' and 'high'")
        low, high, log = v["low"], v["high"], v.get("log", False)
        if not isinstance(log, bool):
            raise ConfigError(f"config key '{key}.log' must be true or false")
    elif isinstance(v, list):
        if len(v) != 2:
            raise ConfigError(f"config key '{key}' must be [low, high], got {len(v)} values")
        (low, high), log = v, False
    else:
        low = high = v
        log = False
    low = number(low, key, positive=positive, nonneg=nonneg)
    high = number(high, key, positive=positive, nonneg=nonneg)
    if low > high:
        raise ConfigError(f"config key '{key}' is an empty range: low {low} > high {high}")
    if log and not low > 0:
        raise ConfigError(f"config key '{key}' is log-uniform and needs low > 0, got {low}")
    return Range(low, high, log)


def is_range_dict(v) -> bool:
    """A range written as an object (``{"low": .., "high": ..}``), not a section."""
    return isinstance(v, dict) and set(v) <= {"low", "high", "log"} and "low" in v


@dataclass(frozen=True)
class RangeOf(Check):
    """A range (:func:`parse_range`) of numbers ``> 0`` or ``>= 0`` if so marked, both ends
    ``within`` ``(low, high, why)`` if given."""

    positive: bool = False
    nonneg: bool = False
    within: tuple[float, float, str] | None = None

    def parse(self, v, key, ctx):
        r = parse_range(v, key, positive=self.positive, nonneg=self.nonneg)
        for x in (r.low, r.high):
            within(x, key, self.within)
        return v, r

    def describe(self):
        return "range" + _bounds(self.positive, self.nonneg, self.within)


@dataclass(frozen=True)
class PerComponent(Check):
    """An object of one ``item`` range per state component of the plant (the arm's phi, dphi,
    l, dl; a missing one is 0); ``noise``: the value is a
    :class:`~dobjax.sampling.NoiseDistribution`, or None where every deviation is 0."""

    item: RangeOf
    noise: bool = False

    def parse(self, v, key, ctx):
        if not isinstance(v, dict):
            raise ConfigError(f"config key '{key}' must be an object")
        components = ctx.plant.components
        ranges = tuple(self.item.parse(v.get(k, 0.0), f"{key}.{k}", ctx)[1] for k in components)
        unknown = set(v) - set(components)
        if unknown:
            raise ConfigError(f"unknown config key '{key}.{sorted(unknown)[0]}'")
        if not self.noise:
            return v, ranges
        if all(r.low == 0.0 and r.high == 0.0 for r in ranges):
            return v, None
        return v, NoiseDistribution(ranges)

    def describe(self):
        return f"per state component: {self.item.describe()}"


@dataclass(frozen=True)
class Params(Check):
    """An object of one range per parameter of the plant: those its spec marks positive in
    ``[PHYSICAL_MIN, PHYSICAL_MAX]``, the others in ``[0, PHYSICAL_MAX]``."""

    def parse(self, v, key, ctx):
        if not isinstance(v, dict):
            raise ConfigError(f"config key '{key}' must be an object")
        spec = ctx.plant
        names = type(spec.nominal)._fields
        unknown = set(v) - set(names)
        if unknown:
            raise ConfigError(f"unknown config key '{key}.{sorted(unknown)[0]}'")
        out = []
        for f in names:
            if f not in v:
                raise ConfigError(f"config key '{key}.{f}' is missing")
            pos = f in spec.positive
            bounds = (PHYSICAL_MIN if pos else 0.0, PHYSICAL_MAX, _SIMULABLE)
            check = RangeOf(positive=pos, nonneg=not pos, within=bounds)
            out.append(check.parse(v[f], f"{key}.{f}", ctx)[1])
        return v, type(spec.nominal)(*out)

    def describe(self):
        return (
            f"one range per parameter of the plant, in [{PHYSICAL_MIN:g}, {PHYSICAL_MAX:g}] "
            f"(those the plant marks positive) or [0, {PHYSICAL_MAX:g}]"
        )


@dataclass(frozen=True)
class TaskReference(Check):
    """The task's reference: an object with a ``kind`` (:mod:`tuning.tasks`), its spec the
    domain value (None for the plant's sinusoid)."""

    def parse(self, v, key, ctx):
        return v, tasks.parse_reference(v, key, len(ctx.plant.axes), ConfigError)

    def describe(self):
        return (
            'object: `{"kind": "sinusoid"}` (the plant\'s), `"waypoints"` (`profile` `"min_jerk"`'
            ' or `"spline"`, `times` (K,), `positions` (K, n)) or `"samples"` (`file`, CSV or JSON)'
        )


@dataclass(frozen=True)
class TaskDisturbance(Check):
    """The task's disturbance terms: ``null``, one object with a ``kind`` or a list of them
    (:mod:`tuning.tasks`), added to the distribution's disturbance."""

    def parse(self, v, key, ctx):
        return v, tasks.parse_disturbance(v, key, len(ctx.plant.axes), ConfigError)

    def describe(self):
        return (
            'null, or an object or a list of objects: `{"kind": "steps", "times": (S,), "values": '
            '(S, n)}`, `"ramps"` (`start`, `end` (R,), `values` (R, n)) or `"samples"` (`file`)'
        )


def _noise_doc(what: str) -> str:
    return f"standard deviation of the noise on each measured state component, {what}"


def _per_axis(label: str) -> Callable[[int, str], str]:
    return (lambda i, a: f"w_{a}") if label == "w" else (lambda i, a: f"u{i + 1}")


@dataclass(frozen=True)
class SimulationConfig(Section):
    horizon: float = key(5.0, Number(positive=True), "simulated time of a rollout [s]")
    dt: float = key(
        None, Number(positive=True),
        "integration step (RK4) [s]; null: the controller's ("
        + ", ".join(f"{e.name} {e.dt:g}" for e in registry.CONTROLLERS.values()) + ")",
        fill=lambda ctx: ctx.values["controller"].dt,
    )  # fmt: skip
    checkpoint: bool | str = key(
        "auto", FlagOrChoice(CHECKPOINTS),
        "reverse-mode checkpoint policy of the rollout; \"auto\" picks by the batch's memory",
    )  # fmt: skip
    control_period: float | None = key(
        None, Nullable(Number(positive=True)),
        "sample period of the sampled-data controller (a whole number of steps dt, zero-order "
        "hold) [s]; null: the continuous-time controller",
    )  # fmt: skip
    control_delay: int = key(
        0, Among((0, 1), "periods"),
        "periods between a sample and the command it gives (needs control_period)",
    )  # fmt: skip
    discretisation: str = key(
        "euler", Choice(DISCRETISATIONS),
        "how the sampled-data controller's own state advances over a period: forward Euler, the "
        "zero-order-hold exact update of its linear part, or Tustin's (docs/deployment.md); "
        "without control_period it has no effect",
    )  # fmt: skip


@dataclass(frozen=True)
class ActuatorConfig(Section):
    limit: tuple[float, ...] | None = key(
        lambda spec: None if spec.input_limit is None else list(spec.input_limit),
        PerAxis(Number(positive=True), "one positive bound per input", _per_axis("u"), True),
        "actuator bound per input: the plant gets clip(u, -limit, limit); null: no limit; a "
        "URDF robot's default: its joints' effort limits [N m or N]",
    )
    anti_windup: bool = key(
        True, Flag(), "the DOB's observer is driven by the applied input (docs/deployment.md)"
    )

    def observer_limit(self) -> tuple[float, ...] | None:
        """The input limit the controller's anti-windup reads: the actuator's, unless
        ``anti_windup`` is false (then None, as without a limit)."""
        if self.limit is None or not self.anti_windup:
            return None
        return tuple(float(v) for v in self.limit)


def _weight(doc: str):
    return key(0.0, Number(nonneg=True, within=(0.0, WEIGHT_MAX, _OVERFLOW)), doc)


@dataclass(frozen=True)
class ObjectiveConfig(Section):
    error_weights: tuple[float, ...] = key(
        lambda spec: list(spec.error_weights),
        PerAxis(
            Number(nonneg=True, within=(0.0, WEIGHT_MAX, _OVERFLOW)), "one weight per axis",
            _per_axis("w"),
        ),
        "weight of each axis's squared tracking error in the cost (from the plant)",
    )  # fmt: skip
    control_weight: float = _weight("weight of the squared control input in the cost")
    smoothness_weight: float = _weight("weight of the control's squared rate of change")
    aggregate: str = key(
        "mean", Choice(AGGREGATES), "how the batch's costs combine: mean, CVaR or worst case"
    )
    cvar_alpha: float = key(
        0.9, Number(nonneg=True, below=1.0), "the CVaR's level: the mean of the worst 1 - alpha"
    )
    divergence_penalty: float = key(
        10.0,
        Number(nonneg=True, within=(0.0, WEIGHT_MAX, _OVERFLOW)),
        "cost added for a diverged rollout",
    )


@dataclass(frozen=True)
class TrainingConfig(Section):
    batch: int = key(16, Number(positive=True, whole=True), "training scenarios of the cost")
    heldout_batch: int = key(
        64, Number(positive=True, whole=True), "held-out scenarios the result is measured on"
    )
    measurement_noise: Mapping[str, RangeSpec] = key(
        lambda spec: dict.fromkeys(spec.components, 0.0),
        PerComponent(RangeOf(nonneg=True), noise=True),
        _noise_doc("for the training and held-out batches (drawn once from the seed)"),
    )
    continuation: bool = key(
        False, Flag(got=True),
        "tune the ideal loop first (no period, delay, limit or noise), then this one from it",
    )  # fmt: skip
    worst_case_rounds: int = key(
        0, Number(nonneg=True, whole=True, limit=(100, "each round is a whole tune")),
        "robust rounds: add the worst cases found for the tuned gains to the batch, tune again",
    )  # fmt: skip
    worst_cases: int = key(
        4, Number(positive=True, whole=True, limit=(1024, "one ascent each, in one batch")),
        "worst cases each robust round searches for and adds (from the costliest scenarios; "
        "with a goal of one scenario, from the goal pool's worst violators)",
    )  # fmt: skip
    starts: int = key(
        1, Number(positive=True, whole=True, limit=(256, "run as one batch of rollouts")),
        "starting points: the start (with goals, the composition of each axis's best design), "
        "then the next best candidates (L-BFGS runs them as one batch)",
    )  # fmt: skip
    start_spread: float = key(
        1.4, Number(positive=True, within=(0.0, SPREAD_MAX, SPREAD)),
        "half-width of the log box of training.starts in each free variable (1.4: a factor 4)",
    )  # fmt: skip
    goal_continuation: bool = key(
        True, Flag(),
        "with goals: tune without them first; that optimum is a candidate design of every axis "
        "and the others' base",
    )  # fmt: skip
    goal_rounds: int = key(
        3, Number(nonneg=True, whole=True, limit=(100, "each round is a tune")),
        "with chance or mean goals: rounds that measure them on the goal pool and tune again",
    )  # fmt: skip
    goal_scenarios: int = key(
        1024, Number(positive=True, whole=True),
        "the goal pool of the goal rounds: fresh scenarios of the training seed's own stream",
    )  # fmt: skip
    goal_iterations: int = key(
        30, Number(positive=True, whole=True, limit=(MAX_ITERATIONS, "a row per step")),
        "most iterations (L-BFGS) or steps of each goal round's tune",
    )  # fmt: skip


@dataclass(frozen=True)
class OptimizerConfig(Section):
    """The method, the budget of Adam and CMA-ES (``steps``), and Adam's settings."""

    method: str = key(
        methods.DEFAULT, Choice(METHODS),
        "the tuner: " + "; ".join(f"{n}: {s.doc}" for n, s in methods.SPECS.items()),
    )  # fmt: skip
    steps: int = key(
        150,
        Number(nonneg=True, whole=True, limit=(MAX_ITERATIONS, "the history keeps a row per step")),
        "budget of Adam (steps) and CMA-ES (in Adam steps x batch)",
    )
    learning_rate: float = key(0.3, Number(positive=True), "Adam's peak learning rate")
    schedule: str = key("cosine", Choice(SCHEDULES), "Adam's learning-rate schedule")
    warmup_steps: int = key(10, Number(nonneg=True, whole=True), "Adam's linear warm-up steps")
    clip_norm: float = key(1.0, Number(positive=True), "Adam's gradient-norm clip")
    checkpoint_every: int = key(
        10, Number(positive=True, whole=True), "steps between checkpoints of the tuner's state"
    )


@dataclass(frozen=True)
class ConstraintsConfig(Section):
    max_pole: float = key(
        200.0, Number(positive=True),
        "no design pole faster [1/s]; simulation.dt (and control_period) must resolve it",
    )  # fmt: skip
    min_margin: float = key(
        0.05, Number(nonneg=True), "least margin of the correction gain's Eq. (5)"
    )
    barrier: float = key(
        0.01,
        Number(nonneg=True, within=(0.0, WEIGHT_MAX, _OVERFLOW)),
        "weight of Adam's log-barrier on the constraints",
    )


def _from_distribution(name: str):
    return lambda spec: spec.distribution[name]


_SIM = (-PHYSICAL_MAX, PHYSICAL_MAX, _SIMULABLE)


@dataclass(frozen=True)
class TaskJitterConfig(Section):
    """The jitter of the task (docs/tasks.md); its domain value is a
    :class:`~dobjax.sampling.TaskJitter` without the waypoints (:func:`tuning.config.distribution`
    adds the task's)."""

    waypoint_time: RangeSpec = key(
        0.0, RangeOf(within=_SIM), "added to each waypoint's time but the first [s]"
    )
    waypoint_position: RangeSpec = key(
        0.0, RangeOf(within=_SIM), "added to each waypoint's position, each axis"
    )
    step_time: RangeSpec = key(0.0, RangeOf(within=_SIM), "added to each step's time [s]")
    step_value_scale: RangeSpec = key(
        1.0, RangeOf(within=_SIM), "factor on each step's value, each axis"
    )

    @classmethod
    def domain(cls, values, prefix, ctx) -> TaskJitter:
        return TaskJitter(**{f.name: values[prefix + f.name] for f in fields(cls)})


@dataclass(frozen=True)
class DistributionConfig(Section):
    """The scenario distribution as written; its domain value (:func:`tuning.config.distribution`)
    is the :class:`~dobjax.sampling.ScenarioDistribution` centred on the plant's scenario."""

    params: Mapping[str, RangeSpec] = key(
        _from_distribution("params"), Params(),
        "range of each parameter of the plant; a URDF robot's: each body's mass m1..mn [kg] "
        "(20% either side of the file's), each joint's damping f1..fn (the same), a payload "
        "[kg] on the last body (0 to half its mass) (docs/urdf.md)",
    )  # fmt: skip
    amplitude_scale: RangeSpec = key(
        _from_distribution("amplitude_scale"), RangeOf(nonneg=True, within=_SIM),
        "factor on each disturbance harmonic's amplitude",
    )  # fmt: skip
    frequency_scale: RangeSpec = key(
        _from_distribution("frequency_scale"),
        RangeOf(positive=True, within=(PHYSICAL_MIN, PHYSICAL_MAX, _SIMULABLE)),
        "factor on each disturbance harmonic's frequency",
    )
    phase: RangeSpec = key(
        _from_distribution("phase"), RangeOf(within=_SIM), "phase of each harmonic [rad]"
    )
    bias: RangeSpec = key(
        _from_distribution("bias"), RangeOf(within=_SIM), "constant disturbance per axis"
    )
    initial_offset: Mapping[str, RangeSpec] = key(
        lambda spec: dict.fromkeys(spec.components, 0.0),
        PerComponent(RangeOf(within=_SIM)),
        "offset of each state component from the reference's start",
    )
    task: TaskJitterConfig = section(TaskJitterConfig, "the jitter of the task (docs/tasks.md)")

    @classmethod
    def domain(cls, values, prefix, ctx) -> ScenarioDistribution:
        """The distribution with ``centre=None``: :func:`tuning.config.distribution` puts the
        plant's scenario there at each call (its arrays take the precision of the moment)."""
        v = {f.name: values[prefix + f.name] for f in fields(cls)}
        return ScenarioDistribution(centre=None, **v)


@dataclass(frozen=True)
class TaskConfig(Section):
    """The task (docs/tasks.md): what the arm must track and what disturbs it besides the
    distribution's disturbance."""

    reference: Mapping[str, Any] = key(
        {"kind": "sinusoid"}, TaskReference(),
        "the reference; a task's replaces the plant's sinusoid",
    )  # fmt: skip
    disturbance: Any = key(
        None, TaskDisturbance(), "disturbance terms added to the distribution's (null: none)"
    )


@dataclass(frozen=True)
class EvaluationConfig(Section):
    scenarios: int = key(1024, Number(positive=True, whole=True), "scenarios of dobjax evaluate")
    seed: int = key(
        0, Number(nonneg=True, whole=True), "seed of the evaluation's scenarios (below 2**31 - 1)"
    )
    chunk: int | None = key(
        None, Nullable(Number(positive=True, whole=True)),
        "scenarios per compiled batch; null: derived from memory_budget_mib",
    )  # fmt: skip
    memory_budget_mib: float = key(
        1024, Number(positive=True), "memory per device for one chunk [MiB]"
    )
    include_paper: bool = key(True, Flag(got=False), "evaluate the paper's gains too")
    confidence: float = key(
        0.999, Number(positive=True, below=1.0),
        "confidence of the bound on the failure rate (one-sided Clopper-Pearson)",
    )  # fmt: skip
    measurement_noise: Mapping[str, RangeSpec] = key(
        lambda spec: dict.fromkeys(spec.components, 0.0),
        PerComponent(RangeOf(nonneg=True, within=(0.0, PHYSICAL_MAX, _SIMULABLE)), noise=True),
        _noise_doc("for dobjax evaluate"),
    )


@dataclass(frozen=True)
class CertificateConfig(Section):
    """The certificate of the goals (docs/requirements.md#certificate): fresh scenarios of a seed
    of their own, drawn as ``dobjax evaluate`` draws its own (so ``dobjax evaluate --seed``
    rechecks it)."""

    scenarios: int = key(
        2000, Number(positive=True, whole=True), "fresh scenarios of the certificate"
    )
    confidence: float = key(
        0.999, Number(positive=True, below=1.0),
        "confidence of the Clopper-Pearson bound on a goal's violation probability",
    )  # fmt: skip
    seed: int = key(
        None, Number(nonneg=True, whole=True),
        "seed of the certificate's scenarios, not the training or held-out seed; null: seed + 2 "
        "(seed - 1 when that would reach 2**31 - 1)",
        fill=lambda ctx: _certificate_seed(ctx.values["seed"]),
    )  # fmt: skip


def _certificate_seed(seed: int) -> int:
    """The certificate's default seed: ``seed + 2`` (the training batch takes ``seed``, the
    held-out one ``seed + 1``), ``seed - 1`` where that would pass the seeds' limit of
    ``2**31 - 1`` (a seed beyond the limit is left for its own check, which names ``seed``)."""
    limit = 2**31 - 1
    if seed + 2 < limit or seed >= limit:
        return min(seed + 2, MAX_INT)
    return seed - 1


def _method_sections(cls):
    """``cls`` with the methods' own sections (:attr:`tuning.methods.spec.Spec.settings`) after
    ``optimizer``, in the registry's order: each method declares its section, the schema
    collects them."""
    annotations = {}
    for name, kind in inspect.get_annotations(cls).items():
        annotations[name] = kind
        if name == "optimizer":
            for spec in methods.SPECS.values():
                if spec.settings is not None:
                    annotations[spec.section] = spec.settings.__name__
                    setattr(cls, spec.section, section(spec.settings, spec.section_doc))
    cls.__annotations__ = annotations
    return cls


@dataclass(frozen=True)
@_method_sections
class Config(Section):
    """A validated job configuration (:func:`tuning.config.load`)."""

    plant: str | Mapping[str, str] = key(
        "arm", PlantChoice(names=plants.names, lookup=plants.get),
        "the plant (tuning.plants), or a robot from a URDF file (a path from the current folder)",
    )  # fmt: skip
    controller: str = key(
        "dob", Choice(names=lambda: registry.NAMES, lookup=registry.get),
        "the controller (tuning.registry)",
    )  # fmt: skip
    seed: int = key(0, Number(nonneg=True, whole=True), "seed of the tuning job (below 2**31 - 1)")
    goals: tuple = key(
        [], GoalList(),
        "hard limits the tuned gains must meet on the training batch (docs/requirements.md)",
    )  # fmt: skip
    simulation: SimulationConfig = section(SimulationConfig, "the rollout")
    actuator: ActuatorConfig = section(ActuatorConfig, "the actuator")
    objective: ObjectiveConfig = section(ObjectiveConfig, "the tuning cost")
    training: TrainingConfig = section(TrainingConfig, "the batches of dobjax tune")
    certificate: CertificateConfig = section(
        CertificateConfig, "the goals' certificate on fresh scenarios"
    )
    optimizer: OptimizerConfig = section(OptimizerConfig, "the method, and Adam's settings")
    constraints: ConstraintsConfig = section(ConstraintsConfig, "the tuner's constraints")
    distribution: DistributionConfig = section(DistributionConfig, "the scenario distribution")
    task: TaskConfig = section(TaskConfig, "the task: reference and disturbance terms")
    evaluation: EvaluationConfig = section(EvaluationConfig, "dobjax evaluate")

    def __getstate__(self) -> dict[str, Any]:
        """Pickled without :attr:`parsed` (it holds functions), which is parsed again on use."""
        state = dict(vars(self))
        state.pop("parsed", None)
        return state

    @functools.cached_property
    def parsed(self) -> Mapping[str, Any]:
        """Every key's domain value by dotted key (``"distribution"``,
        ``"training.measurement_noise"``, ``"plant"``, ...): set by :func:`parse`, or parsed
        here on first use for a config built otherwise (:meth:`from_dict`,
        ``dataclasses.replace``)."""
        return walk(self.to_dict())


# ----------------------------------------------------------------------------- the walker


def walk(d: dict, cls: type[Section] = Config, prefix: str = "", ctx=None) -> FrozenDict:
    """Checks a merged JSON config (or section) against the declarations, in their order;
    writes whole numbers back as ints and fills what ``null`` stands for, in place. Returns
    the domain value of every key and of every section that has one, by dotted key."""
    ctx = Context() if ctx is None else ctx
    names = [f.name for f in fields(cls)]
    unknown = set(d) - set(names)
    if unknown:
        raise ConfigError(f"unknown config key '{prefix}{sorted(unknown)[0]}'")
    for f in fields(cls):
        path = prefix + f.name
        if f.name not in d:
            raise ConfigError(f"config key '{path}' is missing")
        sub = f.metadata.get(_SECTION)
        if sub is not None:
            if not isinstance(d[f.name], dict):
                raise ConfigError(f"config key '{path}' must be an object")
            walk(d[f.name], sub, path + ".", ctx)
            dom = sub.domain(ctx.values, path + ".", ctx)
            if dom is not None:
                ctx.values[path] = dom
            continue
        k: Key = f.metadata[_KEY]
        v = d[f.name]
        if v is None and k.fill is not None:
            v = k.fill(ctx)
        d[f.name], ctx.values[path] = k.check.parse(v, path, ctx)
    return FrozenDict(ctx.values)


def parse(d: dict) -> Config:
    """The :class:`Config` of a merged JSON config, checked key by key (:func:`walk`, which
    completes ``d`` in place), its :attr:`Config.parsed` set from the same walk."""
    values = walk(d)
    cfg = Config.from_dict(d)
    vars(cfg)["parsed"] = values  # the cached_property's slot: parsed once
    return cfg


def declarations(cls: type[Section] = Config, prefix: str = "") -> Iterator[tuple[str, Key]]:
    """``(dotted key, Key)`` of every key, in order."""
    for f in fields(cls):
        sub = f.metadata.get(_SECTION)
        if sub is not None:
            yield from declarations(sub, prefix + f.name + ".")
        else:
            yield prefix + f.name, f.metadata[_KEY]


def declaration(path: str) -> Key:
    """The :class:`Key` of a dotted key (``KeyError`` if none)."""
    return dict(declarations())[path]


def defaults(plant: str = "arm") -> dict[str, Any]:
    """The defaults' JSON form for the plant of that name (``ValueError`` if unknown)."""
    spec = plants.get(plant)

    def build(cls):
        out = {}
        for f in fields(cls):
            sub = f.metadata.get(_SECTION)
            out[f.name] = build(sub) if sub is not None else f.metadata[_KEY].default_for(spec)
        return out

    cfg = build(Config)
    cfg["plant"] = plant
    return cfg


# ----------------------------------------------------------------------------- the table


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def markdown() -> str:
    """``docs/config.md``: every key with its default, type and range, and description."""
    lines = [
        "# Configuration keys",
        "",
        "<!-- Generated from the declarations of tuning/schema.py by "
        "`python -m tuning.schema --markdown > docs/config.md`; edit those, not this file. -->",
        "",
        "A config file is a JSON object merged over these defaults (`dobjax config` prints the",
        "effective one). A range is a number (fixed), `[low, high]` (uniform) or",
        '`{"low": .., "high": .., "log": true}` (log-uniform). Keys marked *plant* take their',
        "default from the plant (`tuning/plants.py`); the defaults shown are the arm's, then the",
        "two-link arm's where they differ.",
        "",
        "Besides each key's own check, `tuning.config` checks the keys together: the controller",
        "exists for the plant; `simulation.horizon` is a whole number of steps `dt`, within",
        "`tuning.limits.MAX_STEPS`; `constraints.max_pole * simulation.dt <= "
        f"{MAX_POLE_STEP:g}`; `control_period` is a",
        "whole number of steps with `constraints.max_pole * simulation.control_period <= "
        f"{MAX_POLE_PERIOD:g}`, and",
        "`control_delay` 1 needs it; the plant's own checks (the arm's initial length); the",
        "sizes of `tuning.limits` (docs/validation.md); a goal on `saturated_fraction` needs",
        "`actuator.limit`.",
        "",
    ]
    first = declaration("plant").default
    base = defaults(first)
    others = [(p, defaults(p)) for p in plants.names() if p != first]

    def at(d, path):
        for part in path.split("."):
            d = d[part]
        return d

    current = None
    for path, k in declarations():
        head = path.rpartition(".")[0]
        if head != current:
            title = f"`{head}`: {_section_doc(head)}" if head else "Top level"
            lines += ["", f"## {title}", "", "| key | default | type | description |"]
            lines.append("|---|---|---|---|")
            current = head
        default = f"`{json.dumps(at(base, path))}`"
        if callable(k.default):
            default += "".join(f"; {p}: `{json.dumps(at(d, path))}`" for p, d in others
                               if at(d, path) != at(base, path))  # fmt: skip
            default = f"*plant* {default}"
        lines.append(
            f"| `{path}` | {_cell(default)} | {_cell(k.check.describe())} | {_cell(k.doc)} |"
        )
    return "\n".join(lines + _urdf_rows()) + "\n"


def _urdf_rows() -> list[str]:
    """The keys of ``"plant": {"urdf": ...}`` (:data:`tuning.urdf.PLANT_KEYS`), a table of their
    own: ``dobjax config`` shows each resolved."""
    from tuning import urdf

    lines = [
        "",
        '## `plant` as `{"urdf": ...}`: a robot from a URDF file (docs/urdf.md, docs/robots.md)',
        "",
        "`dobjax config` shows every key with its default resolved from the file.",
        "",
        "| key | default | type | description |",
        "|---|---|---|---|",
    ]
    for name, default, kind, doc in urdf.PLANT_KEYS:
        lines.append(f"| `plant.{name}` | {_cell(default)} | {_cell(kind)} | {_cell(doc)} |")
    return lines


def _section_doc(name: str) -> str:
    cls, doc = Config, ""
    for part in name.split("."):
        f = next(f for f in fields(cls) if f.name == part)
        cls, doc = f.metadata[_SECTION], f.metadata[_DOC]
    return doc


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv != ["--markdown"]:
        print("usage: python -m tuning.schema --markdown", file=sys.stderr)
        return 2
    sys.stdout.write(markdown())
    return 0


if __name__ == "__main__":
    sys.exit(main())
