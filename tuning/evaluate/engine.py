"""The engine of ``dobjax evaluate``: the sharded, chunked, compiled rollouts of many scenarios.

:class:`Engine` compiles, once per chunk size, the sampler (scenario ``i`` drawn from
``fold_in(key, i)`` alone, :func:`dobjax.sampling.sample_scenarios_at`) and the rollout (one
``jax.vmap`` of :func:`dobjax.simulate` recording the summary and the inputs, the gains an
argument), both sharded
over the devices along the scenario axis (:mod:`tuning.sharding`). :func:`chunk_for` picks the
chunk size; :func:`run` runs every chunk of every gain set and keeps, per scenario, what the
statistics need (:class:`Results`), handing each chunk to the table writer if there is one.
"""

from __future__ import annotations

import math
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dobjax.sampling import (
    sample_noise_at,
    sample_scenarios_at,
)
from dobjax.scenario import MeasurementNoise
from tuning import config as cfglib
from tuning import sharding
from tuning.problem import Problem
from tuning.schema import Config

AXES = ("phi", "l")
CONTROLS = ("u1", "u2")
#: The evaluation's key is ``fold_in(PRNGKey(seed), EVAL_STREAM)``: a stream of its own, apart
#: from the training and held-out batches that ``dobjax tune`` draws from the same seed.
EVAL_STREAM = 2
#: Per-axis metrics of every scenario, as in :class:`dobjax.metrics.Metrics`.
PER_AXIS = (
    "rms_error",
    "rms_error_after_1s",
    "max_abs_error",
    "rms_control",
    "control_variation_per_s",
    "max_abs_control",
    "saturated_fraction",
)
#: The metrics of PER_AXIS that are per input (named u1, u2, ...), not per axis.
PER_INPUT = ("rms_control", "control_variation_per_s", "max_abs_control", "saturated_fraction")
#: Scenarios kept for the influence analysis (the first ones: an i.i.d. sample).
INFLUENCE_SAMPLE = 100_000
MIN_CHUNK_PER_DEVICE = 256
MIN_CHUNKS = 16


class GainSet(NamedTuple):
    label: str  # the name in tables and plots: "paper", or the file's stem
    source: str  # the gain file, or "paper"
    gains: Any


def _to_host(x) -> np.ndarray:
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)


def default_chunk(n: int, devices: int) -> int:
    """``ceil(N / 16)`` scenarios, at least 256 per device, at most N; a multiple of ``devices``."""
    per_device = math.ceil(n / devices)
    target = max(MIN_CHUNK_PER_DEVICE, math.ceil(per_device / MIN_CHUNKS))
    return devices * min(per_device, target)


