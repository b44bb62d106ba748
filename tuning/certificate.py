"""The certificate of a chance goal: how many fresh plants violate it, and the bound that says.

A chance goal (``"stat": "quantile"``, docs/requirements.md) states that a plant drawn from the
distribution meets its bound on every axis or input, and does not diverge, with probability at
least ``alpha``. Its certificate counts the violations ``k`` among ``N`` scenarios drawn from a
seed that neither the training nor the held-out batch used, and bounds the violation
probability from above with the one-sided Clopper-Pearson bound at ``confidence``
(:func:`clopper_pearson_upper`); the goal is met when that bound is at most ``1 - alpha``.

:func:`allowed_violations` is the most violations of ``N`` that still certify a goal, the
number the tuner designs for (:mod:`tuning.goals`), and :func:`scenarios_needed` the least ``N``
that can certify one at all (0 violations).
"""

from __future__ import annotations

import math

#: The default confidence of the bound (``certificate.confidence``, ``dobjax evaluate
#: --confidence``).
CONFIDENCE = 0.999


def _betainc(a: float, b: float, x: float) -> float:
    """The regularised incomplete beta function ``I_x(a, b)`` in float64 (Lentz's continued
    fraction, on the side of ``x`` where it converges fast)."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    if x > (a + 1.0) / (a + b + 2.0):
        return 1.0 - _betainc(b, a, 1.0 - x)
    log_front = (math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x)
                 + b * math.log1p(-x))  # fmt: skip
    tiny = 1e-300
    c, d = 1.0, 1.0 - (a + b) * x / (a + 1.0)
    d = 1.0 / (d if abs(d) > tiny else tiny)
    f = d
    for m in range(1, 10_000):
        for num in (
            m * (b - m) * x / ((a + 2 * m - 1) * (a + 2 * m)),
            -(a + m) * (a + b + m) * x / ((a + 2 * m) * (a + 2 * m + 1)),
        ):
            d = 1.0 + num * d
            d = 1.0 / (d if abs(d) > tiny else tiny)
            c = 1.0 + num / c
            c = c if abs(c) > tiny else tiny
            f *= c * d
        if abs(c * d - 1.0) < 1e-16:
            break
    return math.exp(log_front) * f / a


def clopper_pearson_upper(k: int, n: int, confidence: float = CONFIDENCE) -> float:
    """The one-sided Clopper-Pearson upper bound on a failure probability: the ``p`` at which
    ``k`` or fewer failures in ``n`` independent draws have probability ``1 - confidence``.

    That is the ``confidence`` quantile of Beta(k + 1, n - k): for ``k = 0`` it is
    ``1 - (1 - confidence)^(1/n)`` (the "rule of three" is its 95% approximation, ``3/n``); for
    ``k = n`` it is 1. Otherwise it is found by bisection on the regularised incomplete beta
    function (:func:`_betainc`, float64, whatever JAX's precision).
    """
    if not (isinstance(k, int) and isinstance(n, int) and 0 <= k <= n and n > 0):
        raise ValueError(f"need 0 <= k <= n and n > 0, got k={k!r}, n={n!r}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence!r}")
    if k == n:
        return 1.0
    if k == 0:
        return float(-math.expm1(math.log1p(-confidence) / n))
    lo, hi = 0.0, 1.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        if _betainc(k + 1.0, float(n - k), mid) < confidence:
            lo = mid
        else:
            hi = mid
    return hi


def allowed_violations(alpha: float, n: int, confidence: float = CONFIDENCE) -> int:
    """The most violations ``k`` of ``n`` scenarios whose :func:`clopper_pearson_upper` is at
    most ``1 - alpha``; -1 when not even ``k = 0`` certifies (``n`` too small)."""
    target = 1.0 - alpha
    if clopper_pearson_upper(0, n, confidence) > target:
        return -1
    lo, hi = 0, n  # upper(lo) <= target < upper(hi) (upper(n) = 1)
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if clopper_pearson_upper(mid, n, confidence) <= target:
            lo = mid
        else:
            hi = mid
    return lo


def scenarios_needed(alpha: float, confidence: float = CONFIDENCE) -> int:
    """The least ``N`` for which 0 violations certify ``alpha``: ``(1 - alpha)^N <= 1 -
    confidence``."""
    return math.ceil(math.log1p(-confidence) / math.log1p(-(1.0 - alpha)) - 1e-12)


def certificate(k: int, n: int, alpha: float, confidence: float, seed: int) -> dict:
    """The certificate of a chance goal: ``{"scenarios", "violations", "confidence", "upper",
    "seed", "met"}``; ``met`` when the bound is at most ``1 - alpha``."""
    upper = clopper_pearson_upper(int(k), int(n), confidence)
    return {"scenarios": int(n), "violations": int(k), "confidence": float(confidence),
            "upper": upper, "seed": int(seed), "met": bool(upper <= 1.0 - alpha)}  # fmt: skip
