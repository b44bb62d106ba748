"""``dobjax tune``: the tuning job, from config to gain-set file.

:func:`tune` samples the training and held-out batches from the config's distribution, starts
from the paper's gains (or a gain-set file), checks that the start is feasible, runs the
config's method (:func:`make_method`: L-BFGS :mod:`tuning.lbfgs`, Adam :mod:`tuning.optimise`
or CMA-ES :mod:`tuning.cmaes`) under the one driver (:mod:`tuning.driver`: checkpoints, resume,
progress, history), and evaluates the starting and the tuned gains on the held-out batch, the
tuned ones also at a quarter of the step. It returns the gain-set document; the caller writes
it.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import time
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from dobjax import design
from dobjax.metrics import from_summary
from dobjax.sampling import sample_scenarios
from dobjax.simulation import SaveInputs, SaveSummary, simulate
from tuning import config as cfglib
from tuning import driver, epigraph, gainset, goals, lbfgs, optimise, plants, programs
from tuning import loop as tloop
from tuning import parameterisation as pz
from tuning.driver import CheckpointError, InfeasibleStart  # noqa: F401 - the errors of tune
from tuning.errors import UserError
from tuning.objective import NoisyBatch, make_objective, sample_noise
from tuning.schema import Config


def _keys(seed: int):
    """Training and held-out batches come from different seeds (seed and seed + 1)."""
    return jax.random.PRNGKey(seed), jax.random.fold_in(jax.random.PRNGKey(seed + 1), 1)


def check_start(param, z, cfg: Config) -> None:
    """Raises :class:`InfeasibleStart` naming the violated constraint."""
    c = cfg.constraints
    if not all(bool(jnp.all(jnp.isfinite(v))) for v in jax.tree.leaves(z)):
        raise InfeasibleStart("starting gains are not finite")
    pole = float(param.fastest_pole(z))
    if not pole < c.max_pole:
        raise InfeasibleStart(
            f"starting gains have a pole at {pole:.4g} 1/s, beyond constraints.max_pole = "
            f"{c.max_pole:g} 1/s"
        )
    margin = float(param.margin(z))
    if not margin > c.min_margin:
        raise InfeasibleStart(
            "starting gains have no usable correction gain K_o: Eq. (5) margin "
            f"{margin:.3g} <= constraints.min_margin = {c.min_margin}"
        )
    try:
        param.to_gains(z)
    except design.DesignError as e:
        raise InfeasibleStart(f"starting gains are infeasible: {e}") from None


@functools.lru_cache(maxsize=16)
def _batch_metrics(controller: str, plant: str, simulation, actuator, dt: float):
    """One compiled evaluation per loop (controller, plant, simulation and actuator sections)
    and step, shared by all gain sets."""
    loop = tloop.loop_of(controller, plant, simulation, actuator)
    record = {"summary": SaveSummary(), "inputs": SaveInputs()}

    def one(gains, sc, noise):
        out = simulate(tloop.with_noise(loop, noise), gains, sc, horizon=simulation.horizon,
                       dt=dt, record=record)  # fmt: skip
        return from_summary(out["summary"], out["inputs"])

    @jax.jit
    def run(gains, scenarios, noise):
        if noise is None:
            return jax.vmap(lambda sc: one(gains, sc, None))(scenarios)
        return jax.vmap(lambda sc, nz: one(gains, sc, nz))(scenarios, noise)

    return run


def heldout_metrics(cfg: Config, gains, scenarios, *, dt: float | None = None, noise=None):
    """Per-axis mean RMS error, RMS control, control variation and divergence count; the peak
    ``|u|`` over the batch (``max_abs_control``) and the mean share of the horizon at the
    actuator's limit (``saturated_fraction``), of the config's loop (:mod:`tuning.loop`) at
    the step ``dt`` (the config's by default). ``scenarios`` may be a
    :class:`~tuning.objective.NoisyBatch`."""
    if isinstance(scenarios, NoisyBatch):
        scenarios, noise = scenarios
    dt = cfg.simulation.dt if dt is None else dt
    run = _batch_metrics(cfg.controller, cfg.plant, cfg.simulation, cfg.actuator, dt)
    m = jax.tree.map(np.asarray, run(gains, scenarios, noise))
    ok = ~m.diverged
    n_ok = int(ok.sum())

    def mean(v):
        return np.mean(v[ok], axis=0).tolist() if n_ok else None

    return {
        "n": int(ok.size),
        "diverged": int((~ok).sum()),
        "diverged_index": np.flatnonzero(~ok).tolist(),
        "rms_error": mean(m.rms_error),
        "max_rms_error": np.max(m.rms_error[ok], axis=0).tolist() if n_ok else None,
        "rms_control": mean(m.rms_control),
        "control_variation_per_s": mean(m.control_variation_per_s),
        "max_abs_control": np.max(m.max_abs_control[ok], axis=0).tolist() if n_ok else None,
        "saturated_fraction": mean(m.saturated_fraction),
    }


def batch_digest(batch) -> str:
    """SHA-256 of a training batch's arrays: the programs close over the batch, so the program
    cache (:mod:`tuning.programs`) keys on it beside the config (the robust rounds of
    :mod:`tuning.robust` tune one config on growing batches)."""
    h = hashlib.sha256()
    for leaf in jax.tree.leaves(batch):
        a = np.asarray(leaf)
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def _fingerprint(cfg: Config, z0) -> str:
    blob = json.dumps(
        {"config": cfg.to_dict(), "z0": gainset.variables_to_json(z0)}, sort_keys=True
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def checkpoint_path(out: Path) -> Path:
    return out.with_name(out.name + ".ckpt.npz")


def tune(
    cfg: Config,
    *,
    init_z=None,
    out: Path,
    resume: bool = False,
    progress=None,
    stop_after: int | None = None,
    keep: dict | None = None,
) -> dict[str, Any]:
    """Runs the job of a validated config; see the module docstring.

    ``stop_after`` ends the run after that many steps without writing a result (as an
    interruption would, leaving the checkpoint): for testing ``--resume``. ``keep``, a dict,
    receives the final stage's training and held-out batches and variables (``train``,
    ``heldout``, ``z``; not with robust rounds): :mod:`tuning.pareto` evaluates a goal there.

    With ``training.continuation`` the job runs in two stages: first on the ideal loop
    (:func:`tuning.config.ideal_loop`: no control period, limit or noise), written to
    :func:`stage_path` ``(out)`` as a gain file of its own, then on the config from that
    result. A resumed run re-uses a finished first stage of the same config and start;
    ``stop_after`` applies to the stage that is running. The held-out ``start`` stays the
    job's start, so the report compares the result with it.
    """
    if cfg.training.worst_case_rounds:
        name, plant = cfg.controller, cfg.plant
        start = init_z
        if start is None:
            start = pz.for_controller(name, plant).from_gains(pz.paper_gains(name, plant))
        from tuning import robust

        each, done = progress_steps(cfg), []

        def once(c, *, progress, **kw):
            r = len(done)
            done.append(r)
            shifted = None if progress is None else (
                lambda d, t, text: progress(r * each + d, t, f"round {r}: {text}"))  # fmt: skip
            keep: dict = {}
            doc = _tune(c, progress=shifted, keep=keep, **kw)
            return doc, (keep.get("train"), keep.get("heldout"), keep.get("z"))

        doc = robust.tune_rounds(
            cfg, tune_once=once, init_z=init_z, start_z=start, out=out, resume=resume,
            progress=progress, stop_after=stop_after,
        )  # fmt: skip
        if doc:  # the job is done: the earlier rounds' checkpoints go
            rounds = cfg.training.worst_case_rounds
            for r in range(rounds):
                checkpoint_path(robust.round_path(out, r, rounds)).unlink(missing_ok=True)
        return doc
    if cfg.training.continuation:
        first = _first_stage(cfg, init_z, out, resume, progress, stop_after)
        if first is None:
            return {}
        name, plant = cfg.controller, cfg.plant
        start = init_z
        if start is None:
            start = pz.for_controller(name, plant).from_gains(pz.paper_gains(name, plant))
        done = progress_steps(cfg)
        later = None if progress is None else (lambda d, t, text: progress(done + d, t, text))
        doc = _tune(
            dataclasses.replace(
                cfg, training=dataclasses.replace(cfg.training, continuation=False)
            ),
            init_z=first["z"], start_z=start, out=out, resume=resume, progress=later,
            stop_after=stop_after, keep=keep,
        )  # fmt: skip
        if doc:
            doc["config"] = cfg.to_dict()
            doc["history"]["continuation"] = first["summary"]
        return doc
    return _tune(cfg, init_z=init_z, out=out, resume=resume, progress=progress,
                 stop_after=stop_after, keep=keep)  # fmt: skip


def stages(cfg) -> int:
    """The stages a job runs: two with ``training.continuation``, one per robust round and the
    first (``training.worst_case_rounds``), else one."""
    return 2 if cfg.training.continuation else 1 + cfg.training.worst_case_rounds


def progress_steps(cfg) -> int:
    """The steps one stage reports to ``progress``: iterations, Adam's steps, or CMA-ES's
    evaluations (a generation counts its batch)."""
    return cfglib.budget(cfg) * (
        cfg.training.batch if _METHODS[cfg.optimizer.method].counts_rollouts else 1
    )


def stage_path(out: Path) -> Path:
    """Where ``training.continuation`` writes its first stage's gain file."""
    out = Path(out)
    return out.with_name(f"{out.stem}.ideal{out.suffix or '.json'}")


