"""Gradient-free baseline: CMA-ES (the ``cma`` package, optional extra ``[cmaes]``).

Same objective, same parameterisation, same training batch and the same rollout budget as the
gradient tuner: candidates that violate the constraints are ranked last without a rollout, and
each feasible candidate costs one rollout per training scenario.

:class:`Tuner` is the method as :mod:`tuning.driver` runs it, one generation a step. The
strategy draws from a random generator of its own (seeded from the config's seed, as ``cma``
seeds numpy's global one), so that its state, pickled into the checkpoint with the strategy,
is the whole of the run's randomness: a resumed run repeats the uninterrupted one exactly.
"""

from __future__ import annotations

import pickle
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from tuning import driver
from tuning import parameterisation as pz
from tuning.errors import UserError
from tuning.keys import SPREAD, SPREAD_MAX, Number, Section, key
from tuning.methods.spec import Spec

#: Generations without a feasible candidate after which a run gives up (reason
#: ``"no_feasible"``) rather than loop forever.
MAX_INFEASIBLE_GENERATIONS = 1000
#: With goals, a rolled-out candidate that misses one is ranked at this plus its violation:
#: after every candidate that meets them (a cost below it), before the unevaluated ones (1e6).
GOAL_RANK = 5e5


class MissingDependencyError(UserError, ValueError):
    pass


@dataclass(frozen=True)
class CmaesConfig(Section):
    popsize: int = key(8, Number(positive=True, whole=True, at_least=2), "CMA-ES's population")
    sigma0: float = key(
        0.3,
        Number(positive=True, within=(0.0, SPREAD_MAX, SPREAD)),
        "CMA-ES's initial standard deviation of the free variables",
    )


class State(NamedTuple):
    """The driver's state of a CMA-ES run after a generation. ``es`` is the
    ``cma.CMAEvolutionStrategy`` (with its random generator), which a step updates in place."""

    es: Any
    generations: int
    rollouts: int
    best_cost: float  # the best cost of a rolled-out candidate (inf: none yet)
    best_x: np.ndarray  # its variables (the start until there is one)
    feasible: bool  # whether the last generation had a feasible candidate


