"""Goals: limits the tuned loop must meet (the config's ``goals``, docs/requirements.md).

A goal is a per-axis (or per-input) metric of :class:`dobjax.metrics.Metrics`, a statistic of it
and a bound per axis/input:

    {"metric": "max_abs_control", "stat": "quantile", "alpha": 0.98, "bound": [1300, 1000]}

- ``"quantile"`` (a chance goal): a plant drawn from the distribution meets the bound on every
  axis/input, and does not diverge, with probability at least ``alpha``. It is the population's
  statement, kept by the tuner as a smoothed count of the scenarios beyond the bound on a goal
  batch (:func:`quantile_constraint`), at most a share of those its certificate allows, and
  judged by the certificate of :mod:`tuning.certificate` on fresh scenarios;
- ``"mean"``: the mean over the plants, estimated by the training batch and corrected by a
  shift per axis (the goal rounds of :mod:`tuning.stages` measure it on a larger pool);
- ``"max"`` and ``"cvar"`` (at ``alpha``: the mean of the worst ``ceil((1 - alpha) B)``):
  statistics of the training batch itself.

Each axis of each goal is one constraint of the tuner,

    c = 1 - stat(metric) / bound >= 0,

differentiable through the rollout like the cost (:func:`values` of the per-scenario metrics;
the diverged scenarios are left out of a mean, max or CVaR, and count as violations of a chance
goal). L-BFGS keeps them with its structural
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
#: The statistics: over the training scenarios, or (``quantile``) the population's probability.
STATS = ("mean", "max", "cvar", "quantile")
#: The statistics that take ``alpha``: the CVaR's level and the chance goal's probability.
WITH_ALPHA = ("cvar", "quantile")
#: The statistics the goal rounds keep on the goal pool (:mod:`tuning.stages`): a chance goal's
#: count and a mean goal's mean.
POOL_STATS = ("quantile", "mean")
#: The largest bound a metric can have beyond which a goal says nothing (a share of the horizon).
RANGE = {"saturated_fraction": 1.0}
#: A diverged scenario's normalised value in a chance goal's count: beyond the bound, constant.
DIVERGED_VALUE = 2.0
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
        tail = f" (alpha {self.alpha:g})" if self.stat in WITH_ALPHA else ""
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
            if stat not in WITH_ALPHA:
                raise error(
                    f"config key '{at}.alpha' is the CVaR's level or a chance goal's probability: "
                    'only for stat "cvar" or "quantile"'
                )
            alpha = number(g["alpha"], f"{at}.alpha", nonneg=True)
            if not alpha < 1.0:
                raise error(f"config key '{at}.alpha' must be in [0, 1), got {alpha:g}")
        if stat == "quantile":
            if "alpha" not in g:
                raise error(
                    f"config key '{at}.alpha' is missing: a chance goal states P(met) >= alpha"
                )
            if not alpha > 0.0:
                raise error(f"config key '{at}.alpha' of a chance goal must be in (0, 1), got 0")
        same = [j for j, h in enumerate(out) if (h.metric, h.stat) == (metric, stat)]
        if same:
            raise error(
                f"config key '{at}' repeats goals[{same[0]}]'s metric and stat "
                f"({metric} {stat}): give one goal with a bound per axis/input"
            )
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
            if metric in RANGE and x > RANGE[metric]:
                raise error(
                    f"config key '{name}' = {x:g} is outside the range of {metric}, [0, "
                    f"{RANGE[metric]:g}]: the goal would bound nothing"
                )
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


#: The width of a chance goal's smoothed indicator, in units of its bound: a scenario within a
#: few hundredths of the bound counts in part (:func:`quantile_constraint`).
SMOOTH = 0.05
#: The share of the violations its certificate allows that the tuner aims a chance goal at:
#: the rest is left for the sampling error between the batch it tunes on and the certificate's.
SAFETY = 0.8


def allowed(rate: float, batch: int) -> float:
    """The violations a chance goal's constraint allows on a batch of ``batch`` scenarios, when
    its certificate allows a share ``rate`` of its own (:func:`tuning.certificate.
    allowed_violations` over the certificate's scenarios): :data:`SAFETY` of that share."""
    return SAFETY * rate * batch


def quantile_constraint(g: Goal, m: Array, ok: Array, allow: float) -> Array:
    """``(n,)`` a chance goal's constraints on a batch: ``1 - count / (allow + 1/2)``, ``count``
    the smoothed number of scenarios beyond the bound on each axis/input (a logistic of
    ``(m / bound - 1) / SMOOTH``; a diverged scenario counts 1, without gradient). Positive
    roughly when at most ``allow`` scenarios of the batch exceed the bound there."""
    b = jnp.asarray(g.bound, m.dtype)[None, :]
    v = jnp.where(ok[:, None], m / b, jnp.asarray(DIVERGED_VALUE, m.dtype))
    count = jnp.sum(jax.nn.sigmoid((v - 1.0) / SMOOTH), axis=0)
    return 1.0 - count / (jnp.asarray(allow, m.dtype) + 0.5)


def statistics(goals: Sequence[Goal], metrics, ok: Array, *, allow=None, tail=None) -> Array:
    """``(k,)`` every goal's statistic, axis by axis, from per-scenario
    :class:`~dobjax.metrics.Metrics` (leading batch axis) and the mask of the scenarios that did
    not diverge. A chance goal's is its bound times ``1 - `` its :func:`quantile_constraint`
    (at or below the bound exactly when the constraint holds), allowing ``allow[i]`` violations
    (none by default), over ``tail`` (a goal batch's ``(metrics, ok)``) when given."""
    out = []
    for i, g in enumerate(goals):
        if g.stat == "quantile":
            a = 0.0 if allow is None else allow[i]
            m, good = (metrics, ok) if tail is None else tail
            c = quantile_constraint(g, getattr(m, g.metric), good, a)
            out.append((1.0 - c) * jnp.asarray(g.bound, c.dtype))
        else:
            out.append(stat(getattr(metrics, g.metric), ok, g.stat, g.alpha))
    return jnp.concatenate(out)


def bounds(goals: Sequence[Goal]) -> np.ndarray:
    """``(k,)`` the bounds, in the order of :func:`statistics`."""
    return np.asarray([b for g in goals for b in g.bound], float)


def values(goals: Sequence[Goal], metrics, ok: Array, *, allow=None, shift=None,
           tail=None) -> Array:  # fmt: skip
    """``(k,)`` the constraints ``1 - (stat + shift) / bound`` (positive where a goal is met);
    ``shift`` (k,) a constant added to each statistic (a mean goal's correction from a larger
    pool of scenarios; zero by default), ``allow`` and ``tail`` as in :func:`statistics`."""
    s = statistics(goals, metrics, ok, allow=allow, tail=tail)
    if shift is not None:
        s = s + jnp.asarray(shift, s.dtype)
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
    """The goal as the file writes it (bound per axis/input, alpha for the CVaR and a chance
    goal)."""
    d = {"metric": g.metric, "stat": g.stat}
    if g.stat in WITH_ALPHA:
        d["alpha"] = g.alpha
    d["bound"] = list(g.bound)
    return d


def report(goals: Sequence[Goal], training, heldout) -> list[dict]:
    """The gain file's ``goals`` list: each goal, its statistic on the training and held-out
    batches (per axis/input; ``heldout`` may be None) and ``met`` (training within the bound; a
    chance goal's is its certificate's, :mod:`tuning.certificate`)."""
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


#: The two-sided 99% normal quantile: a mean's interval is ``mean +- Z99 * std / sqrt(n)``.
Z99 = 2.5758293035489004


def heldout_detail(g: Goal, m: np.ndarray, ok: np.ndarray) -> dict:
    """What the held-out batch says of a goal beyond its statistic: a chance goal's scenarios
    that violate it (a diverged one does) and its empirical ``alpha`` quantile per axis/input
    (the chance goal's ``heldout``); a mean goal's 99% confidence interval."""
    m, ok = np.asarray(m, float), np.asarray(ok, bool)
    b = np.asarray(g.bound, float)
    if g.stat == "quantile":
        v = np.where(ok[:, None], m, np.inf)
        q = np.quantile(v, g.alpha, axis=0, method="higher")
        return {"heldout": [float(x) if np.isfinite(x) else None for x in q],
                "heldout_violations": int(np.sum(~ok | np.any(m > b, axis=1))),
                "heldout_n": int(ok.size)}  # fmt: skip
    if g.stat == "mean" and ok.sum() > 1:
        x = m[ok]
        half = Z99 * x.std(axis=0, ddof=1) / np.sqrt(len(x))
        mean = x.mean(axis=0)
        return {
            "heldout_ci99": [[float(a - h), float(a + h)] for a, h in zip(mean, half, strict=True)]
        }
    return {}


def unmet(goals: Sequence[Goal], training, names: Sequence[str]) -> str | None:
    """The reason a run ends with when its result misses a goal on the training batch: each
    goal missed, on which axis/input, its value against the bound and by how much; None when
    every goal is met. A chance goal is judged by its certificate, not here. ``names`` are the
    axes (or inputs) of the plant."""
    tr = split(goals, training)
    missed = []
    for g, vals in zip(goals, tr, strict=True):
        if g.stat == "quantile":  # a chance goal's verdict is its certificate's
            continue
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
