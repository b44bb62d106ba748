"""Robust rounds (``training.worst_case_rounds``): tune, search the worst cases of the tuned gains,
add them to the training batch, tune again.

Round 0 is the plain tune of the config. After round ``r`` the ``training.worst_cases``
costliest scenarios of the training batch (the objective's per-scenario cost ``J`` under the
round's gains; a diverged scenario costs the divergence penalty and ranks first) are climbed to a
worst case of the distribution's box by the projected gradient ascent of
``dobjax evaluate --worst-case`` (:func:`tuning.worstcase.ascend`), and the worst cases found join
the training batch of round ``r + 1``, which starts from round ``r``'s gains. Every round keeps
the seed's batch and adds to it, so the last round is tuned on the batch and every worst case
found. The held-out batch and its report are those of a plain tune (the job's start against the
last round's gains); ``history.robust_rounds`` records, per round, the costs of the starts and
of the worst cases found and the held-out mean and worst case (mean RMS error, largest RMS error
and largest ``J``).

The rounds are stages of the job's plan (:mod:`tuning.stages`): a tune, then a
:class:`~tuning.stages.RobustRound` that adds the worst cases, then the next tune; each tune keeps
its checkpoint beside ``out`` (``<out>.round<r>.json.ckpt.npz``), and a resumed job skips the
finished stages.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from dobjax import sampling
from tuning import worstcase
from tuning.objective import NoisyBatch
from tuning.problem import Problem, size


def _row(batch, i: int):
    return jax.tree.map(lambda a: a[i], batch)


def _split(batch):
    """``(scenarios, noise or None)`` of a batch (scenarios, or a NoisyBatch)."""
    return (batch.scenarios, batch.noise) if isinstance(batch, NoisyBatch) else (batch, None)


def _climb(problem: Problem, batch, picks: list[int], gains, goal=None):
    """:func:`tuning.worstcase.ascend` from the scenarios ``picks`` of ``batch`` (with their
    measurement noise), all under ``gains``; ``goal`` as there."""
    scenarios, noise = _split(batch)
    starts = [sampling.unit_of(problem.dist, _row(scenarios, i)) for i in picks]
    noises = None if noise is None else [_row(noise, i) for i in picks]
    return worstcase.ascend(problem, [gains] * len(picks), starts, noises, goal=goal)


def _found(problem: Problem, batch, order: list[int], points):
    """The scenarios at the unit ``points`` found from ``batch``'s scenarios ``order``, with
    those scenarios' measurement noise: a batch like ``batch``."""
    found = jax.vmap(lambda u: sampling.scenario_at(problem.dist, u))(
        jax.tree.map(lambda *a: jnp.stack(a), *points)
    )
    _, noise = _split(batch)
    if noise is not None:
        found = NoisyBatch(found, jax.tree.map(lambda a: a[np.asarray(order)], noise))
    return found


def worst_cases(problem: Problem, z, k: int) -> tuple[Any, dict[str, Any]]:
    """The ``k`` worst cases found from the costliest scenarios of the problem's training batch
    under the variables ``z`` (a batch like it: scenarios, or a
    :class:`~tuning.objective.NoisyBatch`), and what the round records of the search."""
    train = problem.training
    J = problem.per_scenario(z, train)
    order = [int(i) for i in np.lexsort((np.arange(J.size), -J))[:k]]
    gains = jax.tree.map(np.asarray, problem.param.to_gains(z))
    ascents = _climb(problem, train, order, gains)
    found = _found(problem, train, order, [a.u for a in ascents])
    record = {
        "starts": order,
        "start_costs": [float(J[i]) for i in order],
        "found_costs": [a.cost for a in ascents],
        "found_diverged": [a.diverged for a in ascents],
    }
    return found, record


#: The goals whose value is a scenario's own (a mean goal's is the population's).
PER_SCENARIO = ("max", "cvar", "quantile")


def goal_worst_cases(problem: Problem, z, k: int) -> tuple[Any, dict[str, Any]] | None:
    """With goals, the ``k`` worst cases of the goals under the variables ``z``: the goal
    pool's (``training.goal_scenarios``) scenarios that violate a goal most, each climbed to a
    worst case of the distribution's box by the ascent of that goal's normalised value (its
    metric on the input or axis where the scenario is furthest beyond the bound, over the
    bound: :func:`tuning.worstcase.ascend`); a diverged pool scenario ranks first. A scenario's
    value is its largest of ``metric / bound`` over the goals of one scenario (``max``,
    ``cvar``, ``quantile``); None when the problem has none of them (the tracking cost's worst
    cases are then the round's: :func:`worst_cases`). The certificate's scenarios are never
    used: they must stay fresh to certify."""
    goals = [(i, g) for i, g in enumerate(problem.goals) if g.stat in PER_SCENARIO]
    if not goals:
        return None
    pool = problem.pool
    gains = problem.param.to_gains(z)
    m = problem.metrics(gains, pool)
    ok = ~np.asarray(m["diverged"])
    n = ok.size
    value = np.full(n, -np.inf)
    which = [(0, 0)] * n  # per scenario: (goal index, input/axis) of its largest value
    for i, g in goals:
        v = np.asarray(m[g.metric], float) / np.asarray(g.bound, float)
        best = np.argmax(v, axis=1)
        top = v[np.arange(n), best]
        for s in np.flatnonzero(top > value):
            value[s], which[s] = top[s], (i, int(best[s]))
    value = np.where(ok, value, np.inf)
    order = [int(i) for i in np.lexsort((np.arange(n), -value))[:k]]
    gains_np = jax.tree.map(np.asarray, gains)
    found_u, found_value, found_div, climbed = {}, {}, {}, {}
    groups: dict[tuple[int, int], list[int]] = {}
    for s in order:
        groups.setdefault(which[s], []).append(s)
    for (i, j), members in groups.items():
        g = problem.goals[i]
        ascents = _climb(problem, pool, members, gains_np, goal=(g.metric, j, float(g.bound[j])))
        for s, a in zip(members, ascents, strict=True):
            found_u[s], found_value[s], found_div[s] = a.u, a.cost, a.diverged
            climbed[s] = {"goal": i, "index": j}
    found = _found(problem, pool, order, [found_u[s] for s in order])
    record = {
        "searched": "goals",
        "pool_starts": order,
        "climbed": [climbed[s] for s in order],
        "start_values": [float(value[s]) if np.isfinite(value[s]) else None for s in order],
        "found_values": [float(found_value[s]) for s in order],
        "found_diverged": [bool(found_div[s]) for s in order],
    }
    return found, record


def heldout_worst(problem: Problem, z) -> dict[str, Any]:
    """The largest per-scenario cost ``J`` of the held-out batch under ``z`` (the penalty for a
    diverged scenario), and where it is."""
    J = problem.per_scenario(z, problem.heldout)
    i = int(np.argmax(J))
    return {"worst_cost": float(J[i]), "worst_index": i, "mean_cost": float(np.mean(J))}


def round_row(problem: Problem, z, r: int, record: dict) -> dict[str, Any]:
    """Round ``r``'s entry of ``history.robust_rounds``: the size of its training batch, the
    final cost of its tune (``record``, :func:`tuning.stages.record`) and the held-out mean and
    worst case of its gains."""
    tuned = problem.report(problem.param.to_gains(z), problem.heldout)
    return {
        "round": r,
        "training_batch": size(problem.training),
        "final_cost": record["summary"].get("final_cost"),
        "heldout_rms_error": tuned["rms_error"],
        "heldout_max_rms_error": tuned["max_rms_error"],
        "heldout_diverged": tuned["diverged"],
        **heldout_worst(problem, z),
    }