class Tuner:
    """CMA-ES as a :class:`tuning.driver.Method`: one generation a step, within ``budget``
    rollouts.

    History rows: ``cost`` is the best so far (``None`` before a feasible candidate was rolled
    out), ``diverged`` the diverged training scenarios of the generation's best candidate;
    :attr:`total` and the progress count rollouts. Needs the ``cma`` package (a one-line
    :class:`MissingDependencyError` without it).
    """

    name = "cmaes"

    def __init__(
        self, objective, z0, scenarios, *, budget: int, popsize: int, sigma0: float, seed: int,
        constraints,
    ):  # fmt: skip
        try:
            import cma
        except ImportError:
            raise MissingDependencyError(
                "--method cmaes needs the 'cma' package: pip install -e '.[cmaes]'"
            ) from None
        self._cma = cma
        self.total, self.popsize, self.sigma0, self.seed = budget, popsize, sigma0, seed
        self.x0, self._unravel = ravel_pytree(z0)
        self.batch = jax.tree.leaves(scenarios)[0].shape[0]
        self._objective, self._scenarios, self._constraints = objective, scenarios, constraints

    def compile(self) -> None:
        objective, scenarios, unravel = self._objective, self._scenarios, self._unravel
        c = self._constraints
        goal_loss = objective.goal_loss

        def slack_of(x):
            return pz.slack(objective.param, unravel(x), max_pole=c.max_pole,
                            min_margin=c.min_margin)  # fmt: skip

        slacks = jax.jit(jax.vmap(slack_of))

        @jax.jit
        def evaluate(X, run):
            """Rolls out the candidates where ``run`` holds (one after the other); NaN elsewhere."""

            def one(args):
                x, r = args

                def rollout():
                    if goal_loss is not None:  # the goals' violation from the same rollout
                        cost, info, gc = goal_loss(unravel(x), scenarios)
                        short = jnp.sum(jnp.maximum(-gc, 0.0))
                        return cost, info.diverged.astype(jnp.int32), short
                    cost, info = objective.batch_loss(unravel(x), scenarios)
                    return cost, info.diverged.astype(jnp.int32), jnp.zeros((), x.dtype)

                def skip():
                    nan = jnp.asarray(jnp.nan, x.dtype)
                    return nan, jnp.zeros((), jnp.int32), nan

                return jax.lax.cond(r, rollout, skip)

            return jax.lax.map(one, (X, run))

        X0 = jnp.tile(jnp.asarray(self.x0), (self.popsize, 1))
        self._slacks = slacks.lower(X0).compile()
        self._evaluate = evaluate.lower(X0, jnp.zeros(self.popsize, bool)).compile()

    def init(self) -> State:
        # cma seeds numpy's global generator with "seed" and draws from it; the same draws from
        # a generator of the strategy's own, which pickles with it
        rng = np.random.RandomState(self.seed + 1)
        es = self._cma.CMAEvolutionStrategy(
            np.asarray(self.x0), self.sigma0,
            {"popsize": self.popsize, "seed": np.nan, "randn": rng.randn, "verbose": -9},
        )  # fmt: skip
        return State(es, 0, 0, np.inf, np.asarray(self.x0), True)

    def done(self, state: State) -> str | None:
        if state.rollouts + self.batch > self.total:
            return "budget"
        if not state.feasible and state.generations > MAX_INFEASIBLE_GENERATIONS:
            return "no_feasible"
        return None

    def step(self, state: State) -> tuple[State, driver.Step]:
        es, rollouts, batch = state.es, state.rollouts, self.batch
        X = np.asarray(es.ask())
        slack = np.asarray(self._slacks(jnp.asarray(X)))
        feasible = slack > 0
        # Roll out feasible candidates while the budget lasts; the rest rank last, unevaluated.
        allowed = (self.total - rollouts) // batch
        run = feasible & (np.cumsum(feasible) <= allowed)
        cost, diverged, short = (
            np.asarray(v) for v in self._evaluate(jnp.asarray(X), jnp.asarray(run))
        )
        rollouts += int(run.sum()) * batch
        f = np.where(run & np.isfinite(cost), cost, 1e6 + np.maximum(-slack, 0.0))
        if self._objective.goal_loss is not None:
            # a candidate that misses a goal ranks after every one that meets them all, by its
            # violation (sum of the constraints' shortfalls), and before the unevaluated ones
            miss = run & np.isfinite(cost) & ~(short <= 0.0)
            f = np.where(miss, GOAL_RANK + np.minimum(np.nan_to_num(short, nan=1e5), 1e5), f)
        es.tell(list(X), list(f))
        i = int(np.argmin(f))
        best_cost, best_x = state.best_cost, state.best_x
        if f[i] < best_cost and run[i]:
            best_cost, best_x = float(f[i]), X[i]
        row = {
            "generation": state.generations, "rollouts": rollouts,
            "cost": self._shown(best_cost), "diverged": int(diverged[i]),
        }  # fmt: skip
        new = State(es, state.generations + 1, rollouts, best_cost, best_x, bool(feasible.any()))
        return new, driver.Step(row, new.generations, rollouts, f"cost {best_cost:.4g}")

    def _shown(self, best: float) -> float | None:
        """The best merit as a cost: None before a candidate was rolled out, and, with goals,
        while none met them (the merit is then :data:`GOAL_RANK` plus the violation)."""
        if not np.isfinite(best) or (self._objective.goal_loss is not None and best >= GOAL_RANK):
            return None
        return best

    def result(self, state: State) -> tuple[Any, dict[str, Any]]:
        summary = {
            "method": "cmaes",
            "generations": state.generations,
            "rollouts": state.rollouts,
            "initial_cost": None,
            "final_cost": self._shown(state.best_cost),
        }
        return self._unravel(jnp.asarray(state.best_x)), summary

    def save(self, state: State) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        blob = np.frombuffer(pickle.dumps(state.es), np.uint8)
        meta = {"generations": state.generations, "rollouts": state.rollouts,
                "best_cost": state.best_cost, "feasible": state.feasible}  # fmt: skip
        return {"es": blob, "best_x": np.asarray(state.best_x)}, meta

    def load(self, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> State:
        # the checkpoint is the run's own file (its fingerprint was checked): unpickling it is
        # as safe as the folder it sits in
        es = pickle.loads(arrays["es"].tobytes())
        best_x = np.array(driver.array(arrays, "best_x", self.x0))
        return State(es, int(meta["generations"]), int(meta["rollouts"]),
                     float(meta["best_cost"]), best_x, bool(meta["feasible"]))  # fmt: skip


# ----------------------------------------------------------------------------- the method spec


def make(problem, z0) -> Tuner:
    """CMA-ES on the problem's training batch from the variables ``z0``, within the rollouts of
    ``optimizer.steps`` Adam steps."""
    cfg = problem.cfg
    return Tuner(
        problem, z0, problem.training, budget=cfg.optimizer.steps * cfg.training.batch,
        popsize=cfg.cmaes.popsize, sigma0=cfg.cmaes.sigma0, seed=cfg.seed,
        constraints=cfg.constraints,
    )  # fmt: skip


SPEC = Spec(
    "cmaes", "CMA-ES (the cma package), gradient-free, within the rollouts of "
    "optimizer.steps Adam steps", make, budget=("optimizer", "steps"), section="cmaes",
    settings=CmaesConfig, section_doc="CMA-ES",
    parallel=lambda cfg: (cfg.cmaes.popsize, f", population {cfg.cmaes.popsize}"),
    forward_only=True, counts_rollouts=True,
)  # fmt: skip
