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
from tuning.objective import Objective


class MissingDependencyError(ValueError):
    pass


def run_cmaes(
    objective: Objective, z0, scenarios, *, budget: int, popsize: int, sigma0: float,
    seed: int, dt: float, constraints: dict, progress=None,
) -> tuple[Any, list[dict[str, Any]]]:  # fmt: skip
    """Minimises the batch loss from ``z0`` with at most ``budget`` rollouts.

    Returns the best variables found and a history with one row per generation.
    """
    try:
        import cma
    except ImportError:
        raise MissingDependencyError(
            "--method cmaes needs the 'cma' package: pip install -e '.[cmaes]'"
        ) from None
    x0, unravel = ravel_pytree(z0)
    batch = jax.tree.leaves(scenarios)[0].shape[0]

    @jax.jit
    def evaluate(X):
        def one(x):
            z = unravel(x)
            s = pz.slack(
                objective.param, z, dt=dt, max_pole_dt=constraints["max_pole_dt"],
                min_margin=constraints["min_margin"],
            )  # fmt: skip

            def rollout():
                cost, info = objective.batch_loss(z, scenarios)
                return cost, info.diverged.astype(jnp.int32)

            def skip():
                return jnp.asarray(jnp.nan, x.dtype), jnp.zeros((), jnp.int32)

            cost, diverged = jax.lax.cond(s > 0, rollout, skip)
            return cost, s, diverged

        return jax.lax.map(one, X)

    es = cma.CMAEvolutionStrategy(
        np.asarray(x0), sigma0, {"popsize": popsize, "seed": seed + 1, "verbose": -9}
    )
    history, rollouts, best = [], 0, (np.inf, np.asarray(x0))
    t0 = time.perf_counter()
    while rollouts + popsize * batch <= budget:
        X = np.asarray(es.ask())
        cost, slack, diverged = (np.asarray(v) for v in evaluate(jnp.asarray(X)))
        feasible = slack > 0
        # Every feasible candidate was rolled out: count them all (the loop condition keeps a
        # generation from starting past the budget; the last one may overshoot by < popsize).
        rollouts += int(feasible.sum()) * batch
        f = np.where(feasible & np.isfinite(cost), cost, 1e6 + np.maximum(-slack, 0.0))
        es.tell(list(X), list(f))
        i = int(np.argmin(f))
        if f[i] < best[0] and feasible[i]:
            best = (float(f[i]), X[i])
        history.append({
            "generation": len(history), "best_cost": best[0], "rollouts": rollouts,
            "wall_s": time.perf_counter() - t0, "diverged": int(diverged[i]),
        })  # fmt: skip
        if progress is not None:
            progress(rollouts, budget, best[0])
    return unravel(jnp.asarray(best[1])), history
