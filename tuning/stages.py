"""A tuning job as a plan of stages, run one after another with a checkpoint between them.

:func:`plan` reads a config into a list of stages (docs/architecture.md#stages):

- :class:`Tune`: the config's method (:mod:`tuning.methods`) under the one driver
  (:mod:`tuning.driver`) from the current variables, on the current problem;
- :class:`Ideal`: a :class:`Tune` of the ideal loop (``training.continuation``: no control
  period, limit or noise), whose result is also written beside the job's file as a gain file
  of its own (:func:`stage_path`);
- :class:`RobustRound`: the worst cases of the tuned gains (``training.worst_case_rounds``,
  :mod:`tuning.robust`) join the training batch of the next stage;
- with goals (docs/requirements.md): :class:`Unconstrained`, the tune without them
  (``training.goal_continuation``), whose optimum starts the goals' tune; :class:`GoalTune`,
  round ``r`` of the goals: the goal pool measured at the current gains (a chance goal's worst
  scenarios become its goal batch, a mean goal's training mean is shifted to the pool's), then,
  in round 0, the candidate starts screened (the start, the unconstrained optimum, their
  per-axis blends, points of the gains' log box: ``training.starts`` of them kept) and the method
  run from them; in later rounds a tune from the current gains, unless the pool already meets
  the goals; :class:`Certify`, the goals counted on fresh scenarios
  (:mod:`tuning.certificate`).

A stage maps ``(problem, z, state)`` to ``(problem, z, state)``: ``z`` the variables, ``state``
what the job records of its stages (a JSON dict) and the scenarios the rounds added. Stages
compose: a continuation followed by robust rounds is ``[Ideal, Tune, RobustRound, Tune]``.
:func:`run` runs a plan: after each stage it writes the job's state (:func:`plan_path`: the
variables, the added scenarios, the records), so that a resumed job skips the finished stages
and resumes the one it was in from that stage's own checkpoint, bit for bit.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from tuning import config as cfglib
from tuning import driver, gainset, methods
from tuning import goals as goallib
from tuning.problem import GoalBatch, Problem, concat, size

#: The layout of the job's state between stages (``meta["format"]``).
PLAN_FORMAT = "dobjax-plan/1"


def checkpoint_path(out: Path) -> Path:
    """Where the driver keeps the checkpoint of the run that writes ``out``."""
    out = Path(out)
    return out.with_name(out.name + ".ckpt.npz")


def stage_path(out: Path) -> Path:
    """Where ``training.continuation`` writes its first stage's gain file."""
    out = Path(out)
    return out.with_name(f"{out.stem}.ideal{out.suffix or '.json'}")


def round_path(out: Path, r: int, rounds: int) -> Path:
    """Where round ``r`` of ``rounds`` keeps its checkpoint: ``out`` for the last round."""
    out = Path(out)
    if r == rounds:
        return out
    return out.with_name(f"{out.stem}.round{r}{out.suffix or '.json'}")


def plan_path(out: Path) -> Path:
    """Where a job of several stages keeps its state between them."""
    out = Path(out)
    return out.with_name(out.name + ".plan.npz")


def progress_steps(cfg) -> int:
    """The steps one tune reports to ``progress``: iterations, Adam's steps, or CMA-ES's
    evaluations (a generation counts its batch)."""
    spec = methods.get(cfg.optimizer.method)
    return cfglib.budget(cfg) * (cfg.training.batch if spec.counts_rollouts else 1)


class Context:
    """What the runner hands a stage: the job's output, the stage's place in the plan, the
    resume flag, the progress callback (shifted to the stage's share) and ``stop_after``."""

    def __init__(self, out: Path, index: int, resume: bool, progress, stop_after, done: int):
        self.out, self.index, self.resume = Path(out), index, resume
        self.stop_after, self._progress, self._done = stop_after, progress, done

    def progress(self, prefix: str = ""):
        if self._progress is None:
            return None
        done, report = self._done, self._progress
        return lambda d, t, text: report(done + d, t, prefix + text)