def _first_stage(cfg, init_z, out, resume, progress, stop_after):
    """The ideal-loop stage of a continuation: its variables and a summary, or None when
    ``stop_after`` interrupted it. Re-used from its file when resuming the same job."""
    ideal = cfglib.ideal_loop(cfg)
    path = stage_path(out)
    if resume and path.exists():
        _, z, _, doc = gainset.read(path, expect_controller=cfg.controller,
                                    expect_plant=cfg.plant)  # fmt: skip
        if doc.get("config") == ideal.to_dict() and doc.get("start") == _start_json(cfg, init_z):
            return {"z": z, "summary": _stage_summary(path, doc)}
    doc = _tune(ideal, init_z=init_z, out=path, resume=resume, progress=progress,
                stop_after=stop_after)  # fmt: skip
    if not doc:
        return None
    doc["start"] = _start_json(cfg, init_z)
    gainset.write(path, doc)
    checkpoint_path(path).unlink(missing_ok=True)
    _, z, _, _ = gainset.read(path)
    return {"z": z, "summary": _stage_summary(path, doc)}


def _start_json(cfg, init_z):
    """The job's start as the files write variables (None: the paper's gains)."""
    return None if init_z is None else gainset.variables_to_json(init_z)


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


def _tune(cfg, *, init_z=None, start_z=None, out, resume=False, progress=None,
          stop_after=None, extra=None, keep=None):  # fmt: skip
    """One stage: the run from ``init_z``; the held-out ``start`` is ``start_z`` when given.
    ``extra`` scenarios (a batch like the training batch) join the training batch (the robust
    rounds of :mod:`tuning.robust`); ``keep``, a dict, receives the batches and the result."""
    name, plant = cfg.controller, cfg.plant
    dist = cfglib.distribution(cfg)
    objective = make_objective(cfg, dist)
    param = objective.param
    z0 = param.from_gains(pz.paper_gains(name, plant)) if init_z is None else init_z
    check_start(param, z0, cfg)
    z_report = z0 if start_z is None else start_z
    train_key, heldout_key = _keys(cfg.seed)
    train = objective.sample(train_key)
    if extra is not None:
        train = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), train, extra)
    n_heldout = cfg.training.heldout_batch
    heldout = sample_scenarios(dist, heldout_key, n_heldout)
    noise_dist = cfglib.training_noise_distribution(cfg)
    if noise_dist is not None:  # fresh draws: the held-out batch's own key
        heldout = NoisyBatch(heldout, sample_noise(noise_dist, heldout_key, n_heldout))
    t0 = time.perf_counter()
    outcome = driver.run(
        make_method(cfg, objective, z0, train), checkpoint=checkpoint_path(out),
        fingerprint=_fingerprint(cfg, z0), checkpoint_every=cfg.optimizer.checkpoint_every,
        resume=resume, progress=progress, stop_after=stop_after,
    )  # fmt: skip
    if outcome is None:
        return {}
    z, history, summary = outcome.z, outcome.history, outcome.summary
    if keep is not None:
        keep.update(train=train, heldout=heldout, z=z)
    goal_doc = None
    if cfg.parsed["goals"]:
        goal_doc, missed = goal_report(cfg, objective, z, train, heldout)
        if missed is not None:  # the run ends with the goals it could not meet
            summary = {**summary, "method_reason": outcome.reason, "reason": missed}
    wall = time.perf_counter() - t0
    gains = param.to_gains(z)
    gains0 = param.to_gains(z_report)
    start = heldout_metrics(cfg, gains0, heldout)
    tuned = heldout_metrics(cfg, gains, heldout)
    fine = heldout_metrics(cfg, gains, heldout, dt=cfg.simulation.dt / 4)
    step_change = None
    if tuned["rms_error"] is not None and fine["rms_error"] is not None:
        step_change = float(
            np.max(np.abs(np.subtract(tuned["rms_error"], fine["rms_error"]))
                   / np.abs(fine["rms_error"]))
        )  # fmt: skip
    doc = {
        "controller": name,
        **({} if plants.get(plant).implied else {"plant": plant}),
        **gainset.describe_gains(name, gains, plant),
        "variables": gainset.variables_to_json(z),
        "seed": cfg.seed,
        "config": cfg.to_dict(),
        "history": {**summary, "wall_s": wall, "per_step": history},
        "heldout": {
            "seed": cfg.seed + 1,
            "start": start,
            "tuned": tuned,
            "tuned_quarter_step": fine,
            "rms_error_change_at_quarter_step": step_change,
        },
    }
    if goal_doc is not None:
        doc["goals"] = goal_doc
    return doc


