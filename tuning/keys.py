"""How a config key is declared and checked: the machinery of :mod:`tuning.schema`.

A section of the config is a frozen dataclass (:class:`Section`) whose fields are declared by
:func:`key` (a :class:`Key`: its default, its :class:`Check` and its one-line description) or
:func:`section`. The checks here know nothing of plants, tasks or methods; those that do are
:mod:`tuning.schema`'s. A method (:mod:`tuning.methods`) declares its own section with these, and
the schema collects it.
"""

from __future__ import annotations

import copy
import json
import math
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field, fields, is_dataclass
from typing import TYPE_CHECKING, Any, TypeVar

from tuning.errors import UserError

if TYPE_CHECKING:
    from tuning.plantspec import PlantSpec


class ConfigError(UserError, ValueError):
    """An invalid configuration; the message names the key."""


#: The largest integer a config takes (a JSON integer beyond it does not fit a float64 exactly).
MAX_INT = 2**53


#: The largest CMA-ES sigma0 and L-BFGS start_spread: a standard deviation in the unconstrained
#: (logarithmic) variables; e^100 is beyond any gain.
SPREAD_MAX = 100.0
#: Optimiser budgets (steps, iterations): the history keeps one row per step.
MAX_ITERATIONS = 10**6
SPREAD = "a standard deviation of the logarithmic gains; e^100 is beyond any gain"

# ----------------------------------------------------------------------------- frozen JSON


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


def show(v, limit: int = 60) -> str:
    """A value in an error message: its JSON, cut to ``limit`` characters."""
    try:
        text = json.dumps(v)
    except (ValueError, TypeError, RecursionError):
        text = repr(v)
    return text if len(text) <= limit else text[: limit - 3] + "..."


# ----------------------------------------------------------------------------- checks


class Context:
    """What the walk knows so far: the parsed value of every key walked, by dotted key (the
    plant's :class:`~tuning.PlantSpec` under ``"plant"``, the controller's
    :class:`~tuning.registry.Entry` under ``"controller"``)."""

    def __init__(self) -> None:
        self.values: dict[str, Any] = {}

    @property
    def plant(self) -> PlantSpec:
        return self.values["plant"]


class Check:
    """How one key's JSON value is checked: :meth:`parse` returns ``(json, value)``, the JSON
    form to record (whole numbers as ints) and the domain value; :meth:`describe` is its type
    and range for the table of keys."""

    def parse(self, v, key: str, ctx: Context) -> tuple[Any, Any]:
        raise NotImplementedError

    def describe(self) -> str:
        raise NotImplementedError


def number(v, key: str, *, positive=False, nonneg=False, integer=False) -> float:
    """A JSON number (not a boolean), finite, whole where ``integer``; errors name the key."""
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ConfigError(f"config key '{key}' must be a number, got {show(v)}")
    if isinstance(v, int) and abs(v) > MAX_INT:
        raise ConfigError(f"config key '{key}' is too large, got {show(v)}")
    if not math.isfinite(v):
        raise ConfigError(f"config key '{key}' must be finite, got {v}")
    if integer and int(v) != v:
        raise ConfigError(f"config key '{key}' must be a whole number, got {v}")
    if positive and not v > 0:
        raise ConfigError(f"config key '{key}' must be positive, got {v}")
    if nonneg and v < 0:
        raise ConfigError(f"config key '{key}' must not be negative, got {v}")
    return int(v) if integer else float(v)


def within(v: float, key: str, bounds: tuple[float, float, str] | None) -> None:
    """``low <= v <= high`` of ``bounds = (low, high, why)``, if any."""
    if bounds is not None and not bounds[0] <= v <= bounds[1]:
        low, high, why = bounds
        raise ConfigError(f"config key '{key}' = {v:g} is outside [{low:g}, {high:g}]: {why}")


def _bounds(positive: bool, nonneg: bool, bounds: tuple | None) -> str:
    """The range of a number in words, for the table of keys."""
    low, high = (None, None) if bounds is None else bounds[:2]
    if positive and (low is None or low <= 0):
        return " > 0" + ("" if high is None else f", at most {high:g}")
    if nonneg and (low is None or low < 0):
        return " >= 0" if high is None else f" in [0, {high:g}]"
    return "" if low is None else f" in [{low:g}, {high:g}]"


@dataclass(frozen=True)
class Number(Check):
    """A number; ``whole``: a whole number, recorded as an int (JSON's ``16.0`` is ``16``).
    ``at_least``, ``below``: bounds of their own message; ``within``: ``(low, high, why)``, the
    range a rollout can simulate; ``limit``: ``(high, why)``, a size's limit."""

    positive: bool = False
    nonneg: bool = False
    whole: bool = False
    at_least: int | None = None
    below: float | None = None
    within: tuple[float, float, str] | None = None
    limit: tuple[float, str] | None = None

    def parse(self, v, key, ctx):
        x = number(v, key, positive=self.positive, nonneg=self.nonneg, integer=self.whole)
        if self.at_least is not None and x < self.at_least:
            raise ConfigError(f"config key '{key}' must be at least {self.at_least}, got {x}")
        if self.below is not None and not x < self.below:
            raise ConfigError(
                f"config key '{key}' must be in [{0 if self.nonneg else '-inf'}, {self.below:g})"
                f", got {x}"
            )
        if self.limit is not None and x > self.limit[0]:
            raise ConfigError(
                f"config key '{key}' = {x:g} is beyond the limit of {self.limit[0]:g} "
                f"({self.limit[1]})"
            )
        within(v, key, self.within)
        return (x if self.whole else v), x

    def describe(self):
        text = "whole number" if self.whole else "number"
        text += _bounds(self.positive, self.nonneg, self.within)
        if self.at_least is not None:
            text += f", at least {self.at_least}"
        if self.below is not None:
            text += f", below {self.below:g}"
        if self.limit is not None:
            text += f", at most {self.limit[0]:g}"
        return text


