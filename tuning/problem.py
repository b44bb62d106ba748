"""The tuning problem of a config, built once: what every job of :mod:`tuning` simulates.

A :class:`Problem` is what a config says about the loop and what to ask of it
(docs/architecture.md):

- the closed loop: the controller designed on the plant's nominal model, the plant, the
  sampled-data controller and the actuator (:mod:`tuning.loop`), simulated by its
  :class:`Rollout` over the horizon at the step, which is the one call of
  :func:`dobjax.simulate` in :mod:`tuning`;
- the scenario distribution and the batches drawn from it, each from a seed of its own
  (:func:`keys`): the training batch of the cost, the held-out batch of the report, and the
  scenarios a robust round adds;
- the parameterisation of the gains (free variables onto valid gains) and its structural
  constraints (the correction gain's margin of Eq. (5), the pole bound);
- the objective: the per-scenario cost ``J`` of :func:`tuning.objective.scenario_cost`, a
  diverged scenario at the divergence penalty, and the aggregate over a batch (mean, CVaR or
  worst case);
- the goals (:mod:`tuning.goals`): their constraints from the same rollout as the cost, a
  chance goal's on its goal batch (:class:`GoalBatch`: the tail scenarios of the goal pool, a
  fresh batch of ``training.goal_scenarios`` that the goal rounds of :mod:`tuning.stages`
  measure), a mean goal's corrected by the pool's shift; and their certificate on fresh
  scenarios (:meth:`Problem.certify`).

Jobs take a Problem (or build one with :meth:`Problem.of`) and never rebuild the loop, the
distribution or the penalty from the config themselves. A Problem is immutable: a robust round's
larger training batch is :meth:`Problem.with_extra`, the ideal loop of a continuation
:meth:`Problem.ideal`.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import threading
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dobjax import design
from dobjax.loop import ClosedLoop
from dobjax.metrics import Metrics, from_summary
from dobjax.sampling import sample_scenarios
from dobjax.scenario import MeasurementNoise, Scenario
from dobjax.simulation import Checkpoint, SaveInputs, SaveSummary, simulate
from tuning import certificate, gainset, plants
from tuning import config as cfglib
from tuning import goals as goallib
from tuning import loop as tloop
from tuning import parameterisation as pz
from tuning.checkpointing import checkpoint_policy
from tuning.driver import InfeasibleStart
from tuning.objective import LossInfo, NoisyBatch, aggregate, sample_noise, scenario_cost
from tuning.schema import Config
from tuning.sharding import spread_batch

#: The goal pool of a job is drawn from ``fold_in(PRNGKey(seed), POOL_STREAM)``: a stream of its
#: own, apart from the training batch (``PRNGKey(seed)``) and the held-out one (seed + 1).
POOL_STREAM = 5


class GoalBatch(NamedTuple):
    """What the goal rounds (:mod:`tuning.stages`) measured of the goals on the goal pool.

    ``tail``: the pool's scenarios where a chance goal's smoothed count is taken (None: the
    training batch); ``index`` their indices in the pool; ``allow``: per goal, the violations
    a chance goal's constraint allows on it (0 for the others); ``shift``: per goal row, a
    constant added to a mean goal's training mean (the mean of the pool less the tail, minus
    the training batch's: :meth:`Problem.mean_shares`)."""

    tail: Any
    index: tuple[int, ...]
    allow: tuple[float, ...]
    shift: tuple[float, ...]


def keys(seed: int):
    """The keys of the training and held-out batches: ``PRNGKey(seed)`` and
    ``fold_in(PRNGKey(seed + 1), 1)`` (different seeds, so the two never share a scenario)."""
    return jax.random.PRNGKey(seed), jax.random.fold_in(jax.random.PRNGKey(seed + 1), 1)