@dataclass(frozen=True)
class Tune:
    """The config's method from ``z`` on the problem; ``label`` prefixes its progress and
    ``path`` is the file whose checkpoint it keeps (the job's by default)."""

    label: str = ""
    path_of: Any = None  # out -> the file this stage's checkpoint belongs to

    def steps(self, cfg) -> int:
        return progress_steps(cfg)

    def checkpoint(self, out: Path) -> Path:
        return checkpoint_path(out if self.path_of is None else self.path_of(out))

    def problem(self, problem: Problem) -> Problem:
        return problem

    def run(self, problem: Problem, z, state: dict, ctx: Context):
        problem = self.problem(problem)
        target = ctx.out if self.path_of is None else self.path_of(ctx.out)
        outcome = tune_once(
            problem, z, checkpoint_path(target), resume=ctx.resume,
            progress=ctx.progress(self.label), stop_after=ctx.stop_after,
        )  # fmt: skip
        if outcome is None:
            return None
        tunes = [*state.get("tunes", []), record_of(outcome)]
        return outcome.z, {**state, "tunes": tunes}


@dataclass(frozen=True)
class Ideal(Tune):
    """The continuation's first stage: the ideal loop, its result written to
    :func:`stage_path` as a gain file of its own (a resumed job reads it back)."""

    start: Any = None  # the job's start as the files write variables (None: the paper's)

    def problem(self, problem: Problem) -> Problem:
        return problem.ideal()

    def run(self, problem: Problem, z, state: dict, ctx: Context):
        ideal = self.problem(problem)
        path = stage_path(ctx.out)
        if ctx.resume and path.exists():  # a finished first stage of the same job
            _, zs, _, doc = gainset.read(path, expect_controller=ideal.cfg.controller,
                                         expect_plant=ideal.cfg.plant)  # fmt: skip
            if doc.get("config") == ideal.cfg.to_dict() and doc.get("start") == self.start:
                return zs, {**state, "continuation": _stage_summary(path, doc)}
        outcome = tune_once(ideal, z, checkpoint_path(path), resume=ctx.resume,
                            progress=ctx.progress(), stop_after=ctx.stop_after)  # fmt: skip
        if outcome is None:
            return None
        doc = ideal.document(record_of(outcome), z, outcome.z)
        doc["start"] = self.start
        gainset.write(path, doc)
        checkpoint_path(path).unlink(missing_ok=True)
        _, zs, _, _ = gainset.read(path)
        return zs, {**state, "continuation": _stage_summary(path, doc)}


@dataclass(frozen=True)
class RobustRound:
    """Round ``r`` of the robust rounds: the ``training.worst_cases`` worst cases of the tuned
    gains join the training batch: with goals of one scenario, the goals' worst cases from the
    pool (:func:`tuning.robust.goal_worst_cases`), else the tracking cost's
    (:func:`tuning.robust.worst_cases`)."""

    r: int

    def steps(self, cfg) -> int:
        return 0

    def run(self, problem: Problem, z, state: dict, ctx: Context):
        from tuning import robust

        row = robust.round_row(problem, z, self.r, state["tunes"][-1])
        k = problem.cfg.training.worst_cases
        searched = robust.goal_worst_cases(problem, z, k) if problem.goals else None
        found, record = robust.worst_cases(problem, z, k) if searched is None else searched
        row.update(record)
        extra = found if problem.extra is None else concat(problem.extra, found)
        return z, {**state, "robust_rounds": [*state.get("robust_rounds", []), row],
                   "extra": extra}  # fmt: skip


def _side(out: Path, name: str) -> Path:
    """A stage's own file beside the job's: ``<stem>.<name><suffix>``."""
    out = Path(out)
    return out.with_name(f"{out.stem}.{name}{out.suffix or '.json'}")


def _flat(z) -> list[float]:
    return [float(v) for v in np.asarray(ravel_pytree(z)[0])]


@dataclass(frozen=True)
class Unconstrained:
    """With goals, the tune without them from the start (``training.goal_continuation``): its
    optimum, kept in the state, is a candidate start of the goals' tune."""

    def steps(self, cfg) -> int:
        return progress_steps(cfg)

    def checkpoint(self, out: Path) -> Path:
        return checkpoint_path(_side(out, "unconstrained"))

    def run(self, problem: Problem, z, state: dict, ctx: Context):
        outcome = tune_once(
            problem.without_goals(), z, self.checkpoint(ctx.out), resume=ctx.resume,
            progress=ctx.progress("unconstrained: "), stop_after=ctx.stop_after,
        )  # fmt: skip
        if outcome is None:
            return None
        summary = {k: outcome.summary.get(k) for k in ("iterations", "final_cost")}
        summary.update(reason=outcome.reason, wall_s=outcome.summary["_wall_s"])
        return z, {**state, "unconstrained": _flat(outcome.z), "unconstrained_summary": summary}