class Engine:
    """The compiled sampler and rollout of one evaluation, sharded over ``devices``.

    ``prepare(chunk)`` compiles both for that chunk size; :meth:`chunk_scenarios` and
    :meth:`metrics` then run one chunk. ``traces`` counts how often the rollout was traced
    (once per chunk size: never per chunk or per gain set).
    """

    def __init__(self, problem: Problem | Config, *, devices=None):
        problem = Problem.of(problem) if isinstance(problem, Config) else problem
        cfg = problem.cfg
        self.problem = problem
        self.controller_name = cfg.controller
        # the controller, the plant, the sampled-data controller and the actuator
        self.loop = problem.loop
        self.plant_name, self.plant = cfg.plant, problem.spec.plant
        self.axes, self.components = problem.spec.axes, problem.spec.components
        self.controls = tuple(f"u{i + 1}" for i in range(problem.spec.plant.dof))
        self.dist, self.noise = problem.dist, problem.evaluation_noise
        self.horizon, self.dt = problem.rollout.horizon, problem.rollout.dt
        self.goals = problem.goals  # the config's goals (tuning.goals): violations counted
        self.error_weights = problem.weights[0]
        # the objective's per-scenario cost J (tuning.objective.scenario_cost) and its weights
        self.cost_weights = problem.weights
        self.key = jax.random.fold_in(jax.random.PRNGKey(cfg.evaluation.seed), EVAL_STREAM)
        self.devices = list(jax.devices() if devices is None else devices)
        self.mesh = sharding.mesh(self.devices)
        self.batch = sharding.split(self.mesh)
        self.replicated = sharding.replicated(self.mesh)
        self.traces = 0
        self.chunk = None
        self._sample = self._run = self._memory = None

    # -- the programs
    @staticmethod
    def _noise(noise) -> MeasurementNoise | None:
        """The scenario's measurement noise as the loop's sensor takes it (None: none)."""
        return None if noise is None else MeasurementNoise(*noise)

    def _sample_fn(self, key, indices):
        scenarios = sample_scenarios_at(self.dist, key, indices)
        noise = None if self.noise is None else sample_noise_at(self.noise, key, indices)
        return scenarios, noise

    def _run_fn(self, gains, scenarios, noise):
        self.traces += 1
        keys = (*PER_AXIS, "weighted_rms_error", "cost", "diverged", "diverged_at")

        def one(scenario, nz):
            out = self.problem.outcome(gains, scenario, self._noise(nz))
            return {k: out[k] for k in keys}

        return jax.vmap(one)(scenarios, noise)

    def _indices(self, start: int) -> jax.Array:
        host = np.arange(start, start + self.chunk, dtype=np.int64)
        return jax.make_array_from_callback((self.chunk,), self.batch, lambda i: host[i])

    def prepare(self, chunk: int, gains) -> dict[str, int] | None:
        """Compiles the sampler and the rollout for ``chunk`` scenarios (a multiple of the
        device count); returns the rollout's per-device memory analysis (bytes) if known."""
        if chunk % len(self.devices):
            raise ValueError(f"chunk {chunk} is not a multiple of {len(self.devices)} devices")
        if chunk == self.chunk and self._run is not None:
            return self._memory  # compiled already (the gains are arguments)
        self.chunk = chunk
        key = jax.device_put(self.key, self.replicated)
        self._key = key
        sample = jax.jit(self._sample_fn, out_shardings=self.batch)
        idx = self._indices(0)
        self._sample = sample.lower(key, idx).compile()
        scenarios, noise = self._sample(key, idx)
        run = jax.jit(
            self._run_fn,
            in_shardings=(self.replicated, self.batch, self.batch),
            out_shardings=self.batch,
        )
        self._run = run.lower(self.place(gains), scenarios, noise).compile()
        try:
            ma = self._run.memory_analysis()
        except (NotImplementedError, AttributeError):  # not every backend reports it
            ma = None
        self._memory = None
        if ma is not None:
            self._memory = {
                k: int(getattr(ma, f"{k}_size_in_bytes", 0))
                for k in ("temp", "argument", "output", "alias", "generated_code")
            }
        return self._memory

    def place(self, gains):
        return jax.device_put(gains, self.replicated)

    def chunk_scenarios(self, start: int):
        """The scenarios ``start .. start + chunk - 1`` and their noise, on the devices."""
        return self._sample(self._key, self._indices(start))

    def metrics(self, placed_gains, scenarios, noise) -> dict[str, np.ndarray]:
        out = self._run(placed_gains, scenarios, noise)
        return {k: _to_host(v) for k, v in out.items()}

    # -- one scenario, whole trajectory (for the worst-scenario plot)
    def scenario(self, index: int):
        idx = jnp.asarray([index])
        one = jax.tree.map(lambda a: a[0], sample_scenarios_at(self.dist, self.key, idx))
        noise = None
        if self.noise is not None:
            noise = jax.tree.map(lambda a: a[0], sample_noise_at(self.noise, self.key, idx))
        return one, noise

    def trajectory(self, gains, index: int):
        sc, nz = self.scenario(index)
        return self.problem.trajectory(gains, sc, self._noise(nz))


def chunk_for(engine: Engine, n: int, gains, *, requested: int | None, budget_mib: float):
    """Compiles ``engine`` for the chunk size of the module docstring; returns
    ``(chunk, bytes per device or None)``."""
    ndev = len(engine.devices)
    if requested is not None:
        chunk = ndev * math.ceil(min(requested, n) / ndev)
        mem = engine.prepare(chunk, gains)
        return chunk, _total(mem)
    chunk = default_chunk(n, ndev)
    budget = budget_mib * 2**20
    for _ in range(4):
        mem = engine.prepare(chunk, gains)
        total = _total(mem)
        if total is None or total <= budget or chunk == ndev:
            return chunk, total
        chunk = max(ndev, ndev * int(chunk * budget / total / ndev))
    return chunk, total


def _total(mem):
    if mem is None:
        return None
    return mem["temp"] + mem["argument"] + mem["output"] - mem["alias"]


def parameter_columns(
    scenarios, noise, axes=AXES, components=cfglib.NOISE_COMPONENTS
) -> dict[str, np.ndarray]:
    """The sampled quantities of a batch of scenarios (host arrays), one named column each;
    ``axes`` and ``components`` name the plant's axes and state components (the arm's)."""
    cols: dict[str, np.ndarray] = {}
    for f in type(scenarios.params)._fields:
        cols[f] = np.asarray(getattr(scenarios.params, f))
    d = scenarios.disturbance
    bias = np.asarray(d.bias)
    for a, ax in enumerate(axes):
        cols[f"d_bias_{ax}"] = bias[:, a]
    for name in ("amplitude", "frequency", "phase"):
        v = np.asarray(getattr(d, name))
        for a, ax in enumerate(axes):
            for j in range(v.shape[-1]):
                cols[f"d_{name}_{ax}_{j + 1}"] = v[:, a, j]
    off = np.asarray(scenarios.initial_offset)
    for k, comp in enumerate(components):
        cols[f"offset_{comp}"] = off[:, k]
    if noise is not None:
        std = np.asarray(noise[0])
        for k, comp in enumerate(components):
            cols[f"noise_std_{comp}"] = std[:, k]
    return cols


