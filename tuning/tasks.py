"""The config's task (docs/tasks.md): its reference and disturbance read, checked and built.

The ``"task"`` section's JSON is parsed here into plain specs (:class:`Waypoints`,
:class:`Samples`, :class:`StepsSpec`, :class:`RampsSpec`, :class:`TraceSpec`), sample files
(CSV or JSON) read at this edge, every problem one line in the error class the caller gives
(the config's :class:`~tuning.schema.ConfigError`). :func:`apply` puts a task on a scenario
(the distribution's centre) as :mod:`dobjax.scenario`'s pytrees, :func:`end_time` is the last
instant the task defines (the horizon must reach it).

A sample file holds ``t`` then one column per axis: CSV rows ``t, v1, ..., vn`` (a first line
that is not numbers is a header), or JSON ``{"times": [...], "values": [[v1, ..., vn], ...]}``.
A relative path is read from the current folder.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

#: The fewest samples a sample file may hold.
MIN_SAMPLES = 4

REFERENCE_KINDS = ("sinusoid", "waypoints", "samples")
DISTURBANCE_KINDS = ("steps", "ramps", "samples")


class Waypoints(NamedTuple):
    times: tuple[float, ...]
    positions: tuple[tuple[float, ...], ...]
    profile: str


class Samples(NamedTuple):
    """A recorded reference read from ``file``."""

    file: str
    times: tuple[float, ...]
    values: tuple[tuple[float, ...], ...]


class StepsSpec(NamedTuple):
    times: tuple[float, ...]
    values: tuple[tuple[float, ...], ...]


class RampsSpec(NamedTuple):
    start: tuple[float, ...]
    end: tuple[float, ...]
    values: tuple[tuple[float, ...], ...]


class TraceSpec(NamedTuple):
    """A disturbance trace read from ``file``."""

    file: str
    times: tuple[float, ...]
    values: tuple[tuple[float, ...], ...]


def _show(v) -> str:
    text = json.dumps(v) if isinstance(v, list | dict | str | int | float) else repr(v)
    return text if len(text) <= 60 else text[:57] + "..."


def _object(v, key: str, kinds: tuple, allowed: dict, error) -> tuple[str, dict]:
    if not isinstance(v, dict):
        raise error(f"config key '{key}' must be an object with a 'kind', got {_show(v)}")
    kind = v.get("kind")
    if kind not in kinds:
        raise error(f"config key '{key}.kind' must be one of {list(kinds)}, got {_show(kind)}")
    unknown = set(v) - {"kind", *allowed[kind]}
    if unknown:
        raise error(f"unknown config key '{key}.{sorted(unknown)[0]}' (for kind {kind!r})")
    missing = [k for k in allowed[kind] if k not in v]
    if missing:
        raise error(f"config key '{key}.{missing[0]}' is missing (for kind {kind!r})")
    return kind, v


def _numbers(v, key: str, error) -> tuple[float, ...]:
    if not isinstance(v, list) or not v:
        raise error(f"config key '{key}' must be a non-empty list of numbers, got {_show(v)}")
    out = []
    for i, x in enumerate(v):
        if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x):
            raise error(f"config key '{key}[{i}]' must be a finite number, got {_show(x)}")
        out.append(float(x))
    return tuple(out)


def _rows(v, key: str, n: int, count: int, error) -> tuple[tuple[float, ...], ...]:
    """``count`` rows of ``n`` numbers (one per axis of the plant)."""
    if not isinstance(v, list) or len(v) != count:
        raise error(
            f"config key '{key}' must be a list of {count} rows (one per time), got {_show(v)}"
        )
    rows = []
    for i, row in enumerate(v):
        if not isinstance(row, list) or len(row) != n:
            raise error(
                f"config key '{key}[{i}]' must have one value per axis of the plant ({n}), "
                f"got {_show(row)}"
            )
        rows.append(_numbers(row, f"{key}[{i}]", error))
    return tuple(rows)


def _increasing(times, key: str, error) -> None:
    for i in range(1, len(times)):
        if not times[i] > times[i - 1]:
            raise error(
                f"config key '{key}' must increase, but {key}[{i}] = {times[i]:g} follows "
                f"{times[i - 1]:g}"
            )


def read_samples(path: str, key: str, n: int, error) -> tuple[tuple, tuple]:
    """``(times, values)`` of a sample file (module docstring): ``n`` values per row, at least
    :data:`MIN_SAMPLES` rows, finite, times increasing; one-line errors naming ``key``."""
    if not isinstance(path, str) or not path:
        raise error(f"config key '{key}' must be the path of a CSV or JSON file, got {_show(path)}")
    where = f"sample file {path!r} (config key '{key}')"
    p = Path(path)
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise error(f"{where} cannot be read: {e.strerror or e}") from None
    if p.suffix.lower() == ".json":
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as e:
            raise error(f"{where} is not valid JSON: {e.msg} at line {e.lineno}") from None
        if not isinstance(doc, dict) or set(doc) != {"times", "values"}:
            raise error(f'{where} must be a JSON object {{"times": [...], "values": [[...], ...]}}')
        times, values = doc["times"], doc["values"]
        if not isinstance(times, list) or not isinstance(values, list) or len(times) != len(values):
            raise error(f"{where}: 'times' and 'values' must be lists of the same length")
        try:
            t = np.asarray(times, dtype=float)
            v = np.asarray(values, dtype=float)
        except (TypeError, ValueError):
            raise error(f"{where}: 'times' must be numbers and 'values' rows of numbers") from None
        if v.ndim != 2 or v.shape[1] != n:
            raise error(f"{where}: each row of 'values' must have {n} values, one per axis")
    else:
        rows = []
        for i, line in enumerate(text.splitlines()):
            if not line.strip():
                continue
            cells = [c.strip() for c in line.split(",")]
            try:
                row = [float(c) for c in cells]
            except ValueError:
                if not rows and i == 0:
                    continue  # a header
                raise error(
                    f"{where}: line {i + 1} is not numbers: {line.strip()[:40]!r}"
                ) from None
            if len(row) != n + 1:
                raise error(
                    f"{where}: line {i + 1} has {len(row)} columns, expected {n + 1} (t and one "
                    "per axis of the plant)"
                )
            rows.append(row)
        if not rows:
            raise error(f"{where} holds no samples")
        a = np.asarray(rows, dtype=float)
        t, v = a[:, 0], a[:, 1:]
    if t.shape[0] < MIN_SAMPLES:
        raise error(f"{where} has {t.shape[0]} samples, too few: at least {MIN_SAMPLES}")
    bad = ~np.isfinite(t) | ~np.all(np.isfinite(v), axis=1)
    if bad.any():
        raise error(f"{where}: sample {int(np.argmax(bad))} has a NaN or infinite value")
    steps = np.diff(t)
    if not np.all(steps > 0):
        i = int(np.argmax(~(steps > 0))) + 1
        raise error(
            f"{where}: times must increase, but sample {i} (t = {t[i]:g}) follows t = {t[i - 1]:g}"
        )
    return tuple(map(float, t)), tuple(tuple(map(float, r)) for r in v)


_REFERENCE_KEYS = {
    "sinusoid": (),
    "waypoints": ("profile", "times", "positions"),
    "samples": ("file",),
}
_DISTURBANCE_KEYS = {
    "steps": ("times", "values"),
    "ramps": ("start", "end", "values"),
    "samples": ("file",),
}


def parse_reference(v, key: str, n: int, error) -> Waypoints | Samples | None:
    """The task's reference (None: the plant's sinusoid)."""
    if isinstance(v, dict) and v.get("kind") == "waypoints" and "profile" not in v:
        v = {**v, "profile": "min_jerk"}
    kind, v = _object(v, key, REFERENCE_KINDS, _REFERENCE_KEYS, error)
    if kind == "sinusoid":
        return None
    if kind == "samples":
        return Samples(v["file"], *read_samples(v["file"], f"{key}.file", n, error))
    from dobjax.scenario import PROFILES

    if v["profile"] not in PROFILES:
        raise error(
            f"config key '{key}.profile' must be one of {list(PROFILES)}, got {_show(v['profile'])}"
        )
    times = _numbers(v["times"], f"{key}.times", error)
    if len(times) < 2:
        raise error(f"config key '{key}.times' needs at least 2 waypoints, got {len(times)}")
    _increasing(times, f"{key}.times", error)
    positions = _rows(v["positions"], f"{key}.positions", n, len(times), error)
    return Waypoints(times, positions, v["profile"])


def parse_disturbance(v, key: str, n: int, error) -> tuple:
    """The task's disturbance terms: ``null`` (none), one object or a list of them."""
    if v is None:
        return ()
    items = v if isinstance(v, list) else [v]
    out = []
    for j, item in enumerate(items):
        k = f"{key}[{j}]" if isinstance(v, list) else key
        kind, item = _object(item, k, DISTURBANCE_KINDS, _DISTURBANCE_KEYS, error)
        if kind == "samples":
            out.append(TraceSpec(item["file"], *read_samples(item["file"], f"{k}.file", n, error)))
        elif kind == "steps":
            times = _numbers(item["times"], f"{k}.times", error)
            out.append(StepsSpec(times, _rows(item["values"], f"{k}.values", n, len(times), error)))
        else:
            start = _numbers(item["start"], f"{k}.start", error)
            end = _numbers(item["end"], f"{k}.end", error)
            if len(end) != len(start):
                raise error(f"config key '{k}.end' must have one entry per ramp ({len(start)})")
            for i, (a, b) in enumerate(zip(start, end, strict=True)):
                if not b > a:
                    raise error(f"config key '{k}.end[{i}]' = {b:g} must be after its start {a:g}")
            out.append(
                RampsSpec(start, end, _rows(item["values"], f"{k}.values", n, len(start), error))
            )
    return tuple(out)