#: A chance goal's goal batch holds, per axis/input, the pool's scenarios nearest and beyond the
#: bound: this many times the violations it allows there, at least :data:`TAIL_MIN`.
TAIL_FACTOR = 4
TAIL_MIN = 16
#: A mean goal's margin above the pool's mean, in its standard errors: none. The tuner keeps the
#: pool's mean (``training.goal_scenarios`` plants) at the bound, so a fresh population's mean is
#: within about one standard error of it (under 1% on the default job; docs/requirements.md).
Z_MEAN = 0.0


def pool_goals(problem: Problem) -> bool:
    return any(g.stat in goallib.POOL_STATS for g in problem.goals)


#: Per input, the pool's scenarios with the largest value of a mean goal's metric that the goal
#: batch's tail holds (:meth:`tuning.problem.Problem.mean_shares`).
MEAN_TAIL = 8


def measure(problem: Problem, z, previous: GoalBatch | None = None):
    """The goal pool at the variables ``z``: the :class:`GoalBatch` of the next tune (the tail
    of every chance goal, grown from ``previous``; every mean goal's shift), whether the pool
    already meets every pool goal, and the round's record."""
    gains = problem.param.to_gains(z)
    pool, train = problem.metrics(gains, problem.pool), problem.metrics(gains, problem.training)
    n_pool = int(pool["diverged"].size)
    ok = ~pool["diverged"]
    index = set() if previous is None else set(previous.index)
    chance = {}  # per chance goal: its allowed count and its normalised values on the pool
    for i, g in enumerate(problem.goals):  # the tail: every chance goal's and every mean goal's
        b = np.asarray(g.bound, float)
        if g.stat == "quantile":
            a = goallib.allowed(problem.allowed_rate(g), n_pool)
            v = np.where(ok[:, None], pool[g.metric] / b, goallib.DIVERGED_VALUE)
            chance[i] = a, v
            take = max(TAIL_MIN, math.ceil(TAIL_FACTOR * (a + 1)))
        elif g.stat == "mean":  # the largest values, which move the pool's mean most
            v, take = np.where(ok[:, None], pool[g.metric], -np.inf), MEAN_TAIL
        else:
            continue
        for j in range(v.shape[1]):
            index.update(int(k) for k in np.argsort(-v[:, j], kind="stable")[:take])
    bulk = ok.copy()
    bulk[list(index)] = False
    allow, shift, rows, met = [], [], [], True
    for i, g in enumerate(problem.goals):
        b = np.asarray(g.bound, float)
        row = {**goallib.as_json(g)}
        if g.stat == "quantile":
            a, v = chance[i]
            beyond = np.sum(v > 1.0, axis=0)
            row.update(allowed=a, beyond=beyond.tolist(),
                       violations=int(np.sum(np.any(v > 1.0, axis=1))))  # fmt: skip
            met &= bool(np.all(beyond <= a))
            allow.append(a)
            shift += [0.0] * len(b)
        elif g.stat == "mean":
            m = pool[g.metric][ok]
            mean, std = m.mean(axis=0), m.std(axis=0, ddof=1)
            margin = Z_MEAN * std / np.sqrt(max(len(m), 1))
            t_ok = ~train["diverged"]
            # the training batch stands for the pool less the tail (Problem.mean_shares)
            rest = pool[g.metric][bulk].mean(axis=0) if bulk.any() else mean
            d = rest + margin - train[g.metric][t_ok].mean(axis=0)
            row.update(pool_mean=mean.tolist(), margin=margin.tolist(), shift=d.tolist())
            met &= bool(np.all(mean + margin <= b))
            allow.append(0.0)
            shift += d.tolist()
        else:
            allow.append(0.0)
            shift += [0.0] * len(b)
        rows.append(row)
    index = tuple(sorted(index))
    tail = None
    if index:
        tail = jax.tree.map(lambda a: jnp.asarray(a)[np.asarray(index)], problem.pool)
    gb = GoalBatch(tail, index, tuple(float(a) for a in allow), tuple(float(v) for v in shift))
    record = {"pool": n_pool, "tail": len(index), "met_on_pool": met, "goals": rows}
    return gb, met, record


