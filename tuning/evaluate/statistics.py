"""The statistics of ``dobjax evaluate``: per gain set, over its non-diverged scenarios.

Exact percentiles of the RMS errors (per axis) and of the weighted RMS error, means and maxima of
the other metrics, the worst scenario (the earliest divergence, else the largest weighted
error), and the parameter of largest |Spearman rank correlation| with the weighted error. A
statistic over no scenario is ``None``, never NaN.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from tuning.evaluate.engine import GainSet, Results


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


def summarise(res: Results, sets: list[GainSet]) -> dict[str, Any]:
    """Per gain set: ``n``, ``diverged`` (count), ``diverged_index``, statistics of the RMS error
    (per axis) and of the weighted RMS error, means and maxima of the other metrics, the worst
    scenario and the most influential parameter."""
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
            "rms_error": _stats(res.rms_error[g][ok]),
            "weighted_rms_error": _stats(res.weighted[g][ok]),
            **others,
            "worst": worst_index(res.weighted[g], div, res.diverged_at[g]),
            "influence": influence(res.params, res.weighted[g], ok),
        }
    return out