def goal_report(cfg: Config, objective, z, train, heldout) -> tuple[list[dict], str | None]:
    """The gain file's ``goals`` list (:func:`tuning.goals.report`) of the variables ``z``: each
    goal's statistic on the training batch, from the tuner's own objective
    (``objective.goal_loss``), and on the held-out batch; and the reason the run ends with
    when a goal is missed on the training batch (None when all are met)."""
    goal_list = cfg.parsed["goals"]
    _, _, c = jax.jit(objective.goal_loss)(z, train)
    training = (1.0 - np.asarray(c, float)) * goals.bounds(goal_list)
    ho_scenarios, noise = heldout if isinstance(heldout, NoisyBatch) else (heldout, None)
    run = _batch_metrics(cfg.controller, cfg.plant, cfg.simulation, cfg.actuator,
                         cfg.simulation.dt)  # fmt: skip
    m = run(objective.param.to_gains(z), ho_scenarios, noise)
    held = np.asarray(goals.statistics(goal_list, m, ~m.diverged), float)
    axes = plants.get(cfg.plant).axes
    return goals.report(goal_list, training, held), goals.unmet(goal_list, training, axes)


def adam_step(cfg: Config, objective, train, z0):
    """Adam's jitted step (:func:`tuning.optimise.make_step`) through the program cache, and
    its initial state."""
    optimizer = optimise.make_optimizer(cfg.optimizer)
    state = optimise.init_state(z0, optimizer, goals=objective.goal_loss is not None)
    step = optimise.make_step(objective, optimizer, train, constraints=cfg.constraints)
    step = programs.cached_jit(
        step, (state,), key={"program": "tune_step", "config": cfg.to_dict(),
                             "batch": batch_digest(train)},
        compiler_options=programs.quick_compile_options(),
    )  # fmt: skip
    return step, state