def goal_batch_of(problem: Problem, entry: dict | None) -> GoalBatch | None:
    """The :class:`GoalBatch` a state records (its tail's indices in the pool)."""
    if entry is None:
        return None
    index = tuple(int(i) for i in entry["index"])
    tail = None
    if index:
        tail = jax.tree.map(lambda a: jnp.asarray(a)[np.asarray(index)], problem.pool)
    return GoalBatch(tail, index, tuple(entry["allow"]), tuple(entry["shift"]))


def _goal_entry(gb: GoalBatch) -> dict:
    return {"index": list(gb.index), "allow": list(gb.allow), "shift": list(gb.shift)}


#: The bandwidth factors of the per-axis designs the goals' start is composed from: the plant's
#: per-axis start (the paper's design on every axis, :data:`tuning.registry.Entry.per_axis`) with
#: every pole of an axis scaled by the factor.
BANDWIDTHS = (0.25, 0.35, 0.5, 0.7, 1.0, 1.4, 2.0, 2.8, 4.0)


class _Screen(NamedTuple):
    """One evaluation of candidate points on the goal problem (host arrays, one row each)."""

    feasible: np.ndarray  # within the structural constraints
    diverged: np.ndarray  # training scenarios that diverged
    violation: np.ndarray  # the goals' total shortfall (0: every goal met)
    error: np.ndarray  # (S, n) each axis's weighted squared RMS error
    short: np.ndarray  # (S, k) each goal constraint's shortfall (0 where it holds)


def _screen(problem: Problem, unravel, X: np.ndarray) -> _Screen:
    con = jax.jit(jax.vmap(lambda x: problem.constraints(unravel(x))))
    train = problem.training
    Xj = jnp.asarray(X)
    if problem.goal_loss is not None:
        _, info, c = jax.jit(jax.vmap(lambda x: problem.goal_loss(unravel(x), train)))(Xj)
        short = np.maximum(-np.asarray(c), 0.0)
    else:
        _, info = jax.jit(jax.vmap(lambda x: problem.batch_loss(unravel(x), train)))(Xj)
        short = np.zeros((len(X), 0))
    w = np.asarray(problem.weights[0])[None, :]
    return _Screen(np.all(np.asarray(con(Xj)) > 0, axis=1), np.asarray(info.diverged),
                   short.sum(axis=1), w * np.asarray(info.rms_error) ** 2, short)  # fmt: skip


def _score(ev: _Screen, i: int, rows=None, axis: int | None = None) -> tuple:
    """Within the constraints and not diverging, then the goals met, then the lowest
    violation, then the lowest error: of the goal constraints ``rows`` (a mask; all of them by
    default) and of ``axis`` (all axes by default)."""
    v = float(ev.violation[i] if rows is None else ev.short[i][rows].sum())
    e = float(ev.error[i].sum() if axis is None else ev.error[i, axis])
    return (not ev.feasible[i], int(ev.diverged[i]) > 0, v > 0, v if v > 0 else e)


def _tracking_mask(z) -> np.ndarray:
    """Which of ``z``'s flat variables (:func:`jax.flatten_util.ravel_pytree`'s order) are the
    tracking gains (the leaf ``log_k`` of every controller's parameterisation)."""
    parts = []
    for path, leaf in jax.tree_util.tree_flatten_with_path(z)[0]:
        name = getattr(path[-1], "name", getattr(path[-1], "key", None)) if path else None
        parts.append(np.full(np.size(leaf), name == "log_k"))
    return np.concatenate(parts) if parts else np.zeros(0, bool)


