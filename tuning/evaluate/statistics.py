"""The statistics of ``dobjax evaluate``: per gain set, over its non-diverged scenarios.

Exact percentiles of the RMS errors (per axis) and of the weighted RMS error, means and maxima of
the other metrics, the worst scenario (the earliest divergence, else the largest weighted
error), the parameter of largest |Spearman rank correlation| with the weighted error, and a
bound on the probability of failure (:func:`failure_bound`). A statistic over no scenario is
``None``, never NaN.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from tuning.certificate import CONFIDENCE, clopper_pearson_upper
from tuning.evaluate.engine import GainSet, Results
from tuning.goals import Z99


def failure_bound(k: int, n: int, confidence: float = CONFIDENCE) -> dict[str, Any]:
    """``{"diverged": k, "scenarios": n, "confidence": c, "upper": p}``, ``p`` the
    :func:`clopper_pearson_upper` bound: with confidence ``c``, a scenario drawn from the
    distribution fails (diverges, or violates a goal) with probability at most ``p``."""
    return {
        "diverged": int(k),
        "scenarios": int(n),
        "confidence": float(confidence),
        "upper": clopper_pearson_upper(int(k), int(n), float(confidence)),
    }


def bound_in_words(bound: dict[str, Any], what: str = "divergence") -> str:
    """The bound as a sentence: ``P(divergence) <= 6.9e-05 at 99.9% confidence``."""
    c = 100 * bound["confidence"]
    return f"P({what}) <= {bound['upper']:.2g} at {c:.10g}% confidence"


def _stats(v: np.ndarray):
    """mean, p50, p90, p99 and max along axis 0 (lists per axis, or scalars); None if empty."""
    if v.shape[0] == 0:
        return None

    def plain(x):
        return np.asarray(x).tolist()

    return {
        "mean": plain(np.mean(v, axis=0)),
        "p50": plain(np.percentile(v, 50, axis=0)),
        "p90": plain(np.percentile(v, 90, axis=0)),
        "p99": plain(np.percentile(v, 99, axis=0)),
        "max": plain(np.max(v, axis=0)),
    }


def _ranks(x: np.ndarray) -> np.ndarray:
    """Ranks 0..n-1 with ties given their mean rank."""
    order = np.argsort(x, kind="stable")
    r = np.empty(len(x))
    r[order] = np.arange(len(x), dtype=float)
    xs = x[order]
    # average the ranks of tied values
    _, first, counts = np.unique(xs, return_index=True, return_counts=True)
    if np.any(counts > 1):
        for f, c in zip(first[counts > 1], counts[counts > 1], strict=True):
            r[order[f : f + c]] = f + (c - 1) / 2.0
    return r


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman's rank correlation (Pearson's of the ranks); 0 if either is constant."""
    if len(x) < 3:
        return 0.0
    rx, ry = _ranks(x), _ranks(y)
    rx -= rx.mean()
    ry -= ry.mean()
    den = math.sqrt(float(np.sum(rx * rx) * np.sum(ry * ry)))
    return 0.0 if den == 0.0 else float(np.sum(rx * ry) / den)


def influence(params: dict[str, np.ndarray], weighted: np.ndarray, ok: np.ndarray) -> dict:
    """Spearman's rank correlation of each varying parameter with the weighted RMS error over the
    non-diverged scenarios of the influence sample; the parameter of largest ``|rho|`` wins."""
    m = min(len(weighted), *(len(v) for v in params.values()))
    keep = ok[:m] & np.isfinite(weighted[:m])
    y = weighted[:m][keep]
    rho = {}
    for k, v in params.items():
        x = v[:m][keep]
        if x.size >= 3 and np.ptp(x) > 0:
            rho[k] = spearman(x, y)
    if not rho:
        return {"parameter": None, "spearman": None, "all": {}, "scenarios": int(keep.sum())}
    best = max(rho, key=lambda k: abs(rho[k]))
    return {"parameter": best, "spearman": rho[best], "all": rho, "scenarios": int(keep.sum())}


def worst_index(weighted: np.ndarray, diverged: np.ndarray, diverged_at: np.ndarray) -> dict:
    """The earliest divergence if any scenario diverged, else the largest weighted RMS error."""
    if diverged.any():
        idx = np.flatnonzero(diverged)
        i = int(idx[np.argmin(diverged_at[idx])])
        return {"index": i, "diverged": True, "diverged_at": float(diverged_at[i])}
    i = int(np.argmax(weighted))
    return {"index": i, "diverged": False, "weighted_rms_error": float(weighted[i])}


