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


#: The most samples a sample file may hold (a 1 kHz recording of over 16 minutes).
MAX_SAMPLES = 1_000_000


def _at(lines, i: int) -> str:
    """Where sample ``i`` is: its line of a CSV file, its index of a JSON one."""
    return f"line {lines[i]}" if lines is not None else f"sample {i} (times[{i}])"


def _path(path, key: str, error) -> None:
    if not isinstance(path, str) or not path or "\x00" in path:
        raise error(f"config key '{key}' must be the path of a CSV or JSON file, got {_show(path)}")


def read_samples(path: str, key: str, n: int, error) -> tuple[tuple, tuple]:
    """``(times, values)`` of a sample file (module docstring): ``n`` values per row, at least
    :data:`MIN_SAMPLES` rows and at most :data:`MAX_SAMPLES`, finite, times increasing;
    one-line errors naming ``key`` and the line (CSV) or index (JSON) of the sample at fault.

    The file is read by :func:`tuning.io.read_text`: a folder, FIFO or device is refused
    before it is opened, a file over :data:`tuning.io.MAX_INPUT_BYTES` before it is read, and
    binary (a NUL byte) or non-UTF-8 content is refused."""
    from tuning import io

    _path(path, key, error)
    where = f"sample file {path!r} (config key '{key}')"
    p = Path(path)
    text = io.read_text(p, f"config key '{key}': sample file", error)
    if text.count("\n") > MAX_SAMPLES + 1:
        raise error(f"{where} has more than {MAX_SAMPLES} lines: at most {MAX_SAMPLES} samples")
    lines = None  # the line of each sample (CSV)
    if p.suffix.lower() == ".json":
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as e:
            raise error(f"{where} is not valid JSON: {e.msg} at line {e.lineno}") from None
        except (RecursionError, ValueError):
            raise error(
                f"{where} is not usable JSON (too deeply nested, or a huge number)"
            ) from None
        if not isinstance(doc, dict) or set(doc) != {"times", "values"}:
            raise error(f'{where} must be a JSON object {{"times": [...], "values": [[...], ...]}}')
        times, values = doc["times"], doc["values"]
        if not isinstance(times, list) or not isinstance(values, list) or len(times) != len(values):
            raise error(f"{where}: 'times' and 'values' must be lists of the same length")
        if len(times) > MAX_SAMPLES:
            raise error(f"{where} has {len(times)} samples, too many: at most {MAX_SAMPLES}")
        for i, x in enumerate(times):
            if isinstance(x, bool) or not isinstance(x, int | float):
                raise error(f"{where}: times[{i}] must be a number, got {_show(x)}")
        for i, row in enumerate(values):
            if not isinstance(row, list) or len(row) != n:
                raise error(
                    f"{where}: values[{i}] must have {n} values, one per axis of the plant, "
                    f"got {_show(row)}"
                )
            for x in row:
                if isinstance(x, bool) or not isinstance(x, int | float):
                    raise error(f"{where}: values[{i}] must be numbers, got {_show(row)}")
        try:
            t = np.asarray(times, dtype=float).reshape(-1)
            v = np.asarray(values, dtype=float).reshape(len(times), n)
        except (OverflowError, ValueError):
            raise error(f"{where}: a number is beyond the range of a float") from None
        bad = ~np.isfinite(t) | ~np.all(np.isfinite(v), axis=1)
        if bad.any():
            i = int(np.argmax(bad))
            raise error(f"{where}: sample {i} (times[{i}], values[{i}]) is NaN or infinite")
    else:
        rows, lines = [], []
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
            if not all(math.isfinite(x) for x in row):
                raise error(f"{where}: line {i + 1} has a NaN or infinite value")
            rows.append(row)
            lines.append(i + 1)
        if not rows:
            raise error(f"{where} holds no samples")
        a = np.asarray(rows, dtype=float)
        t, v = a[:, 0], a[:, 1:]
    if t.shape[0] < MIN_SAMPLES:
        raise error(f"{where} has {t.shape[0]} samples, too few: at least {MIN_SAMPLES}")
    steps = np.diff(t)
    if not np.all(steps > 0):
        i = int(np.argmax(~(steps > 0))) + 1
        raise error(
            f"{where}: times must increase, but {_at(lines, i)} (t = {t[i]:g}) follows "
            f"t = {t[i - 1]:g}"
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


def parse_reference(v, key: str, n: int, error, *, files: bool = True):
    """The task's reference (None: the plant's sinusoid): a :class:`Waypoints` or
    :class:`Samples` spec. Without ``files`` a sample file is not read (its path is checked to
    be one, and None returned)."""
    if isinstance(v, dict) and v.get("kind") == "waypoints" and "profile" not in v:
        v = {**v, "profile": "min_jerk"}
    kind, v = _object(v, key, REFERENCE_KINDS, _REFERENCE_KEYS, error)
    if kind == "sinusoid":
        return None
    if kind == "samples":
        if not files:
            _path(v["file"], f"{key}.file", error)
            return None
        spec = Samples(v["file"], *read_samples(v["file"], f"{key}.file", n, error))
        check_finite(spec, f"sample file {v['file']!r} (config key '{key}.file')", error)
        return spec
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
    spec = Waypoints(times, positions, v["profile"])
    check_finite(spec, f"config key '{key}'", error)
    return spec


def parse_disturbance(v, key: str, n: int, error, *, files: bool = True) -> tuple:
    """The task's disturbance terms: ``null`` (none), one object or a list of them. Without
    ``files`` a trace's sample file is not read (its path is checked to be one, and the term
    left out)."""
    if v is None:
        return ()
    items = v if isinstance(v, list) else [v]
    out = []
    for j, item in enumerate(items):
        k = f"{key}[{j}]" if isinstance(v, list) else key
        kind, item = _object(item, k, DISTURBANCE_KINDS, _DISTURBANCE_KEYS, error)
        if kind == "samples" and not files:
            _path(item["file"], f"{k}.file", error)
        elif kind == "samples":
            out.append(TraceSpec(item["file"], *read_samples(item["file"], f"{k}.file", n, error)))
        elif kind == "steps":
            times = _numbers(item["times"], f"{k}.times", error)
            _increasing(times, f"{k}.times", error)
            out.append(StepsSpec(times, _rows(item["values"], f"{k}.values", n, len(times), error)))
        else:
            start = _numbers(item["start"], f"{k}.start", error)
            _increasing(start, f"{k}.start", error)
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


def check_recorded(task, n: int, error) -> None:
    """The ``"task"`` a gain file's config recorded, checked as a config's is (an ``n``-axis
    plant's): kinds, keys, shapes, finite numbers, increasing waypoint, step and ramp times.
    Its sample files are not read here: ``dobjax reproduce``, which runs the recorded task,
    reads them then (:func:`tuning.reproduce.gain_file_scenario`)."""
    if not isinstance(task, dict):
        raise error(f"config key 'task' must be an object, got {_show(task)}")
    unknown = sorted(set(task) - {"reference", "disturbance"})
    if unknown:
        raise error(f"unknown config key 'task.{unknown[0]}'")
    ref = task.get("reference", {"kind": "sinusoid"})
    parse_reference(ref, "task.reference", n, error, files=False)
    parse_disturbance(task.get("disturbance"), "task.disturbance", n, error, files=False)


def end_time(reference, terms) -> float:
    """The last instant the task defines (0 for none): its last waypoint or sample, step, ramp
    end."""
    ends = [0.0]
    if reference is not None:
        ends.append(reference.times[-1])
    for term in terms:
        ends.append(max(term.end) if isinstance(term, RampsSpec) else max(term.times))
    return max(ends)


# ----------------------------------------------------------------------------- the reference's path

#: The grid on which a reference is checked: every knot (waypoint, sample) and, between two,
#: up to :data:`GRID_PER_INTERVAL` points, fewer for a long sample file (about
#: :data:`GRID_POINTS` in all, never fewer than the knots).
GRID_PER_INTERVAL = 32
GRID_POINTS = 200_000


def path(spec) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(t, q, dq, ddq)`` of a reference spec on its grid (:data:`GRID_PER_INTERVAL`): the
    piecewise polynomial of :func:`reference`, evaluated in float64 numpy; ``t`` (P,), the
    others (P, n)."""
    ref = reference(spec)
    times = np.asarray(ref.times, np.float64)
    c = np.asarray(ref.coeffs, np.float64)  # (K - 1, 6, n)
    m = times.shape[0] - 1
    per = int(min(GRID_PER_INTERVAL, max(1, GRID_POINTS // m)))
    h = np.diff(times)
    with np.errstate(all="ignore"):  # an overflow is reported by the caller as not finite
        # each interval's start and ``per - 1`` points inside it, then the last knot
        tau = (h[:, None] * (np.arange(per) / per)[None, :]).reshape(-1)
        idx = np.concatenate([np.repeat(np.arange(m), per), [m - 1]])
        tau = np.concatenate([tau, h[-1:]])
        ci = c[idx]  # (P, 6, n)
        deg = np.arange(c.shape[1], dtype=np.float64)
        powers = tau[:, None] ** deg[None, :]  # (P, 6)
        q = np.einsum("pk,pkn->pn", powers, ci)
        d1 = np.einsum("pk,pkn->pn", powers[:, :-1], ci[:, 1:] * deg[None, 1:, None])
        d2 = np.einsum(
            "pk,pkn->pn", powers[:, :-2], ci[:, 2:] * (deg[2:] * (deg[2:] - 1))[None, :, None]
        )
    return times[idx] + tau, q, d1, d2


def check_finite(spec, what: str, error) -> None:
    """The reference of ``spec`` is finite (q, q', q'') along its whole grid: waypoints too
    close together for their distance (or numbers too large) overflow the polynomial's
    coefficients, which would make the rollout NaN."""
    t, q, dq, ddq = path(spec)
    bad = ~(np.all(np.isfinite(q), 1) & np.all(np.isfinite(dq), 1) & np.all(np.isfinite(ddq), 1))
    if bad.any() or not np.all(np.isfinite(t)):
        j = int(np.argmax(bad))
        raise error(
            f"{what} gives a reference that is not finite (q, q' or q'' overflows) at t = "
            f"{t[j]:.6g} s: its points are too close together or too large"
        )


def check_region(plant, spec, what: str, error, *, base=None, shifts=(0.0,), axes=None) -> None:
    """The reference of ``spec`` stays in ``plant``'s valid region: ``plant.out_of_range`` (a
    :class:`dobjax.plants.Plant`'s, e.g. the arm's length through zero or beyond 100 m, a URDF
    joint beyond its limits) is false at every point of its grid (:func:`path`: the knots and
    between them), on the state ``[q1, q1', ..., qn, qn']`` the reference asks the plant to
    follow. With ``shifts`` the positions are also moved by each (a number, every axis: the
    jitter of waypoint positions, which moves a min-jerk or spline path by as much). A
    violation is one line naming ``what``, the axis, the time and the state there: the axis is
    the one whose values alone, put into the valid state ``base`` (the reference's start if
    not given), leave the region. A plant without ``out_of_range`` has no region to leave."""
    if plant.out_of_range is None:
        return
    import jax
    import jax.numpy as jnp

    names = tuple(axes or plant.axis_names())
    t, q, dq, _ = path(spec)
    n = q.shape[1]
    flag = jax.jit(jax.vmap(plant.out_of_range))
    for shift in shifts:
        x = np.stack([q + shift, dq], axis=2).reshape(q.shape[0], 2 * n)
        out = np.asarray(flag(jnp.asarray(x)))
        if not out.any():
            continue
        j = int(np.argmax(out))
        start = x[0] if base is None else np.asarray(base, np.float64)
        guilty = []
        if not bool(plant.out_of_range(jnp.asarray(start))):
            for i in range(n):
                y = start.copy()
                y[2 * i : 2 * i + 2] = x[j, 2 * i : 2 * i + 2]
                if bool(plant.out_of_range(jnp.asarray(y))):
                    guilty.append(i)
        guilty = guilty or list(range(n))
        moved = "" if shift == 0 else f", with every position moved by {shift:g} (the jitter)"
        at = ", ".join(
            f"axis {names[i]!r} (q = {x[j, 2 * i]:.6g}, q' = {x[j, 2 * i + 1]:.6g})" for i in guilty
        )
        raise error(
            f"{what} leaves the valid region of plant {plant.name!r} at t = {t[j]:.6g} s{moved}: "
            f"{at}; a rollout there counts as diverged"
        )


def check_config(cfg, error) -> None:
    """The task reference of a validated config within its plant's valid region
    (:func:`check_region`), at its nominal waypoints and with all of them moved by the lowest
    and the highest jitter of ``distribution.task.waypoint_position`` (each a draw the
    distribution can make); one-line ``error`` naming ``task.reference``."""
    from dobjax.scenario import initial_state
    from tuning import plants

    ref = cfg.parsed["task.reference"]
    if ref is None:
        return
    spec = plants.get(cfg.plant)
    jitter = cfg.parsed["distribution.task"].waypoint_position
    shifts = [0.0]
    if isinstance(ref, Waypoints):
        shifts += [s for s in (jitter.low, jitter.high) if s != 0.0]
    what = (
        f"sample file {ref.file!r} (config key 'task.reference.file')"
        if isinstance(ref, Samples)
        else "config key 'task.reference'"
    )
    base = np.asarray(initial_state(spec.scenario()), np.float64)
    check_region(spec.plant, ref, what, error, base=base, shifts=tuple(shifts), axes=spec.axes)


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