class Results(NamedTuple):
    """Per gain set: per-scenario arrays (length N) and streamed sums of the other metrics."""

    labels: list[str]
    rms_error: list[np.ndarray]  # (N, n) for the plant's n axes
    weighted: list[np.ndarray]  # (N,)
    diverged: list[np.ndarray]  # (N,) bool
    diverged_at: list[np.ndarray]  # (N,)
    sums: list[dict[str, dict[str, np.ndarray]]]  # metric -> {"sum", "sumsq", "max", "count"}
    params: dict[str, np.ndarray]  # the first INFLUENCE_SAMPLE scenarios' parameters
    chunk: int
    n_chunks: int
    memory_bytes: int | None
    wall_s: float
    cost: list[np.ndarray] | None = None  # (N,) the objective's J as simulated (no penalty)
    #: the config's goals (tuning.goals) and, per gain set, the scenarios that violate each:
    #: a per-scenario metric beyond the goal's bound on any axis/input, or diverged
    goals: tuple = ()
    goal_violations: list[list[int]] | None = None


def run(
    engine: Engine,
    sets: list[GainSet],
    n: int,
    *,
    chunk: int | None = None,
    budget_mib: float = 1024,
    table: Any = None,  # a tuning.evaluate.outputs.TableWriter, or None
    progress=None,
) -> Results:
    """Evaluates every gain set on scenarios ``0 .. n - 1``; see the module docstring.

    ``progress(done, total, text)`` is called after every chunk of every gain set.
    """
    t0 = time.perf_counter()
    placed = [engine.place(s.gains) for s in sets]
    size, mem = chunk_for(engine, n, sets[0].gains, requested=chunk, budget_mib=budget_mib)
    n_chunks = math.ceil(n / size)
    G = len(sets)
    dof = engine.plant.dof  # axes (and inputs) of the plant
    rms = [np.empty((n, dof)) for _ in sets]
    weighted = [np.empty(n) for _ in sets]
    diverged = [np.zeros(n, bool) for _ in sets]
    diverged_at = [np.empty(n) for _ in sets]
    cost = [np.empty(n) for _ in sets]
    others = [k for k in PER_AXIS if k != "rms_error"]
    sums = [
        {
            k: {
                "sum": np.zeros(dof),
                "sumsq": np.zeros(dof),
                "max": np.full(dof, -np.inf),
                "count": np.zeros(dof),
            }
            for k in others
        }
        for _ in sets
    ]
    kept: dict[str, list[np.ndarray]] = {}
    goal_list = tuple(getattr(engine, "goals", ()))
    violations = [[0] * len(goal_list) for _ in sets]
    done = 0
    for c in range(n_chunks):
        start = c * size
        valid = min(size, n - start)
        scenarios, noise = engine.chunk_scenarios(start)
        per_set = []
        for g in range(G):
            m = {k: v[:valid] for k, v in engine.metrics(placed[g], scenarios, noise).items()}
            sl = slice(start, start + valid)
            rms[g][sl] = m["rms_error"]
            weighted[g][sl] = m["weighted_rms_error"]
            diverged[g][sl] = m["diverged"]
            diverged_at[g][sl] = m["diverged_at"]
            cost[g][sl] = m["cost"]
            ok = ~m["diverged"]
            for k in others:
                v = m[k][ok]
                fin = np.isfinite(v)
                s = sums[g][k]
                s["sum"] += np.where(fin, v, 0.0).sum(axis=0)
                s["sumsq"] += np.where(fin, v * v, 0.0).sum(axis=0)
                s["count"] += fin.sum(axis=0)
                if v.size:
                    s["max"] = np.maximum(s["max"], np.where(fin, v, -np.inf).max(axis=0))
            for j, goal in enumerate(goal_list):
                beyond = ~(m[goal.metric] <= np.asarray(goal.bound)[None, :])
                violations[g][j] += int(np.sum(m["diverged"] | np.any(beyond, axis=1)))
            per_set.append(m)
            done += 1
            if progress is not None:
                progress(done, n_chunks * G, f"chunk {c + 1}/{n_chunks}, {sets[g].label}")
        need_params = start < INFLUENCE_SAMPLE or table is not None
        if need_params:
            host_sc = jax.tree.map(lambda a, v=valid: _to_host(a)[:v], scenarios)
            host_nz = (
                None if noise is None else jax.tree.map(lambda a, v=valid: _to_host(a)[:v], noise)
            )
            cols = parameter_columns(host_sc, host_nz, engine.axes, engine.components)
            if start < INFLUENCE_SAMPLE:
                take = min(valid, INFLUENCE_SAMPLE - start)
                for k, v in cols.items():
                    kept.setdefault(k, []).append(v[:take])
            if table is not None:
                table.write(start, [s.label for s in sets], cols, per_set)
    params = {k: np.concatenate(v) for k, v in kept.items()}
    return Results(
        [s.label for s in sets], rms, weighted, diverged, diverged_at, sums, params, size,
        n_chunks, mem, time.perf_counter() - t0, cost, goal_list, violations,
    )  # fmt: skip