@dataclass(frozen=True)
class Nullable(Check):
    """``null``, or what ``inner`` takes."""

    inner: Check

    def parse(self, v, key, ctx):
        return (None, None) if v is None else self.inner.parse(v, key, ctx)

    def describe(self):
        return f"null or {self.inner.describe()}"


@dataclass(frozen=True)
class Choice(Check):
    """One of ``options`` (or of ``names()``, for the plants and controllers known at the time);
    ``lookup`` gives the domain value of a name."""

    options: tuple = ()
    names: Callable[[], tuple] | None = None
    lookup: Callable[[str], Any] | None = None

    def choices(self) -> tuple:
        return self.names() if self.names is not None else self.options

    def parse(self, v, key, ctx):
        options = self.choices()
        if not isinstance(v, str | bool | int | float | type(None)) or v not in options:
            raise ConfigError(f"config key '{key}' must be one of {list(options)}, got {show(v)}")
        return v, (v if self.lookup is None else self.lookup(v))

    def describe(self):
        return "one of " + ", ".join(f"`{json.dumps(o)}`" for o in self.choices())


@dataclass(frozen=True)
class Flag(Check):
    """``true`` or ``false`` (``got``: the message shows the value)."""

    got: bool = True

    def parse(self, v, key, ctx):
        if not isinstance(v, bool):
            tail = f", got {show(v)}" if self.got else ""
            raise ConfigError(f"config key '{key}' must be true or false{tail}")
        return v, v

    def describe(self):
        return "true or false"


@dataclass(frozen=True)
class FlagOrChoice(Check):
    """``true``, ``false`` or one of ``options`` (the reverse-mode policy)."""

    options: tuple

    def parse(self, v, key, ctx):
        if not (isinstance(v, bool) or (isinstance(v, str) and v in self.options)):
            raise ConfigError(
                f"config key '{key}' must be true, false, "
                + ", ".join(json.dumps(c) for c in self.options) + f", got {show(v)}"
            )  # fmt: skip
        return v, v

    def describe(self):
        return "true, false or one of " + ", ".join(f"`{json.dumps(o)}`" for o in self.options)


@dataclass(frozen=True)
class Among(Check):
    """One of a few whole numbers, in ``unit``."""

    values: tuple[int, ...]
    unit: str

    def parse(self, v, key, ctx):
        if isinstance(v, bool) or v not in self.values:
            raise ConfigError(
                f"config key '{key}' must be {' or '.join(map(str, self.values))} ({self.unit}), "
                f"got {json.dumps(v)}"
            )
        return v, int(v)

    def describe(self):
        return " or ".join(map(str, self.values)) + f" ({self.unit})"


# ----------------------------------------------------------------------------- declarations


@dataclass(frozen=True)
class Key:
    """One config key: its ``default`` (a JSON value, or a function of the
    :class:`~tuning.PlantSpec` for the keys that depend on the plant), its ``check``,
    its one-line description, and ``fill``, the value a ``null`` stands for (a function of the
    walk's :class:`Context`)."""

    default: Any
    check: Check
    doc: str
    fill: Callable[[Context], Any] | None = None

    def default_for(self, spec: PlantSpec) -> Any:
        d = self.default(spec) if callable(self.default) else self.default
        return copy.deepcopy(d)


_KEY, _SECTION, _DOC = "key", "section", "doc"


def key(default, check: Check, doc: str, *, fill=None):
    """A field declared as a config key (:class:`Key`)."""
    return field(metadata={_KEY: Key(default, check, doc, fill)})


def section(cls: type[Section], doc: str):
    """A field holding a section of the config."""
    return field(metadata={_SECTION: cls, _DOC: doc})


S = TypeVar("S", bound="Section")


@dataclass(frozen=True)
class Section:
    """A section of the config; its fields are the section's JSON keys, in their order, each
    declared by :func:`key` or :func:`section`."""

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
        return cls(**{f.name: _build(f, d[f.name]) for f in fields(cls)})

    def to_dict(self) -> dict[str, Any]:
        """The section's JSON form."""
        return to_json(self)

    @classmethod
    def domain(cls, values: Mapping[str, Any], prefix: str, ctx: Context) -> Any:
        """The section's domain value from its fields' (None: the section has none)."""
        return None


def _build(f, value):
    sub = f.metadata.get(_SECTION)
    return sub.from_dict(value) if sub is not None else freeze(value)