class Rollout(NamedTuple):
    """A closed loop simulated over ``horizon`` at the step ``dt``: the one place :mod:`tuning`
    calls :func:`dobjax.simulate` (the paper's setups of ``dobjax reproduce`` build theirs from
    their own loop and step)."""

    loop: ClosedLoop
    horizon: float
    dt: float

    def __call__(self, gains, scenario: Scenario, noise: MeasurementNoise | None = None, *,
                 record=None, dt: float | None = None, adjoint=None):  # fmt: skip
        """What ``record`` keeps of one scenario (the trajectory by default), with the noisy
        sensor of ``noise`` if given, at the step ``dt`` (the rollout's by default)."""
        return simulate(
            tloop.with_noise(self.loop, noise), gains, scenario, horizon=self.horizon,
            dt=self.dt if dt is None else dt, record=record, adjoint=adjoint,
        )  # fmt: skip


#: What :meth:`Problem.outcome` records of a rollout: the summary and the inputs' statistics.
OUTCOME_RECORD = {"summary": SaveSummary(), "inputs": SaveInputs()}


def _batch(batch) -> tuple[Scenario, MeasurementNoise | None]:
    """``(scenarios, noise or None)`` of a batch (scenarios, or a :class:`NoisyBatch`)."""
    if isinstance(batch, NoisyBatch):
        return batch.scenarios, batch.noise
    return batch, None


def concat(a, b):
    """Two batches (scenarios, or :class:`NoisyBatch` both) one after the other."""
    return jax.tree.map(lambda x, y: jnp.concatenate([jnp.asarray(x), jnp.asarray(y)]), a, b)


def size(batch) -> int:
    """The number of scenarios of a batch."""
    return int(jax.tree.leaves(batch)[0].shape[0])