def _structural(cfg: Config, objective, unravel):
    """``x -> c``: the structural constraints (:func:`tuning.parameterisation.constraints`) of
    the config at a flat point."""
    param, c = objective.param, cfg.constraints

    def con(x):
        return pz.constraints(param, unravel(x), max_pole=c.max_pole, min_margin=c.min_margin)

    return con


def lbfgs_programs(cfg: Config, objective, train, x0, unravel, starts: int):
    """The two programs of :mod:`tuning.lbfgs` for a stack of ``starts`` points, through the
    program cache: ``constraints(X) -> (C, J)`` and ``evaluate(X) -> (cost, grad, diverged,
    rms_error)``; and a stack ``X`` of zeros of the right shape. ``dobjax bench`` times the
    compile of ``evaluate``, the tuning step of the default method."""
    con = _structural(cfg, objective, unravel)

    def loss(x):
        cost, info = objective.batch_loss(unravel(x), train)
        return cost, info

    @jax.jit
    def constraints(X):
        return jax.vmap(lambda x: (con(x), jax.jacfwd(con)(x)))(X)

    @jax.jit
    def evaluate(X):
        (cost, info), g = jax.vmap(jax.value_and_grad(loss, has_aux=True))(X)
        return cost, g, info.diverged, info.rms_error

    if objective.goal_loss is not None:

        def both(x):
            cost, info, c = objective.goal_loss(unravel(x), train)
            return jnp.concatenate([cost[None], c]), info

        @jax.jit
        def evaluate(X):  # with goals: the goals' constraints and their Jacobian
            """One forward rollout per point and a reverse pass per row of ``[cost, c]``."""

            def one(x):
                out, vjp, info = jax.vjp(both, x, has_aux=True)
                rows = jax.vmap(lambda e: vjp(e)[0])(jnp.eye(out.size, dtype=out.dtype))
                return out, rows, info

            out, rows, info = jax.vmap(one)(X)
            return out[:, 0], rows[:, 0], info.diverged, info.rms_error, out[:, 1:], rows[:, 1:]

    X = jnp.zeros((starts, x0.size), x0.dtype)
    key = {"config": cfg.to_dict(), "starts": starts, "batch": batch_digest(train)}
    constraints = programs.cached_jit(
        constraints, (X,), key={"program": "lbfgs_constraints", **key}
    )
    evaluate = programs.cached_jit(
        evaluate, (X,), key={"program": "lbfgs_evaluate", **key},
        compiler_options=programs.quick_compile_options(),
    )  # fmt: skip
    return constraints, evaluate, X


