"""Wall-clock timing of warm calls."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import jax


def block(out):
    return jax.block_until_ready(out)


def best_time(fn: Callable[[], Any], *, min_time_s: float, max_repeats: int) -> float:
    """Best wall time of ``fn()`` over warm calls (the first call, which compiles, not
    counted): at least two, more while less than ``min_time_s`` was spent, at most
    ``max_repeats``."""
    block(fn())
    times: list[float] = []
    while len(times) < min(2, max_repeats) or (
        sum(times) < min_time_s and len(times) < max_repeats
    ):
        t0 = time.perf_counter()
        block(fn())
        times.append(time.perf_counter() - t0)
    return min(times)


def time_plain(fn: Callable[[], Any], *, min_time_s: float, max_repeats: int) -> float:
    """Best wall time of ``fn()`` (no compile to skip: every call counts), at least once."""
    times: list[float] = []
    while len(times) < 1 or (sum(times) < min_time_s and len(times) < max_repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def first_and_steady(call: Callable[[], Any]) -> dict:
    """The first call's time, a second (steady) call's, and their difference: the compile."""
    t0 = time.perf_counter()
    block(call())
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    block(call())
    steady = time.perf_counter() - t0
    return {"first_call_s": first, "steady_call_s": steady, "compile_s": max(first - steady, 0.0)}