def candidates(problem: Problem, z, state: dict, count: int) -> tuple[Any, np.ndarray, list]:
    """The starts of the goals' tune, composed axis by axis (the goals of input ``i`` depend
    mostly on the gains of axis ``i``, which it drives).

    Each axis's candidate designs are the start's, the unconstrained optimum's, the per-axis
    designs of :data:`BANDWIDTHS`, their tracking loops under the unconstrained optimum's
    observer and weights (a slower loop on a fast observer: the basin where a variation goal
    and the tracking error meet best) and points of the gains' log box around the start
    (``training.start_spread``), each tried in the loop of the others' base (the unconstrained
    optimum where there is one, else the start), in one evaluation on the goal problem. The
    compositions of every axis's best (and of one axis's second best with the others' best) are
    evaluated next; of all these points the best ``training.starts`` are kept, by
    :func:`_score`. Returns the first as variables, the others as flat points, and a record of
    every candidate."""
    from dobjax.design import DesignError
    from tuning import registry

    cfg = problem.cfg
    x0, unravel = ravel_pytree(z)
    x0 = np.asarray(x0)
    n = problem.spec.plant.dof
    axis = problem.variable_axes(z)
    designs = [("start", x0)]
    if "unconstrained" in state:
        designs.append(("unconstrained", np.asarray(state["unconstrained"])))
    base_label, base = designs[-1]
    entry = registry.get(cfg.controller)
    tracking = _tracking_mask(z)
    if entry.per_axis is not None:
        for r in BANDWIDTHS:
            try:  # a design whose correction gain has no solution (Eq. 5) is no candidate
                zr = problem.param.from_gains(entry.per_axis((r,) * n))
            except DesignError:
                continue
            xr = np.asarray(ravel_pytree(zr)[0])
            designs.append((f"bandwidth {r:g}", xr))
            if "unconstrained" in state and tracking.any():
                # the per-axis tracking loop of that bandwidth under the unconstrained
                # optimum's observer and weights
                mix = np.where(tracking, xr, designs[1][1])
                designs.append((f"bandwidth {r:g} tracking, unconstrained observer", mix))
    con = jax.jit(jax.vmap(lambda x: problem.constraints(unravel(x))))
    rng = np.random.default_rng([cfg.seed, 0xB0C5])
    spread = cfg.training.start_spread
    for i in range(max(count - 1, 0)):
        trial = x0 + rng.uniform(-spread, spread, x0.size)
        for _ in range(30):  # halved towards the start until within the constraints
            if np.all(np.asarray(con(jnp.asarray(trial[None])))[0] > 0):
                break
            trial = x0 + 0.5 * (trial - x0)
        designs.append((f"box {i + 1}", trial))
    labels = [("all", base_label)]
    points = [base]
    for a in range(n):
        for label, d in designs:
            labels.append((problem.spec.axes[a], label))
            points.append(np.where(axis == a, d, base))
    single = _screen(problem, unravel, np.stack(points))
    row_axes = np.asarray(problem.goal_row_axes(), int)
    ranked = []
    for a in range(n):  # each axis by its own goals (input a drives axis a) and its own error
        mine = [i for i, (ax, _) in enumerate(labels) if ax == problem.spec.axes[a]]
        ranked.append(sorted(mine, key=lambda i, a=a: _score(single, i, row_axes == a, a)))

    def compose(pick):
        x = base.copy()
        for a, i in enumerate(pick):
            x = np.where(axis == a, points[i], x)
        return x

    picks = [[r[0] for r in ranked]]
    picks += [[r[1] if b == a else r[0] for b, r in enumerate(ranked)] for a in range(n)]
    composed = [compose(pk) for pk in picks]
    both = _screen(problem, unravel, np.stack(composed))
    ev = _Screen(*(np.concatenate([u, v]) for u, v in zip(single, both, strict=True)))
    labels += [("all", f"composition {j + 1}") for j in range(len(composed))]
    points += composed
    # the first start is the composition of every axis's best (the feasibility phase brings an
    # axis whose goals it still misses inside), unless it leaves the structural constraints or
    # diverges; the others are the best of every point by every goal and axis
    first = len(single.feasible)
    kept = [first] if ev.feasible[first] and not ev.diverged[first] else []
    for i in sorted(range(len(points)), key=lambda i: _score(ev, i)):
        if len(kept) < count and not any(np.array_equal(points[i], points[j]) for j in kept):
            kept.append(i)
    record = [{"axis": ax, "design": label, "feasible": bool(ev.feasible[i]),
               "diverged": int(ev.diverged[i]), "violation": float(ev.violation[i]),
               "error": float(ev.error[i].sum()),
               **({"start": kept.index(i)} if i in kept else {})}
              for i, (ax, label) in enumerate(labels)]  # fmt: skip
    rest = np.asarray([points[i] for i in kept[1:]]).reshape(-1, x0.size)
    return unravel(jnp.asarray(points[kept[0]])), rest, record


