"""Hard goals: limits the tuned loop must meet on the training batch (the config's ``goals``).

A goal is a per-axis (or per-input) metric of :class:`dobjax.metrics.Metrics`, a statistic of it
over the training scenarios (``mean``, ``max`` or ``cvar`` at ``alpha``: the mean of the worst
``ceil((1 - alpha) B)``) and a bound per axis/input:

    {"metric": "max_abs_control", "stat": "max", "bound": [1150, 1000]}

Each axis of each goal is one constraint of the tuner,

    c = 1 - stat(metric) / bound >= 0,

differentiable through the rollout like the cost (:func:`values` of the per-scenario metrics,
the diverged scenarios left out of the statistic). L-BFGS keeps them with its structural
constraints (:mod:`tuning.methods.lbfgs`), Adam joins them to its barrier and rejects a step that
leaves them (:mod:`tuning.methods.adam`), CMA-ES ranks a candidate that violates one after every
feasible one (:mod:`tuning.methods.cmaes`). A start outside is first brought inside by minimising
:func:`violation`. :func:`report` gives the gain file's ``goals`` list and :func:`unmet` the
reason a run that could not meet them ends with.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

#: The metrics a goal may bound: those of the held-out report, per axis or per input.
METRICS = (
    "rms_error",
    "max_abs_error",
    "rms_control",
    "control_variation_per_s",
    "max_abs_control",
    "saturated_fraction",
)
#: The statistics over the training scenarios.
STATS = ("mean", "max", "cvar")
#: The keys of a goal's object.
KEYS = ("metric", "stat", "alpha", "bound")
#: The CVaR level of a goal that names none.
DEFAULT_ALPHA = 0.9
#: Metrics that need the actuator's limit (the loop has none without one).
NEEDS_LIMIT = ("saturated_fraction",)
#: Metrics measured on the plant's input rather than per axis of the error.
INPUT_METRICS = ("rms_control", "control_variation_per_s", "max_abs_control", "saturated_fraction")


class Goal(NamedTuple):
    """One parsed goal: ``bound`` has one entry per axis/input."""

    metric: str
    stat: str
    alpha: float
    bound: tuple[float, ...]

    def label(self) -> str:
        tail = f" (alpha {self.alpha:g})" if self.stat == "cvar" else ""
        return f"{self.metric} {self.stat}{tail}"


def parse(v, key: str, n: int, error, *, number, show) -> tuple[Goal, ...]:
    """The goals of the JSON list ``v`` for a plant of ``n`` axes; ``error(message)`` is the
    exception to raise (one line, naming the key); ``number`` and ``show`` are the config's
    number check and value display (:mod:`tuning.schema`'s, which calls this: passed in, so
    that this module does not import the schema that imports it)."""

    if not isinstance(v, list):
        raise error(f"config key '{key}' must be a list of goals, got {show(v)}")
    out = []
    for i, g in enumerate(v):
        at = f"{key}[{i}]"
        if not isinstance(g, dict):
            raise error(f"config key '{at}' must be an object with metric, stat and bound")
        unknown = sorted(set(g) - set(KEYS))
        if unknown:
            raise error(f"unknown config key '{at}.{unknown[0]}' (a goal has {', '.join(KEYS)})")
        for k in ("metric", "stat", "bound"):
            if k not in g:
                raise error(f"config key '{at}.{k}' is missing")
        metric, stat = g["metric"], g["stat"]
        if not isinstance(metric, str) or metric not in METRICS:
            raise error(
                f"config key '{at}.metric' must be one of {list(METRICS)}, got {show(metric)}"
            )
        if not isinstance(stat, str) or stat not in STATS:
            raise error(f"config key '{at}.stat' must be one of {list(STATS)}, got {show(stat)}")
        alpha = DEFAULT_ALPHA
        if "alpha" in g:
            if stat != "cvar":
                raise error(f"config key '{at}.alpha' is the CVaR's level: only for stat \"cvar\"")
            alpha = number(g["alpha"], f"{at}.alpha", nonneg=True)
            if not alpha < 1.0:
                raise error(f"config key '{at}.alpha' must be in [0, 1), got {alpha:g}")
        b = g["bound"]
        if isinstance(b, list):
            if len(b) != n:
                what = "input" if metric in INPUT_METRICS else "axis"
                raise error(
                    f"config key '{at}.bound' must be a number or one per {what} ({n}), "
                    f"got {len(b)} values"
                )
            bounds = tuple(number(x, f"{at}.bound[{j}]") for j, x in enumerate(b))
            names = [f"{at}.bound[{j}]" for j in range(n)]
        else:
            bounds = (number(b, f"{at}.bound"),) * n
            names = [f"{at}.bound"] * n
        for name, x in zip(names, bounds, strict=True):
            if not x > 0:
                raise error(f"config key '{name}' must be positive, got {x:g}")
        out.append(Goal(metric, stat, float(alpha), bounds))
    return tuple(out)


def size(goals: Sequence[Goal]) -> int:
    """The number of constraints: one per axis/input of each goal."""
    return sum(len(g.bound) for g in goals)


def stat(m: Array, ok: Array, how: str, alpha: float) -> Array:
    """``(n,)`` the statistic of the per-scenario values ``m`` ``(B, n)`` over the scenarios
    where ``ok`` (the others count as 0, below every value: the metrics are non-negative)."""
    w = ok.astype(m.dtype)[:, None]
    m = jnp.where(ok[:, None], m, jnp.zeros_like(m))
    if how == "mean":
        return jnp.sum(w * m, axis=0) / jnp.maximum(jnp.sum(w), 1.0)
    if how == "max":
        return jnp.max(m, axis=0)
    if how == "cvar":
        # the worst ceil((1 - alpha) B) of the surviving scenarios (rounded as the objective's)
        k = max(1, math.ceil(round((1.0 - alpha) * m.shape[0], 9)))
        return jnp.mean(jax.lax.top_k(m.T, k)[0], axis=1)
    raise ValueError(f"unknown statistic {how!r}")


def statistics(goals: Sequence[Goal], metrics, ok: Array) -> Array:
    """``(k,)`` every goal's statistic, axis by axis, from per-scenario
    :class:`~dobjax.metrics.Metrics` (leading batch axis)."""
    return jnp.concatenate([stat(getattr(metrics, g.metric), ok, g.stat, g.alpha) for g in goals])


def bounds(goals: Sequence[Goal]) -> np.ndarray:
    """``(k,)`` the bounds, in the order of :func:`statistics`."""
    return np.asarray([b for g in goals for b in g.bound], float)


def values(goals: Sequence[Goal], metrics, ok: Array) -> Array:
    """``(k,)`` the constraints ``1 - stat / bound`` (positive where a goal is met)."""
    s = statistics(goals, metrics, ok)
    return 1.0 - s / jnp.asarray(bounds(goals), s.dtype)


def violation(c, margin: float):
    """The feasibility phase's merit ``sum max(0, margin - c)^2 / 2`` and its derivative with
    respect to ``c`` (numpy or JAX arrays)."""
    xp = jnp if isinstance(c, jax.Array) else np
    short = xp.maximum(margin - c, 0.0)
    return 0.5 * xp.sum(short * short), -short


def split(goals: Sequence[Goal], flat) -> list[list[float]]:
    """A flat ``(k,)`` vector as one list per goal."""
    out, i = [], 0
    flat = np.asarray(flat, float)
    for g in goals:
        out.append(flat[i : i + len(g.bound)].tolist())
        i += len(g.bound)
    return out


def as_json(g: Goal) -> dict:
    """The goal as the file writes it (bound per axis/input, alpha only for the CVaR)."""
    d = {"metric": g.metric, "stat": g.stat}
    if g.stat == "cvar":
        d["alpha"] = g.alpha
    d["bound"] = list(g.bound)
    return d


def report(goals: Sequence[Goal], training, heldout) -> list[dict]:
    """The gain file's ``goals`` list: each goal, its statistic on the training and held-out
    batches (per axis/input; ``heldout`` may be None) and ``met`` (training within the bound)."""
    tr = split(goals, training)
    ho = None if heldout is None else split(goals, heldout)
    out = []
    for i, g in enumerate(goals):
        out.append({
            **as_json(g),
            "training": tr[i],
            "heldout": None if ho is None else ho[i],
            "met": bool(all(v <= b for v, b in zip(tr[i], g.bound, strict=True))),
        })  # fmt: skip
    return out


def unmet(goals: Sequence[Goal], training, names: Sequence[str]) -> str | None:
    """The reason a run ends with when its result misses a goal on the training batch: each
    goal missed, on which axis/input, its value against the bound and by how much; None when
    every goal is met. ``names`` are the axes (or inputs) of the plant."""
    tr = split(goals, training)
    missed = []
    for g, vals in zip(goals, tr, strict=True):
        for j, (v, b) in enumerate(zip(vals, g.bound, strict=True)):
            if not v <= b:
                what = f"u{j + 1}" if g.metric in INPUT_METRICS else names[j]
                missed.append(
                    f"{g.label()} [{what}] = {v:.5g} > bound {b:.5g} (missed by {v - b:.4g}, "
                    f"{100 * (v - b) / b:.3g}%)"
                )
    if not missed:
        return None
    return "goal_unmet: " + "; ".join(missed)