def epigraph_programs(cfg: Config, objective, train, x0, unravel):
    """The two programs of :mod:`tuning.epigraph` for one point, through the program cache:
    ``constraints(x) -> (c, A)`` and ``evaluate(x) -> (J, G, diverged, rms_error)``, each
    training scenario's cost and gradient from one vmapped ``value_and_grad`` over the batch."""
    con = _structural(cfg, objective, unravel)

    @jax.jit
    def constraints(x):
        return con(x), jax.jacfwd(con)(x)

    def one(x, scenario):  # the cost of one scenario: a batch of one
        cost, info = objective.batch_loss(unravel(x), jax.tree.map(lambda a: a[None], scenario))
        return cost, info

    @jax.jit
    def evaluate(x):
        (J, info), G = jax.vmap(
            jax.value_and_grad(one, has_aux=True), in_axes=(None, 0)
        )(x, train)  # fmt: skip
        diverged = info.diverged > 0
        ok = (~diverged).astype(J.dtype)[:, None]
        rms = jnp.sum(ok * info.rms_error, axis=0) / jnp.maximum(jnp.sum(ok), 1.0)
        return J, G, diverged, rms

    key = {"config": cfg.to_dict(), "batch": batch_digest(train)}
    constraints = programs.cached_jit(
        constraints, (x0,), key={"program": "epigraph_constraints", **key}
    )
    evaluate = programs.cached_jit(
        evaluate, (x0,), key={"program": "epigraph_evaluate", **key},
        compiler_options=programs.quick_compile_options(),
    )  # fmt: skip
    return constraints, evaluate


