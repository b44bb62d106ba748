"""A tuning job as a plan of stages, run one after another with a checkpoint between them.

:func:`plan` reads a config into a list of stages (docs/architecture.md#stages):

- :class:`Tune`: the config's method (:mod:`tuning.methods`) under the one driver
  (:mod:`tuning.driver`) from the current variables, on the current problem;
- :class:`Ideal`: a :class:`Tune` of the ideal loop (``training.continuation``: no control
  period, limit or noise), whose result is also written beside the job's file as a gain file
  of its own (:func:`stage_path`);
- :class:`RobustRound`: the worst cases of the tuned gains (``training.worst_case_rounds``,
  :mod:`tuning.robust`) join the training batch of the next stage.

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
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from tuning import config as cfglib
from tuning import driver, gainset, methods
from tuning.problem import Problem, concat, size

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
        tunes = [*state.get("tunes", []), record(outcome)]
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
        doc = ideal.document(record(outcome), z, outcome.z)
        doc["start"] = self.start
        gainset.write(path, doc)
        checkpoint_path(path).unlink(missing_ok=True)
        _, zs, _, _ = gainset.read(path)
        return zs, {**state, "continuation": _stage_summary(path, doc)}


@dataclass(frozen=True)
class RobustRound:
    """Round ``r`` of the robust rounds: the ``training.worst_cases`` worst cases of the tuned
    gains (:func:`tuning.robust.worst_cases`) join the training batch."""

    r: int

    def steps(self, cfg) -> int:
        return 0

    def run(self, problem: Problem, z, state: dict, ctx: Context):
        from tuning import robust

        row = robust.round_row(problem, z, self.r, state["tunes"][-1])
        found, record = robust.worst_cases(problem, z, problem.cfg.training.worst_cases)
        row.update(record)
        extra = found if problem.extra is None else concat(problem.extra, found)
        return z, {**state, "robust_rounds": [*state.get("robust_rounds", []), row],
                   "extra": extra}  # fmt: skip


def plan(cfg, start_json=None) -> list:
    """The stages of a config's job (module docstring); ``start_json`` is the job's start as
    files write variables (None: the paper's gains), which a continuation's stage file
    records."""
    stages: list = []
    rounds = cfg.training.worst_case_rounds
    if cfg.training.continuation:
        stages.append(Ideal(start=start_json))
    if not rounds:
        return [*stages, Tune()]
    for r in range(rounds + 1):
        stages.append(Tune(label=f"round {r}: ",
                           path_of=lambda out, r=r: round_path(out, r, rounds)))  # fmt: skip
        if r < rounds:
            stages.append(RobustRound(r))
    return stages


def total_steps(cfg, stages: list) -> int:
    """The progress of a whole job: its stages' steps."""
    return sum(s.steps(cfg) for s in stages)


def tune_once(problem: Problem, z0, checkpoint: Path, *, resume=False, progress=None,
              stop_after=None) -> driver.Outcome | None:  # fmt: skip
    """The config's method on the problem from ``z0`` under the driver: checkpoints at
    ``checkpoint``, its ``wall_s`` in the summary (the compile excluded)."""
    cfg = problem.cfg
    problem.check_start(z0)
    t0 = time.perf_counter()
    outcome = driver.run(
        methods.get(cfg.optimizer.method).make(problem, z0), checkpoint=checkpoint,
        fingerprint=fingerprint(cfg, z0, problem.extra),
        checkpoint_every=cfg.optimizer.checkpoint_every, resume=resume, progress=progress,
        stop_after=stop_after,
    )  # fmt: skip
    if outcome is None:
        return None
    return outcome._replace(summary={**outcome.summary, "_wall_s": time.perf_counter() - t0})


def fingerprint(cfg, z0, extra=None) -> str:
    """The identity of a run: the config, the start and any scenarios added to the batch (a
    checkpoint of another is refused)."""
    blob = json.dumps({"config": cfg.to_dict(), "z0": gainset.variables_to_json(z0)},
                      sort_keys=True)  # fmt: skip
    h = hashlib.sha256(blob.encode())
    if extra is not None:
        from tuning.programs import batch_digest

        h.update(batch_digest(extra).encode())
    return h.hexdigest()[:16]


def record(outcome: driver.Outcome) -> dict:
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
        current = problem if state.get("extra") is None else problem.with_extra(state["extra"])
        ctx = Context(out, i, resume, progress, stop_after, done)
        result = stage.run(current, z, state, ctx)
        if result is None:
            return None
        z, state = result
        done += stage.steps(cfg)
        if keep and i < len(stages) - 1:
            _save(path, key, i + 1, z, state)
    path.unlink(missing_ok=True)
    final = problem if state.get("extra") is None else problem.with_extra(state["extra"])
    return final, z, state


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