def _budgeted_config(cfg):
    """The config of a goal round's tune: the method's budget at most
    ``training.goal_iterations``."""
    import dataclasses as dc

    section, key = methods.get(cfg.optimizer.method).budget
    now = getattr(getattr(cfg, section), key)
    cap = cfg.training.goal_iterations
    if now <= cap:
        return cfg
    return dc.replace(cfg, **{section: dc.replace(getattr(cfg, section), **{key: cap})})


def _budgeted(problem: Problem) -> Problem:
    """The problem with the goal round's budget (:func:`_budgeted_config`)."""
    cfg = _budgeted_config(problem.cfg)
    if cfg is problem.cfg:
        return problem
    return Problem(cfg, extra=problem.extra, goal_batch=problem.goal_batch)


@dataclass(frozen=True)
class GoalTune:
    """Round ``r`` of the goals (module docstring)."""

    r: int
    final: bool = False  # the job's last tune: its checkpoint is the job's

    def steps(self, cfg) -> int:
        return progress_steps(_budgeted_config(cfg))

    def checkpoint(self, out: Path) -> Path:
        return checkpoint_path(out if self.final else _side(out, f"goals{self.r}"))

    def run(self, problem: Problem, z, state: dict, ctx: Context):
        if state.get("goals_met_on_pool"):  # an earlier round's pool met them: nothing to do
            return z, state
        rounds = list(state.get("goal_rounds", []))
        gb, settled, record = None, False, None
        if pool_goals(problem):
            at = z
            if self.r == 0 and "unconstrained" in state:
                at = ravel_pytree(z)[1](jnp.asarray(state["unconstrained"]))
            gb, settled, record = measure(problem, at, problem.goal_batch)
            record = {"round": self.r, "at": "unconstrained" if at is not z else "tuned",
                      **record}  # fmt: skip
            problem = problem.with_goal_batch(gb)
        if self.r > 0 and settled:
            rounds.append({**record, "tuned": False})
            return z, {**state, "goal_rounds": rounds, "goals_met_on_pool": True}
        starts, screened = None, None
        if self.r == 0:
            count = problem.cfg.training.starts
            z, starts, screened = candidates(problem, z, state, count)
            starts = starts if len(starts) else None
            if gb is not None:  # the pool again at the start composed: its tail and shifts
                gb, _, again = measure(problem, z, gb)
                record = {**record, "at_start": again}
                problem = problem.with_goal_batch(gb)
        outcome = tune_once(
            _budgeted(problem), z, self.checkpoint(ctx.out), resume=ctx.resume,
            progress=ctx.progress(f"goals {self.r}: "), stop_after=ctx.stop_after,
            starts=starts,
        )  # fmt: skip
        if outcome is None:
            return None
        new = {**state, "tunes": [*state.get("tunes", []), record_of(outcome)]}
        sm = outcome.summary
        new["goal_tunes"] = [*state.get("goal_tunes", []), {
            "round": self.r, "iterations": sm.get("iterations"), "reason": outcome.reason,
            "final_cost": sm.get("final_cost"), "final_violation": sm.get("final_violation"),
            "starts": sm.get("starts"), "wall_s": sm["_wall_s"],
        }]  # fmt: skip
        if record is not None:
            new["goal_rounds"] = [*rounds, {**record, "tuned": True}]
            new["goal_batch"] = _goal_entry(gb)
        if screened is not None:
            new["starts"] = screened
        return outcome.z, new


@dataclass(frozen=True)
class Certify:
    """The goals counted on the certificate's fresh scenarios (:func:`certify`)."""

    def steps(self, cfg) -> int:
        return 0

    def run(self, problem: Problem, z, state: dict, ctx: Context):
        return z, {**state, "certificate": certify(problem, z)}