class Problem:
    """The tuning problem of a validated config (module docstring); build it with :meth:`of`.

    ``extra`` scenarios (a batch like the training batch) join the training batch: the robust
    rounds' worst cases (:meth:`with_extra`); ``goal_batch`` is what the goal rounds measured
    (:class:`GoalBatch`, :meth:`with_goal_batch`).
    """

    def __init__(self, cfg: Config, *, extra=None, goal_batch: GoalBatch | None = None):
        sim, obj = cfg.simulation, cfg.objective
        self.cfg = cfg
        self.spec = plants.get(cfg.plant)
        self.loop = tloop.closed_loop(cfg)
        self.rollout = Rollout(self.loop, float(sim.horizon), float(sim.dt))
        self.param = pz.for_controller(cfg.controller, cfg.plant)
        self.dist = cfglib.distribution(cfg)
        #: the measurement noise of the training and held-out batches (None: none)
        self.noise = cfglib.training_noise_distribution(cfg)
        #: the measurement noise of ``dobjax evaluate`` (None: none)
        self.evaluation_noise = cfglib.noise_distribution(cfg)
        #: the per-scenario cost's weights: (error_weights, control_weight, smoothness_weight)
        self.weights = (tuple(float(w) for w in obj.error_weights), float(obj.control_weight),
                        float(obj.smoothness_weight))  # fmt: skip
        self.penalty = float(obj.divergence_penalty)
        self.goals: tuple[goallib.Goal, ...] = tuple(cfg.parsed["goals"])
        self.extra = extra
        self.goal_batch = goal_batch
        self._record = OUTCOME_RECORD if self.goals else SaveSummary()
        #: ``goal_loss(z, batch) -> (cost, LossInfo, c)``, the goals' constraints ``c`` from the
        #: rollout of the cost (:mod:`tuning.goals`); None without goals
        self.goal_loss = self._goal_loss if self.goals else None

    @classmethod
    def of(cls, cfg: Config) -> Problem:
        """The problem of a validated config."""
        return cls(cfg)

    # -- derived problems

    def with_extra(self, extra) -> Problem:
        """This problem with ``extra`` scenarios after its training batch (None: none)."""
        return Problem(self.cfg, extra=extra, goal_batch=self.goal_batch)

    def with_goal_batch(self, goal_batch: GoalBatch | None) -> Problem:
        """This problem with the goal rounds' measurement ``goal_batch``."""
        return Problem(self.cfg, extra=self.extra, goal_batch=goal_batch)

    def ideal(self) -> Problem:
        """The problem of the ideal loop (:func:`tuning.config.ideal_loop`: no control period,
        limit or training noise), the first stage of a continuation."""
        return Problem(cfglib.ideal_loop(self.cfg))

    def without_goals(self) -> Problem:
        """The problem without its goals (the unconstrained tune before the goals)."""
        return Problem(dataclasses.replace(self.cfg, goals=()), extra=self.extra)

    def program_key(self) -> dict:
        """What, besides the code, decides a tuner's compiled program on this problem (the key
        of the program cache, :func:`tuning.programs.cached_jit`): the config, the training
        batch and, after a goal round measured the pool, the goal batch (its tail and its
        mean goals' shifts are constants of the program)."""
        from tuning.programs import batch_digest

        key = {"config": self.cfg.to_dict(), "batch": batch_digest(self.training)}
        gb = self.goal_batch
        if gb is not None:
            key["goal_batch"] = {"index": list(gb.index), "allow": list(gb.allow),
                                 "shift": list(gb.shift)}  # fmt: skip
        return key

    # -- the batches

    def sample(self, key, n: int | None = None):
        """``n`` scenarios drawn from ``key`` (the training batch's size by default), with
        their measurement noise (a :class:`NoisyBatch`) when the config has any."""
        n = self.cfg.training.batch if n is None else n
        scenarios = sample_scenarios(self.dist, key, n)
        if self.noise is None:
            return scenarios
        return NoisyBatch(scenarios, sample_noise(self.noise, key, n))

    @functools.cached_property
    def training(self):
        """The training batch: ``training.batch`` scenarios of the seed, then the extra ones
        (drawn as constants even when first read inside a traced function)."""
        with jax.ensure_compile_time_eval():
            train = self.sample(keys(self.cfg.seed)[0])
            return train if self.extra is None else concat(train, self.extra)

    @functools.cached_property
    def pool(self):
        """The goal pool: ``training.goal_scenarios`` fresh scenarios of :data:`POOL_STREAM`."""
        with jax.ensure_compile_time_eval():
            key = jax.random.fold_in(jax.random.PRNGKey(self.cfg.seed), POOL_STREAM)
            return self.sample(key, self.cfg.training.goal_scenarios)

    @functools.cached_property
    def heldout(self):
        """The held-out batch: ``training.heldout_batch`` scenarios of seed + 1."""
        with jax.ensure_compile_time_eval():
            return self.sample(keys(self.cfg.seed)[1], self.cfg.training.heldout_batch)

    # -- the start and the structural constraints

    def start(self):
        """The tuner's default start: the variables of the paper's gains (on the arm; the
        paper's per-axis design on another plant)."""
        return self.param.from_gains(pz.paper_gains(self.cfg.controller, self.cfg.plant))

    def variable_axes(self, z) -> np.ndarray:
        """The axis of every free variable of ``z`` (in the order of
        :func:`jax.flatten_util.ravel_pytree`): each leaf's leading dimension holds a whole number
        of entries per axis, in the axes' order (the DOB's ``log_k`` two per axis, its observer
        and ``Q`` one row each)."""
        axes, out = self.spec.plant.dof, []
        for leaf in jax.tree.leaves(z):
            a = np.asarray(leaf)
            rows = a.shape[0] if a.ndim else 1
            per = max(rows // axes, 1)
            axis = np.minimum(np.arange(rows) // per, axes - 1)
            out.append(np.repeat(axis, int(np.prod(a.shape[1:], dtype=int)) if a.ndim > 1 else 1))
        return np.concatenate(out)

    def goal_row_axes(self) -> tuple[int, ...]:
        """The axis (or input: input ``i`` drives axis ``i``) of every goal constraint."""
        return tuple(j for g in self.goals for j in range(len(g.bound)))

    def constraints(self, z):
        """The structural constraints at ``z`` (positive where kept,
        :func:`tuning.parameterisation.constraints`)."""
        c = self.cfg.constraints
        return pz.constraints(self.param, z, max_pole=c.max_pole, min_margin=c.min_margin)

    def check_start(self, z) -> None:
        """Raises :class:`InfeasibleStart` naming the violated constraint."""
        c, param = self.cfg.constraints, self.param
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

    # -- the objective

    def _rollouts(self, z, batch, record, n_cost: int | None = None):
        """The batch's cost, its :class:`~tuning.objective.LossInfo` and the rollouts' records
        (differentiable in ``z``); the cost and the information of the first ``n_cost``
        scenarios only, if given (the others are a goal batch's)."""
        sim, obj = self.cfg.simulation, self.cfg.objective
        scenarios, noise = _batch(spread_batch(batch))
        gains = self.param.to_gains(z)
        # One copy of the gains per scenario: in reverse mode each scenario then carries its
        # own gain cotangent through the scan, and the batch is summed once at the end instead
        # of at every step (value_and_grad 1.63 s -> 1.17 s at batch 1024, 1 s; README).
        n = jax.tree.leaves(scenarios)[0].shape[0]
        gains = jax.tree.map(lambda a: jnp.broadcast_to(a, (n, *jnp.shape(a))), gains)
        adjoint = Checkpoint.of(checkpoint_policy(sim.checkpoint, n, sim.horizon, sim.dt))

        def one(g, sc, nz):
            return self.rollout(g, sc, nz, record=record, adjoint=adjoint)

        if noise is None:
            out = jax.vmap(lambda g, sc: one(g, sc, None))(gains, scenarios)
        else:
            out = jax.vmap(one)(gains, scenarios, noise)
        s = out["summary"] if isinstance(out, dict) else out
        J = jax.vmap(lambda si: scenario_cost(si, *self.weights))(s)
        # A diverged scenario costs the constant penalty and gives no gradient: its cost as
        # simulated (state frozen at the divergence) can be astronomically large and would
        # swamp the direction of every other scenario.
        J = jnp.where(s.diverged, jnp.asarray(self.penalty, J.dtype), J)
        if n_cost is not None:
            J, s = J[:n_cost], jax.tree.map(lambda a: a[:n_cost], s)
        cost = aggregate(J, obj.aggregate, obj.cvar_alpha)
        ok = (~s.diverged).astype(J.dtype)[:, None]
        rms = jnp.sum(ok * jnp.sqrt(s.sq_error / s.horizon[:, None]), axis=0) / jnp.maximum(
            jnp.sum(ok), 1.0
        )
        return cost, LossInfo(J, jnp.sum(s.diverged), rms), out

    def batch_loss(self, z, batch):
        """``(cost, LossInfo)`` of the variables ``z`` on a batch: the aggregate of the
        per-scenario costs (``LossInfo.per_scenario``)."""
        cost, info, _ = self._rollouts(z, batch, SaveSummary())
        return cost, info

    def _goal_loss(self, z, batch):
        """``(cost, LossInfo, c)``: ``c`` the goals' constraints ``1 - stat / bound``
        (:func:`tuning.goals.values`) in their order, from the rollout of the batch (which gives
        the cost too) and, for the chance goals of a goal batch, of its tail
        (:meth:`goal_rows`, :meth:`tail_rows`)."""
        cost, info, c = self.goal_rows(z, batch)
        if not self.on_tail():
            return cost, info, c
        return cost, info, self.assemble(c, self.tail_rows(z))

    def on_tail(self) -> tuple[bool, ...] | tuple[()]:
        """Per goal, whether (part of) its constraints come from the goal batch's tail, once the
        goal rounds measured the pool: a chance goal's whole (its smoothed count there), a mean
        goal's tail share (:meth:`mean_shares`); ``()`` when there is no tail."""
        gb = self.goal_batch
        if gb is None or gb.tail is None:
            return ()
        return tuple(g.stat in goallib.POOL_STATS for g in self.goals)

    def mean_shares(self) -> tuple[float, float]:
        """``(w_bulk, w_tail) = ((N - K) / N, K / N)`` for a pool of ``N`` scenarios and a tail of
        ``K``: a mean goal's estimate of the pool's mean is ``w_bulk (training mean + shift) +
        w_tail (tail mean)``, the training batch standing for the pool's bulk (its shift measured
        on the pool less the tail) and the tail simulated itself, so that the few plants where
        the metric is largest move the estimate as they move the pool's mean."""
        n, k = size(self.pool), len(self.goal_batch.index)
        return (n - k) / n, k / n

    def _subset(self, pick: tuple[bool, ...], n: int):
        """The goals where ``pick``, their worst counts and their rows' shifts."""
        gb, k = self.goal_batch, self.allow(n)
        shift = None if gb is None else np.asarray(gb.shift, float)
        goals, worst, rows, i = [], [], [], 0
        for g, kk, p in zip(self.goals, k, pick, strict=True):
            if p:
                goals.append(g)
                worst.append(kk)
                rows += list(range(i, i + len(g.bound)))
            i += len(g.bound)
        return tuple(goals), tuple(worst), None if shift is None else shift[rows]

    def _mean_scale(self, goals, share: float, dtype):
        """Per row of ``goals``: ``share`` for a mean goal's, 1 for the others'."""
        return jnp.asarray(
            [share if g.stat == "mean" else 1.0 for g in goals for _ in g.bound], dtype
        )

    def goal_rows(self, z, batch):
        """``(cost, LossInfo, c)`` from one rollout of the batch: ``c`` the constraints of the
        goals taken on it (all but a goal batch's chance goals; a mean goal's bulk share where
        there is a tail), in their order."""
        tail = self.on_tail()
        pick = (tuple(g.stat != "quantile" for g in self.goals) if tail
                else (True,) * len(self.goals))  # fmt: skip
        cost, info, out = self._rollouts(z, batch, self._record)
        goals, worst, shift = self._subset(pick, size(batch))
        if not goals:
            return cost, info, jnp.zeros((0,), cost.dtype)
        m = jax.vmap(from_summary)(out["summary"], out["inputs"])
        ok = ~out["summary"].diverged
        c = goallib.values(goals, m, ok, allow=worst, shift=shift)
        if tail:
            c = c * self._mean_scale(goals, self.mean_shares()[0], c.dtype)
        return cost, info, c

    def tail_rows(self, z):
        """The constraints of the chance goals on the goal batch's tail and the mean goals'
        tail shares, in their order."""
        tail = self.goal_batch.tail
        _, _, out = self._rollouts(z, tail, self._record)
        goals, worst, _ = self._subset(self.on_tail(), size(tail))
        m = jax.vmap(from_summary)(out["summary"], out["inputs"])
        c = goallib.values(goals, m, ~out["summary"].diverged, allow=worst)
        return c * self._mean_scale(goals, self.mean_shares()[1], c.dtype)

    def assemble(self, rows, tail_rows):
        """The goal constraints in the goals' order from :meth:`goal_rows`' and
        :meth:`tail_rows`' (one per axis/input of each goal; a mean goal's two shares added)."""
        parts, i, j = [], 0, 0
        for g, t in zip(self.goals, self.on_tail(), strict=True):
            k = len(g.bound)
            if t and g.stat == "quantile":
                parts.append(tail_rows[j : j + k])
                j += k
            elif t:
                parts.append(rows[i : i + k] + tail_rows[j : j + k])
                i += k
                j += k
            else:
                parts.append(rows[i : i + k])
                i += k
        return jnp.concatenate(parts)

    def allow(self, n: int) -> tuple[float, ...]:
        """Per goal, the violations a chance goal's constraint allows: the goal batch's, or on a
        training batch of ``n`` scenarios :func:`tuning.goals.allowed` of the share its
        certificate allows (0 for the other goals)."""
        if self.goal_batch is not None:
            return self.goal_batch.allow
        return tuple(goallib.allowed(self.allowed_rate(g), n) if g.stat == "quantile" else 0.0
                     for g in self.goals)  # fmt: skip

    def allowed_rate(self, goal) -> float:
        """The share of the certificate's scenarios that may violate a chance goal and still
        certify it (:func:`tuning.certificate.allowed_violations`)."""
        c = self.cfg.certificate
        k = certificate.allowed_violations(goal.alpha, c.scenarios, c.confidence)
        return max(k, 0) / c.scenarios

    def cost(self, z):
        """The aggregated cost of ``z`` on the training batch."""
        return self.batch_loss(z, self.training)[0]

    def per_scenario(self, z, batch) -> np.ndarray:
        """``(B,)`` each scenario's cost ``J`` under ``z`` (the penalty where it diverged)."""
        _, info = _jitted_loss(self)(z, batch)
        return np.asarray(info.per_scenario, float)

    # -- forward evaluation

    def outcome(self, gains, scenario: Scenario, noise: MeasurementNoise | None = None, *,
                dt: float | None = None) -> dict[str, Any]:  # fmt: skip
        """:func:`outcome` of one scenario under this problem's rollout and cost weights."""
        return outcome(self.rollout, self.weights, gains, scenario, noise, dt=dt)

    def metrics(self, gains, batch, *, dt: float | None = None) -> dict[str, np.ndarray]:
        """:meth:`outcome` of every scenario of a batch (host arrays with a leading batch
        axis), compiled once per loop and step and shared by every gain set."""
        scenarios, noise = _batch(batch)
        return jax.tree.map(np.asarray, self._outcomes(dt)(gains, scenarios, noise))

    def _outcomes(self, dt: float | None = None):
        """The jitted batch of :meth:`metrics` at the step ``dt`` (the config's by default)."""
        return _batch_outcomes(self.cfg.controller, self.cfg.plant, self.cfg.simulation,
                               self.cfg.actuator, self.cfg.objective,
                               self.rollout.dt if dt is None else dt)  # fmt: skip

    def prepare_report(self, z_start) -> PreparedReport:
        """Starts, in a thread of its own, what the held-out report of :meth:`document` can do
        before the tuned gains exist (:class:`PreparedReport`): a job calls it before it tunes,
        so that this work fills the core the tuner's tracing and compiling leave idle."""
        return PreparedReport(self, z_start)

    def report(self, gains, batch, *, dt: float | None = None) -> dict[str, Any]:
        """Per-axis mean RMS error, RMS control, control variation and divergence count; the
        peak ``|u|`` over the batch (``max_abs_control``) and the mean share of the horizon at
        the actuator's limit (``saturated_fraction``), at the step ``dt`` (the config's by
        default): the held-out report of a gain file."""
        m = self.metrics(gains, batch, dt=dt)
        ok = ~m["diverged"]
        n_ok = int(ok.sum())

        def mean(v):
            return np.mean(v[ok], axis=0).tolist() if n_ok else None

        def peak(v):
            return np.max(v[ok], axis=0).tolist() if n_ok else None

        return {
            "n": int(ok.size),
            "diverged": int((~ok).sum()),
            "diverged_index": np.flatnonzero(~ok).tolist(),
            "rms_error": mean(m["rms_error"]),
            "max_rms_error": peak(m["rms_error"]),
            "rms_control": mean(m["rms_control"]),
            "control_variation_per_s": mean(m["control_variation_per_s"]),
            "max_abs_control": peak(m["max_abs_control"]),
            "saturated_fraction": mean(m["saturated_fraction"]),
        }

    def goal_statistics(self, z, batch) -> np.ndarray:
        """``(k,)`` every goal's statistic on a batch, from the tuner's own differentiable
        objective (:attr:`goal_loss`), axis by axis."""
        _, _, c = _jitted_goal_loss(self)(z, batch)
        return (1.0 - np.asarray(c, float)) * goallib.bounds(self.goals)

    def goal_report(self, z, batch=None) -> tuple[list[dict], str | None]:
        """The gain file's ``goals`` list (:func:`tuning.goals.report`) of the variables ``z``:
        each goal's statistic on the training batch and on ``batch`` (the held-out one by
        default); and the reason the run ends with when a goal is missed on the training batch
        (None when every goal is met)."""
        batch = self.heldout if batch is None else batch
        training = self.goal_statistics(z, self.training)
        m = self.metrics(self.param.to_gains(z), batch)
        per = Metrics(**{f: jnp.asarray(m[f]) for f in Metrics._fields})
        held = np.asarray(goallib.statistics(self.goals, per, ~m["diverged"]), float)
        entries = goallib.report(self.goals, training, held)
        for g, entry in zip(self.goals, entries, strict=True):
            entry.update(goallib.heldout_detail(g, m[g.metric], ~m["diverged"]))
        return entries, goallib.unmet(self.goals, training, self.spec.axes)

    def document(self, record: dict, z_start, z, *,
                 prepared: PreparedReport | None = None) -> dict[str, Any]:  # fmt: skip
        """The gain-set document of a finished tune on this problem: ``record`` is what the job
        kept of it (:func:`tuning.stages.record`: its summary, history and wall time), ``z`` its
        variables, ``z_start`` the start the held-out report compares them with; ``prepared``
        what :meth:`prepare_report` did of the report already (used when it is this config's
        and start's)."""
        problem, cfg = self, self.cfg
        t0 = time.perf_counter()
        if prepared is None or not prepared.serves(problem, z_start):
            prepared = problem.prepare_report(z_start)
        heldout, start = prepared.result()
        summary, history = dict(record["summary"]), record["history"]
        goal_doc = None
        if problem.goals:
            goal_doc, missed = problem.goal_report(z, heldout)
            if missed is not None:  # the run ends with the goals it could not meet
                summary = {**summary, "method_reason": record["reason"], "reason": missed}
        wall = record["wall_s"] + time.perf_counter() - t0
        gains = problem.param.to_gains(z)
        tuned = problem.report(gains, heldout)
        fine = problem.report(gains, heldout, dt=cfg.simulation.dt / 4)
        step_change = None
        if tuned["rms_error"] is not None and fine["rms_error"] is not None:
            step_change = float(
                np.max(np.abs(np.subtract(tuned["rms_error"], fine["rms_error"]))
                       / np.abs(fine["rms_error"]))
            )  # fmt: skip
        doc = {
            "controller": cfg.controller,
            **({} if problem.spec.implied else {"plant": cfg.plant}),
            **gainset.describe_gains(cfg.controller, gains, cfg.plant),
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

    def trajectory(self, gains, scenario: Scenario, noise: MeasurementNoise | None = None):
        """The whole trajectory of one scenario (:class:`~dobjax.record.Trajectory`)."""
        return _jitted_trajectory(self.rollout)(gains, scenario, noise)


class PreparedReport:
    """The part of a held-out report (:meth:`Problem.document`) that needs no tuned gains, run
    in a thread of its own: the held-out batch drawn, the report's programs at the config's
    step and at a quarter of it compiled for its shapes (side by side), and the start's report
    at the config's step. The same programs run as without it, so the numbers are the same.

    :meth:`result` waits for it; :meth:`close` (also a context manager's exit) asks it to stop
    after the piece it is in and waits for that: a job that fails or is interrupted does not
    wait for the whole of it, and no compile is left running when the process exits.
    """

    def __init__(self, problem: Problem, z_start):
        self.problem, self.z_start = problem, z_start
        self._stop = threading.Event()
        self._out: tuple | None = None
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._work, name="dobjax-report")
        self._thread.start()

    def _work(self):
        try:
            problem, dt = self.problem, self.problem.cfg.simulation.dt
            gains0 = problem.param.to_gains(self.z_start)
            heldout = problem.heldout
            args = (gains0, *_batch(heldout))
            if self._stop.is_set():
                return
            coarse, fine = (problem._outcomes(step).lower(*args) for step in (dt, dt / 4))
            if self._stop.is_set():
                return
            with concurrent.futures.ThreadPoolExecutor(1) as pool:  # XLA lets go of the GIL
                pending = pool.submit(fine.compile)
                coarse.compile()
                pending.result()
            if self._stop.is_set():
                return
            self._out = (heldout, problem.report(gains0, heldout))
        except BaseException as e:  # handed to the caller of result()
            self._error = e

    def serves(self, problem: Problem, z_start) -> bool:
        """Whether this is the report of ``problem``'s config and batch from ``z_start``."""
        same = jax.tree.map(lambda a, b: bool(np.array_equal(a, b)), self.z_start, z_start)
        return (problem.cfg.to_dict() == self.problem.cfg.to_dict()
                and all(jax.tree.leaves(same)))  # fmt: skip

    def result(self) -> tuple[Any, dict[str, Any]]:
        """``(held-out batch, the start's report)``, once the thread is done."""
        self._thread.join()
        if self._error is not None:
            raise self._error
        if self._out is None:
            raise RuntimeError("the held-out report was closed before it was done")
        return self._out

    def close(self) -> None:
        self._stop.set()
        self._thread.join()

    def __enter__(self) -> PreparedReport:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def outcome(
    rollout: Rollout, weights, gains, scenario: Scenario, noise: MeasurementNoise | None = None,
    *, dt: float | None = None,
) -> dict[str, Any]:  # fmt: skip
    """What one forward rollout says of one scenario: every per-axis metric of
    :class:`dobjax.metrics.Metrics`, the weighted RMS error, the cost ``J`` of the cost
    ``weights`` (:func:`tuning.objective.scenario_cost`; not replaced by the penalty) and the
    divergence flag and time."""
    out = rollout(gains, scenario, noise, record=OUTCOME_RECORD, dt=dt)
    s = out["summary"]
    m = from_summary(s, out["inputs"])
    w = jnp.asarray(weights[0])
    return {
        **m._asdict(),
        "weighted_rms_error": jnp.sqrt(jnp.sum(w * s.sq_error) / s.horizon),
        "cost": scenario_cost(s, *weights),
        "diverged": s.diverged,
        "diverged_at": s.diverged_at,
    }


@functools.lru_cache(maxsize=16)
def _batch_outcomes(controller, plant, simulation, actuator, objective, dt: float):
    """One compiled batch of :func:`outcome` per loop (the controller, plant, simulation and
    actuator sections), cost weights and step, shared by every gain set and every problem of
    that loop."""
    loop = tloop.loop_of(controller, plant, simulation, actuator)
    rollout = Rollout(loop, float(simulation.horizon), float(simulation.dt))
    weights = (tuple(float(w) for w in objective.error_weights), float(objective.control_weight),
               float(objective.smoothness_weight))  # fmt: skip

    def one(gains, sc, nz):
        return outcome(rollout, weights, gains, sc, nz, dt=dt)

    @jax.jit
    def run(gains, scenarios, noise):
        # over every core, as the tuning step and ``dobjax evaluate`` run their batches
        scenarios, noise = spread_batch((scenarios, noise))
        if noise is None:
            return jax.vmap(lambda sc: one(gains, sc, None))(scenarios)
        return jax.vmap(lambda sc, nz: one(gains, sc, nz))(scenarios, noise)

    return run


def _jitted_loss(problem: Problem):
    return _cached(problem, "_loss", lambda: jax.jit(problem.batch_loss))


def _jitted_goal_loss(problem: Problem):
    return _cached(problem, "_goal", lambda: jax.jit(problem.goal_loss))


def _cached(problem: Problem, name: str, build):
    fn = problem.__dict__.get(name)
    if fn is None:
        fn = problem.__dict__[name] = build()
    return fn


@functools.lru_cache(maxsize=8)
def _jitted_trajectory(rollout: Rollout):
    return jax.jit(lambda g, sc, nz: rollout(g, sc, nz))