def _start_points(x0, cfg: Config, constraints_fn) -> np.ndarray:
    """``lbfgs.starts`` feasible starting points: ``x0``, then seeded perturbations of it by
    ``start_spread`` standard deviations in the unconstrained variables (halved until
    feasible)."""
    q = cfg.lbfgs
    n = q.starts
    X = np.tile(np.asarray(x0), (n, 1))
    rng = np.random.default_rng([cfg.seed, 0x5EED])
    for i in range(1, n):
        spread = q.start_spread
        for _ in range(30):
            trial = np.asarray(x0) + spread * rng.standard_normal(x0.size)
            X[i] = trial
            C, _ = constraints_fn(jnp.asarray(X))
            if np.all(np.asarray(C)[i] > 0):
                break
            spread *= 0.5
        else:
            X[i] = np.asarray(x0)
    return X


def _evaluations(raw) -> list:
    cost, g, diverged, rms, *goal = (np.asarray(a) for a in raw)
    if goal:  # the goals' constraints and their Jacobian
        gc, gJ = goal
        return [
            lbfgs.Evaluation(float(cost[i]), g[i], int(diverged[i]), rms[i], gc[i], gJ[i])
            for i in range(cost.shape[0])
        ]
    return [
        lbfgs.Evaluation(float(cost[i]), g[i], int(diverged[i]), rms[i])
        for i in range(cost.shape[0])
    ]


def make_method(cfg: Config, objective, z0, train) -> driver.Method:
    """The config's method (``optimizer.method``) on the objective, from ``z0``, on the
    training batch, with its settings from the config: a :class:`tuning.driver.Method`."""
    return _METHODS[cfg.optimizer.method].make(cfg, objective, z0, train)


def _lbfgs(cfg: Config, objective, z0, train) -> lbfgs.Tuner:
    x0, unravel = ravel_pytree(z0)
    if cfg.objective.aggregate == "max":
        return _epigraph(cfg, objective, x0, unravel, train)
    constraints, evaluate, X = lbfgs_programs(cfg, objective, train, x0, unravel, cfg.lbfgs.starts)

    def compile_programs():
        constraints.compile(X)
        evaluate.compile(X)

    def constraint_fn(Xs):
        return constraints(jnp.asarray(Xs))

    return lbfgs.Tuner(
        lbfgs.Settings.from_config(cfg.lbfgs), constraint_fn=constraint_fn,
        evaluate_fn=lambda Xs: _evaluations(evaluate(jnp.asarray(Xs))),
        points=lambda: _start_points(x0, cfg, constraints),
        unravel=lambda x: jax.tree.map(np.asarray, unravel(jnp.asarray(x))),
        batch=cfg.training.batch, compile=compile_programs,
    )  # fmt: skip


