"""Gradient-free baseline: CMA-ES (the ``cma`` package, optional extra ``[cmaes]``).

Same objective, same parameterisation, same training batch and the same rollout budget as the
gradient tuner: candidates that violate the constraints are ranked last without a rollout, and
each feasible candidate costs one rollout per training scenario.
"""

from __future__ import annotations

import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from tuning import parameterisation as pz
from tuning.errors import UserError
from tuning.objective import Objective
from tuning.schema import ConstraintsConfig


class MissingDependencyError(UserError, ValueError):
    pass


def run_cmaes(
    objective: Objective, z0, scenarios, *, budget: int, popsize: int, sigma0: float,
    seed: int, constraints: ConstraintsConfig, progress=None,
) -> tuple[Any, list[dict[str, Any]], float]:  # fmt: skip
    """Minimises the batch loss from ``z0`` with at most ``budget`` rollouts.

    Returns the best variables found, a history with one row per generation (``cost`` is the
    best so far; ``wall_s`` counts from after the compile, as for every method) and the
    seconds spent compiling.
    """
    try:
        import cma
    except ImportError:
        raise MissingDependencyError(
            "--method cmaes needs the 'cma' package: pip install -e '.[cmaes]'"
        ) from None
    x0, unravel = ravel_pytree(z0)
    batch = jax.tree.leaves(scenarios)[0].shape[0]

    def slack_of(x):
        return pz.slack(
            objective.param, unravel(x), max_pole=constraints.max_pole,
            min_margin=constraints.min_margin,
        )  # fmt: skip

    slacks = jax.jit(jax.vmap(slack_of))

    @jax.jit
    def evaluate(X, run):
        """Rolls out the candidates where ``run`` holds (one after the other); NaN elsewhere."""

        def one(args):
            x, r = args

            def rollout():
                cost, info = objective.batch_loss(unravel(x), scenarios)
                return cost, info.diverged.astype(jnp.int32)

            def skip():
                return jnp.asarray(jnp.nan, x.dtype), jnp.zeros((), jnp.int32)

            return jax.lax.cond(r, rollout, skip)

        return jax.lax.map(one, (X, run))

    X0 = jnp.tile(jnp.asarray(x0), (popsize, 1))
    tc = time.perf_counter()
    slacks = slacks.lower(X0).compile()
    evaluate = evaluate.lower(X0, jnp.zeros(popsize, bool)).compile()
    compile_s = time.perf_counter() - tc
    es = cma.CMAEvolutionStrategy(
        np.asarray(x0), sigma0, {"popsize": popsize, "seed": seed + 1, "verbose": -9}
    )
    history, rollouts, best = [], 0, (np.inf, np.asarray(x0))
    t0 = time.perf_counter()
    while rollouts + batch <= budget:
        X = np.asarray(es.ask())
        slack = np.asarray(slacks(jnp.asarray(X)))
        feasible = slack > 0
        # Roll out feasible candidates while the budget lasts; the rest rank last, unevaluated.
        allowed = (budget - rollouts) // batch
        run = feasible & (np.cumsum(feasible) <= allowed)
        cost, diverged = (np.asarray(v) for v in evaluate(jnp.asarray(X), jnp.asarray(run)))
        rollouts += int(run.sum()) * batch
        f = np.where(run & np.isfinite(cost), cost, 1e6 + np.maximum(-slack, 0.0))
        es.tell(list(X), list(f))
        i = int(np.argmin(f))
        if f[i] < best[0] and run[i]:
            best = (float(f[i]), X[i])
        history.append({
            "generation": len(history), "rollouts": rollouts,
            "cost": best[0] if np.isfinite(best[0]) else None,
            "wall_s": time.perf_counter() - t0, "diverged": int(diverged[i]),
        })  # fmt: skip
        if progress is not None:
            progress(rollouts, budget, best[0])
        if not feasible.any() and len(history) > 1000:
            break  # no feasible candidate for a long time: give up rather than loop forever
    return unravel(jnp.asarray(best[1])), history, compile_s