def summarise(
    res: Results, sets: list[GainSet], confidence: float = CONFIDENCE, seed: int | None = None
) -> dict[str, Any]:
    """Per gain set: ``n``, ``diverged`` (count), ``diverged_index``, the bound on the
    probability of divergence (:func:`failure_bound` at ``confidence``), statistics of the RMS
    error (per axis) and of the weighted RMS error, means and maxima of the other metrics, the
    worst scenario and the most influential parameter."""
    out = {}
    for g, s in enumerate(sets):
        div = res.diverged[g]
        ok = ~div & np.all(np.isfinite(res.rms_error[g]), axis=1)
        others = {}
        for k, acc in res.sums[g].items():
            cnt = acc["count"]
            others[k] = {
                "mean": [float(a / c) if c else None for a, c in zip(acc["sum"], cnt, strict=True)],
                "max": [float(a) if c else None for a, c in zip(acc["max"], cnt, strict=True)],
            }
        out[s.label] = {
            "source": s.source,
            "n": int(div.size),
            "diverged": int(div.sum()),
            "diverged_index": np.flatnonzero(div).tolist(),
            "failure_bound": failure_bound(int(div.sum()), int(div.size), confidence),
            "rms_error": _stats(res.rms_error[g][ok]),
            "weighted_rms_error": _stats(res.weighted[g][ok]),
            **others,
            "worst": worst_index(res.weighted[g], div, res.diverged_at[g]),
            "influence": influence(res.params, res.weighted[g], ok),
        }
        if getattr(res, "goals", ()):
            out[s.label]["goals"] = goal_bounds(res, g, confidence, seed)
    return out


def goal_bounds(res: Results, g: int, confidence: float = CONFIDENCE,
                seed: int | None = None) -> list[dict[str, Any]]:  # fmt: skip
    """Per goal of the config (:mod:`tuning.goals`): the goal, the scenarios of gain set ``g``
    that violate it (a per-scenario metric beyond its bound on any axis/input, or diverged)
    and the bound on the probability of a violation (:func:`failure_bound`). A chance goal's
    entry also holds its certificate (:func:`tuning.certificate.certificate`: met when the bound
    is at most ``1 - alpha``); a mean goal's the mean over these scenarios with its 99%
    confidence interval (normal, from the scenarios' spread), per axis/input. ``seed`` is the
    scenarios' seed, which the certificate records."""
    from tuning import certificate, goals

    n = int(res.diverged[g].size)
    out = []
    for goal, k in zip(res.goals, res.goal_violations[g], strict=True):
        entry = {**goals.as_json(goal), "violated": k,
                 "failure_bound": failure_bound(k, n, confidence)}  # fmt: skip
        if goal.stat == "quantile":
            entry["certificate"] = certificate.certificate(k, n, goal.alpha, confidence, seed)
        if goal.stat == "mean":
            entry.update(mean_interval(_sums(res, g, goal.metric), goal.bound))
        out.append(entry)
    return out


def _sums(res: Results, g: int, metric: str) -> dict[str, np.ndarray]:
    """The streamed sums of a metric of gain set ``g`` (the RMS error's from its per-scenario
    array, which the evaluation keeps whole)."""
    if metric in res.sums[g]:
        return res.sums[g][metric]
    v = getattr(res, metric)[g][~res.diverged[g]]
    return {"sum": v.sum(axis=0), "sumsq": (v * v).sum(axis=0),
            "count": np.full(v.shape[1], float(len(v)))}  # fmt: skip


def mean_interval(acc: dict[str, np.ndarray], bound) -> dict[str, Any]:
    """``{"mean", "mean_ci99", "mean_over_bound"}`` per axis/input of the streamed sums of a
    metric (``sum``, ``sumsq``, ``count``: the scenarios that did not diverge)."""
    cnt = np.asarray(acc["count"], float)
    n = np.maximum(cnt, 1.0)
    mean = acc["sum"] / n
    var = np.maximum(acc["sumsq"] / n - mean**2, 0.0) * cnt / np.maximum(cnt - 1.0, 1.0)
    half = Z99 * np.sqrt(var / n)
    ok = cnt > 0

    def each(values):
        return [v if o else None for v, o in zip(values, ok, strict=True)]

    return {
        "mean": each([float(m) for m in mean]),
        "mean_ci99": each([[float(m - h), float(m + h)] for m, h in zip(mean, half, strict=True)]),
        "mean_over_bound": each([float(m / b - 1.0) for m, b in zip(mean, bound, strict=True)]),
    }