def certify(problem: Problem, z) -> list[dict]:
    """Every goal of the problem on ``certificate.scenarios`` fresh scenarios of
    ``certificate.seed``, drawn and simulated as ``dobjax evaluate --seed`` draws and simulates
    its own (:mod:`tuning.evaluate`, one forward batch in compiled chunks): per goal, the
    scenarios that violate it and the Clopper-Pearson bound at ``certificate.confidence``; a
    chance goal's certificate (met when the bound is at most ``1 - alpha``), a mean goal's mean
    with its 99% interval."""
    import dataclasses as dc

    from tuning.evaluate import engine as eng
    from tuning.evaluate import statistics

    cfg, c = problem.cfg, problem.cfg.certificate
    ev = dc.replace(cfg.evaluation, seed=c.seed, scenarios=c.scenarios)
    engine = eng.Engine(Problem(dc.replace(cfg, evaluation=ev)))
    gains = jax.tree.map(lambda v: jnp.asarray(np.asarray(v, float)), problem.param.to_gains(z))
    res = eng.run(engine, [eng.GainSet("tuned", "tuned", gains)], c.scenarios,
                  chunk=ev.chunk, budget_mib=ev.memory_budget_mib)  # fmt: skip
    return statistics.goal_bounds(res, 0, c.confidence, c.seed)


def plan(cfg, start_json=None) -> list:
    """The stages of a config's job (module docstring); ``start_json`` is the job's start as
    files write variables (None: the paper's gains), which a continuation's stage file
    records."""
    stages: list = []
    t = cfg.training
    rounds = t.worst_case_rounds
    if t.continuation:
        stages.append(Ideal(start=start_json))
    goals = tuple(cfg.parsed["goals"])
    if not goals:
        if not rounds:
            return [*stages, Tune()]
        for r in range(rounds + 1):
            stages.append(Tune(label=f"round {r}: ",
                               path_of=lambda out, r=r: round_path(out, r, rounds)))  # fmt: skip
            if r < rounds:
                stages.append(RobustRound(r))
        return stages
    if t.goal_continuation:
        stages.append(Unconstrained())
    extra = t.goal_rounds if any(g.stat in goallib.POOL_STATS for g in goals) else 0
    for r in range(extra + 1):
        stages.append(GoalTune(r, final=(r == extra and not rounds)))
    for r in range(rounds):
        stages.append(RobustRound(r))
        stages.append(Tune(label=f"round {r + 1}: ",
                           path_of=lambda out, r=r: round_path(out, r + 1, rounds)))  # fmt: skip
    return [*stages, Certify()]


def total_steps(cfg, stages: list) -> int:
    """The progress of a whole job: its stages' steps."""
    return sum(s.steps(cfg) for s in stages)


def tune_once(problem: Problem, z0, checkpoint: Path, *, resume=False, progress=None,
              stop_after=None, starts=None) -> driver.Outcome | None:  # fmt: skip
    """The config's method on the problem from ``z0`` (and the flat points ``starts`` beside
    it, for a method that runs several) under the driver: checkpoints at ``checkpoint``, its
    ``wall_s`` in the summary (the compile included)."""
    cfg = problem.cfg
    problem.check_start(z0)
    t0 = time.perf_counter()
    spec = methods.get(cfg.optimizer.method)
    method = spec.make(problem, z0) if starts is None else spec.make(problem, z0, starts=starts)
    outcome = driver.run(
        method, checkpoint=checkpoint,
        fingerprint=fingerprint(cfg, z0, problem.extra, problem.goal_batch, starts),
        checkpoint_every=cfg.optimizer.checkpoint_every, resume=resume, progress=progress,
        stop_after=stop_after,
    )  # fmt: skip
    if outcome is None:
        return None
    return outcome._replace(summary={**outcome.summary, "_wall_s": time.perf_counter() - t0})


def fingerprint(cfg, z0, extra=None, goal_batch=None, starts=None) -> str:
    """The identity of a run: the config, the start and any scenarios added to the batch, the
    goal batch and the other starts (a checkpoint of another is refused)."""
    blob = json.dumps({"config": cfg.to_dict(), "z0": gainset.variables_to_json(z0)},
                      sort_keys=True)  # fmt: skip
    h = hashlib.sha256(blob.encode())
    if extra is not None:
        from tuning.programs import batch_digest

        h.update(batch_digest(extra).encode())
    if goal_batch is not None:
        h.update(json.dumps(_goal_entry(goal_batch)).encode())
    if starts is not None:
        h.update(np.ascontiguousarray(np.asarray(starts, float)).tobytes())
    return h.hexdigest()[:16]