def end_time(reference, terms) -> float:
    """The last instant the task defines (0 for none): its last waypoint or sample, step, ramp
    end."""
    ends = [0.0]
    if reference is not None:
        ends.append(reference.times[-1])
    for term in terms:
        ends.append(max(term.end) if isinstance(term, RampsSpec) else max(term.times))
    return max(ends)


def reference(spec):
    """The :class:`dobjax.scenario.Piecewise` of a reference spec."""
    from dobjax import scenario as S  # noqa: N812

    if isinstance(spec, Samples):
        return S.sampled(np.asarray(spec.times), np.asarray(spec.values))
    return S.waypoints(np.asarray(spec.times), np.asarray(spec.positions), spec.profile)


def term(spec):
    """The :mod:`dobjax.scenario` disturbance term of a spec."""
    from dobjax import scenario as S  # noqa: N812

    if isinstance(spec, StepsSpec):
        return S.steps(np.asarray(spec.times), np.asarray(spec.values))
    if isinstance(spec, RampsSpec):
        return S.ramps(np.asarray(spec.start), np.asarray(spec.end), np.asarray(spec.values))
    return S.trace(np.asarray(spec.times), np.asarray(spec.values))


def apply(centre: Any, reference_spec, terms) -> Any:
    """The scenario ``centre`` with the task: its reference replaced (unless the sinusoid), the
    disturbance terms added to its disturbance."""
    from dobjax import scenario as S  # noqa: N812

    if reference_spec is not None:
        centre = centre._replace(reference=reference(reference_spec))
    if terms:
        centre = centre._replace(
            disturbance=S.with_terms(centre.disturbance, *(term(t) for t in terms))
        )
    return centre