def _epigraph(cfg: Config, objective, x0, unravel, train) -> epigraph.Tuner:
    """L-BFGS on the worst case (``objective.aggregate: "max"``): :mod:`tuning.epigraph`."""
    if objective.goal_loss is not None:
        raise UserError(
            'goals with objective.aggregate "max" need optimizer.method adam or cmaes: '
            "lbfgs tunes the worst case as an epigraph, without goals"
        )
    constraints, evaluate = epigraph_programs(cfg, objective, train, x0, unravel)
    x0 = jnp.asarray(x0)

    def compile_programs():
        constraints.compile(x0)
        evaluate.compile(x0)

    def constraint_fn(x):
        return tuple(np.asarray(a, float) for a in constraints(jnp.asarray(x)))

    def evaluate_fn(x):
        J, G, diverged, rms = (np.asarray(a) for a in evaluate(jnp.asarray(x)))
        return epigraph.ScenarioEvaluation(J.astype(float), G.astype(float), diverged, rms)

    def points():
        return _start_points(
            x0, cfg, lambda X: (np.stack([np.asarray(constraints(x)[0]) for x in X]), None)
        )

    return epigraph.Tuner(
        lbfgs.Settings.from_config(cfg.lbfgs), constraint_fn=constraint_fn,
        evaluate_fn=evaluate_fn, points=points,
        unravel=lambda x: jax.tree.map(np.asarray, unravel(jnp.asarray(x))),
        batch=cfg.training.batch, compile=compile_programs,
    )  # fmt: skip


def _adam(cfg: Config, objective, z0, train) -> optimise.Tuner:
    step, state = adam_step(cfg, objective, train, z0)
    return optimise.Tuner(step, state, z0, steps=cfg.optimizer.steps, batch=cfg.training.batch)


def _cmaes(cfg: Config, objective, z0, train) -> driver.Method:
    from tuning import cmaes

    return cmaes.Tuner(
        objective, z0, train, budget=cfg.optimizer.steps * cfg.training.batch,
        popsize=cfg.cmaes.popsize, sigma0=cfg.cmaes.sigma0, seed=cfg.seed,
        constraints=cfg.constraints,
    )  # fmt: skip


class _MethodSpec(NamedTuple):
    make: Any  # (cfg, objective, z0, train) -> driver.Method
    counts_rollouts: bool = False  # its progress counts rollouts (a generation its batch)


_METHODS = {
    "lbfgs": _MethodSpec(_lbfgs),
    "adam": _MethodSpec(_adam),
    "cmaes": _MethodSpec(_cmaes, counts_rollouts=True),
}


def report(doc: dict[str, Any]) -> str:
    """A short markdown table: held-out metrics of the starting and the tuned gains."""
    h = doc["heldout"]

    def fmt(v):
        return "n/a" if v is None else ", ".join(f"{x:.4g}" for x in v)

    axes = ", ".join(plants.get(doc.get("plant", "arm")).axes)
    controls = ", ".join(f"u{i + 1}" for i in range(len(h["start"]["rms_control"] or [0, 0])))
    rows = [
        f"| gains | mean RMS error [{axes}] | RMS control [{controls}] | variation [1/s] "
        f"| peak control [{controls}] | saturated fraction | diverged |",
        "|---|---|---|---|---|---|---|",
    ]
    for label, key in (
        ("start", "start"),
        ("tuned", "tuned"),
        ("tuned, dt/4", "tuned_quarter_step"),
    ):
        m = h[key]
        rows.append(
            f"| {label} | {fmt(m['rms_error'])} | {fmt(m['rms_control'])} "
            f"| {fmt(m['control_variation_per_s'])} | {fmt(m.get('max_abs_control'))} "
            f"| {fmt(m.get('saturated_fraction'))} | {m['diverged']}/{m['n']} |"
        )
    if doc.get("goals"):
        rows += ["", "| goal | bound | training | held-out | met |", "|---|---|---|---|---|"]
        for g in doc["goals"]:
            label = g["metric"] + " " + g["stat"]
            rows.append(
                f"| {label} | {fmt(g['bound'])} | {fmt(g['training'])} | {fmt(g['heldout'])} "
                f"| {'yes' if g['met'] else 'no'} |"
            )
    reason = doc.get("history", {}).get("reason")
    if isinstance(reason, str) and reason.startswith("goal_unmet"):
        rows += ["", f"the tuner could not meet every goal: {reason}"]
    change = h["rms_error_change_at_quarter_step"]
    rows.append("")
    rows.append(
        "held-out RMS error change at a quarter of the step: "
        + ("n/a" if change is None else f"{100 * change:.3g}%")
    )
    return "\n".join(rows)