def record_of(outcome: driver.Outcome) -> dict:
    """What the job keeps of a finished tune: its summary (with ``wall_s``), history and the
    reason it ended."""
    summary = dict(outcome.summary)
    wall = summary.pop("_wall_s")
    return {"summary": summary, "history": outcome.history, "wall_s": wall,
            "reason": outcome.reason}  # fmt: skip


def _stage_summary(path: Path, doc: dict) -> dict:
    h = doc["history"]
    return {
        "file": path.name,
        "iterations": h.get("iterations", len(h["per_step"])),
        "final_cost": h.get("final_cost"),
        "reason": h.get("reason"),
        "wall_s": h["wall_s"],
        "heldout_ideal": doc["heldout"]["tuned"]["rms_error"],
    }


# ----------------------------------------------------------------------------- the runner


def run(problem: Problem, stages: list, z0, *, out: Path, resume=False, progress=None,
        stop_after=None):  # fmt: skip
    """Runs the stages from ``z0``; returns ``(problem, z, state)`` at the end, or None when
    ``stop_after`` interrupted a stage. A job of several stages keeps its state between them
    at :func:`plan_path` (removed at the end)."""
    cfg = problem.cfg
    state: dict = {}
    z, first, done = z0, 0, 0
    keep = len(stages) > 1
    path = plan_path(out)
    key = fingerprint(cfg, z0)
    if keep and resume and path.exists():
        first, z, state = _load(path, key, problem, z0)
        done = total_steps(cfg, stages[:first])
    for i in range(first, len(stages)):
        stage = stages[i]
        current = _current(problem, state)
        ctx = Context(out, i, resume, progress, stop_after, done)
        result = stage.run(current, z, state, ctx)
        if result is None:
            return None
        z, state = result
        done += stage.steps(cfg)
        if keep and i < len(stages) - 1:
            _save(path, key, i + 1, z, state)
    path.unlink(missing_ok=True)
    for stage in stages:  # the stages' own checkpoints; the job's is the caller's to remove
        side = getattr(stage, "checkpoint", None)
        if side is not None and side(out) != checkpoint_path(out):
            side(out).unlink(missing_ok=True)
    return _current(problem, state), z, state


def _current(problem: Problem, state: dict) -> Problem:
    """The problem of the state: its added scenarios and its goal batch."""
    if state.get("extra") is not None:
        problem = problem.with_extra(state["extra"])
    if state.get("goal_batch") is not None:
        problem = problem.with_goal_batch(goal_batch_of(problem, state["goal_batch"]))
    return problem


def _save(path: Path, key: str, index: int, z, state: dict) -> None:
    arrays = {f"z.{i}": np.asarray(v) for i, v in enumerate(jax.tree.leaves(z))}
    extra = state.get("extra")
    if extra is not None:
        arrays.update({f"extra.{i}": np.asarray(v) for i, v in enumerate(jax.tree.leaves(extra))})
    meta = {"format": PLAN_FORMAT, "index": index,
            "state": {k: v for k, v in state.items() if k != "extra"},
            "extra": extra is not None}  # fmt: skip
    driver.save(path, "plan", key, [], 0.0, meta, arrays)


def _load(path: Path, key: str, problem: Problem, z0):
    """The stage to go on from, the variables and the state a :func:`_save` wrote."""

    def read():
        saved = driver.load(path, key)
        meta = saved.meta
        if meta.get("format") != PLAN_FORMAT:
            raise KeyError("format")
        leaves, treedef = jax.tree.flatten(z0)
        z = jax.tree.unflatten(
            treedef,
            [np.array(driver.array(saved.arrays, f"z.{i}", v)) for i, v in enumerate(leaves)],
        )
        state = dict(meta["state"])
        if meta["extra"]:
            like = problem.sample(jax.random.PRNGKey(0), 1)
            n = sum(1 for k in saved.arrays if k.startswith("extra."))
            leaves, treedef = jax.tree.flatten(like)
            if n != len(leaves):
                raise ValueError(f"{n} arrays of added scenarios, expected {len(leaves)}")
            state["extra"] = jax.tree.unflatten(
                treedef, [jnp.asarray(saved.arrays[f"extra.{i}"]) for i in range(n)]
            )
        return int(meta["index"]), z, state

    return driver._read(path, read)


__all__ = ["Ideal", "RobustRound", "Tune", "plan", "run", "size"]
