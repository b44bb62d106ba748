"""``dobjax evaluate``: batched robustness evaluation of gain sets over a scenario distribution.

Every gain set (gain-set files of ``dobjax tune``, and by default the paper's gains of the same
controller) is simulated on the same ``N`` scenarios of the config's ``"distribution"`` (plant
parameters, disturbance amplitudes, frequencies, phases and bias, initial offsets) with the
optional measurement noise of ``"evaluation.measurement_noise"``. Scenario ``i`` is drawn from
``fold_in(key, i)`` alone (:func:`dobjax.sampling.sample_scenarios_at`), so it is the same
whatever ``N``, the chunk size or the number of devices.

Execution. The batch runs in chunks of a fixed size, one ``jax.vmap`` of
:func:`dobjax.simulation.rollout_summary` per chunk, so memory is bounded whatever ``N`` is. The
chunk axis is sharded over every device (the one-axis mesh of :mod:`tuning.sharding`, of
``jax.devices()``); the scenarios are drawn on the
devices, inside the sharded program. The last chunk is padded to the chunk size (a multiple of
the device count) with further scenario indices, whose results are dropped. The rollout is
compiled once (ahead of time, for the chunk's shapes) and reused for every chunk and every gain
set: the gains are arguments, not constants. By default the chunk is the smallest of:
``ceil(N / 16)`` (so the progress bar moves), at least 256 scenarios per device (so each step's
vectorised work amortises its overhead), and what the compiled program's own
``memory_analysis()`` says fits in ``memory_budget_mib`` per device (the chunk is shrunk and
recompiled if it does not). ``--chunk`` overrides it.

Host memory holds one chunk's results and, for the exact percentiles of the summary, 33 bytes
per scenario and gain set (per-axis RMS errors, weighted RMS error, divergence flag and time);
the per-scenario table is streamed to disk chunk by chunk (and renamed into place at the end),
and the influence analysis uses the first 100,000 scenarios (an i.i.d. sample of the rest).

Multi-host (untested here: this project has one machine): call
``jax.distributed.initialize()`` in every process before :func:`run` (for instance in a small
launcher script that then calls ``tuning.cli.main([...])``). ``jax.devices()`` then lists the
devices of every host, the mesh spans them, each process draws and simulates the scenarios of
its own devices' shards, and the results are gathered with
``jax.experimental.multihost_utils.process_allgather``; only process 0 writes files. With one
process all of this reduces to the single-machine path that the tests run (one device, and two
forced CPU devices with ``XLA_FLAGS=--xla_force_host_platform_device_count=2``, which give the
same summary).

Diverged scenarios (``dobjax.simulation``: non-finite state, or arm length out of range) are
counted and listed; they have no metrics (empty cells in the table) and are left out of every
statistic, which are therefore never NaN (``null`` when every scenario diverged).
"""

from __future__ import annotations

import csv
import math
import os
import tempfile
import time
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dobjax.metrics import compute_metrics, from_summary
from dobjax.plant import ArmParams
from dobjax.sampling import (
    NoiseDistribution,
    ScenarioDistribution,
    sample_noise_at,
    sample_scenarios_at,
)
from dobjax.simulation import rollout, rollout_summary
from tuning import config as cfglib
from tuning import gainset, io, registry, sharding

FORMAT = "dobjax-evaluation/1"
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
)
#: Scenarios kept for the influence analysis (the first ones: an i.i.d. sample).
INFLUENCE_SAMPLE = 100_000
MIN_CHUNK_PER_DEVICE = 256
MIN_CHUNKS = 16


class GainSet(NamedTuple):
    label: str  # the name in tables and plots: "paper", or the file's stem
    source: str  # the gain file, or "paper"
    gains: Any


def infer_controller(paths: list[str]) -> str:
    """The controller of the first gain file (raises a one-line GainSetError)."""
    return gainset.read(paths[0])[0]


def load_gain_sets(paths: list[str], controller: str, *, include_paper: bool) -> list[GainSet]:
    """Reads every gain file (each must be for ``controller``), the paper's gains first."""
    sets = []
    if include_paper:
        sets.append(GainSet("paper", "paper", registry.paper_gains(controller)))
    for p in paths:
        _, _, gains, _ = gainset.read(p, expect_controller=controller)
        label = Path(p).stem
        taken = {s.label for s in sets}
        k = 2
        while label in taken:
            label = f"{Path(p).stem} ({k})"
            k += 1
        sets.append(GainSet(label, str(p), gains))
    return [s._replace(gains=_strong(s.gains)) for s in sets]


def _strong(tree):
    """Float64 (or the default float) arrays, never weakly typed: one compiled program fits all."""
    return jax.tree.map(lambda v: jnp.asarray(np.asarray(v, dtype=float)), tree)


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

    def __init__(
        self,
        controller: str,
        dist: ScenarioDistribution,
        noise: NoiseDistribution | None,
        *,
        horizon: float,
        dt: float,
        error_weights,
        seed: int,
        devices=None,
    ):
        self.controller_name = controller
        self.controller = registry.controller(controller)
        self.dist, self.noise = dist, noise
        self.horizon, self.dt = horizon, dt
        self.error_weights = tuple(float(w) for w in error_weights)
        self.key = jax.random.fold_in(jax.random.PRNGKey(seed), EVAL_STREAM)
        self.devices = list(jax.devices() if devices is None else devices)
        self.mesh = sharding.mesh(self.devices)
        self.batch = sharding.split(self.mesh)
        self.replicated = sharding.replicated(self.mesh)
        self.traces = 0
        self.chunk = None
        self._sample = self._run = self._memory = None
        self._rollout = None

    # -- the programs
    def _noise_kw(self, noise):
        if noise is None:
            return {}
        from dobjax.scenario import MeasurementNoise

        return {"noise": MeasurementNoise(*noise)}

    def _sample_fn(self, key, indices):
        scenarios = sample_scenarios_at(self.dist, key, indices)
        noise = None if self.noise is None else sample_noise_at(self.noise, key, indices)
        return scenarios, noise

    def _run_fn(self, gains, scenarios, noise):
        self.traces += 1
        w = jnp.asarray(self.error_weights)

        def one(scenario, nz):
            s = rollout_summary(
                self.controller, gains, scenario, horizon=self.horizon, dt=self.dt,
                **self._noise_kw(nz),
            )  # fmt: skip
            m = from_summary(s)
            out = {k: getattr(m, k) for k in PER_AXIS}
            out["weighted_rms_error"] = jnp.sqrt(jnp.sum(w * s.sq_error) / s.horizon)
            out["diverged"] = s.diverged
            out["diverged_at"] = s.diverged_at
            return out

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
        if self._rollout is None:

            def f(g, sc, nz):
                return rollout(
                    self.controller, g, sc, horizon=self.horizon, dt=self.dt,
                    **self._noise_kw(nz),
                )  # fmt: skip

            self._rollout = jax.jit(f)
        sc, nz = self.scenario(index)
        return self._rollout(gains, sc, nz)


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


# ----------------------------------------------------------------------------- table columns


def parameter_columns(scenarios, noise) -> dict[str, np.ndarray]:
    """The sampled quantities of a batch of scenarios (host arrays), one named column each."""
    cols: dict[str, np.ndarray] = {}
    for f in ArmParams._fields:
        cols[f] = np.asarray(getattr(scenarios.params, f))
    d = scenarios.disturbance
    bias = np.asarray(d.bias)
    for a, ax in enumerate(AXES):
        cols[f"d_bias_{ax}"] = bias[:, a]
    for name in ("amplitude", "frequency", "phase"):
        v = np.asarray(getattr(d, name))
        for a, ax in enumerate(AXES):
            for j in range(v.shape[-1]):
                cols[f"d_{name}_{ax}_{j + 1}"] = v[:, a, j]
    off = np.asarray(scenarios.initial_offset)
    for k, comp in enumerate(cfglib.NOISE_COMPONENTS):
        cols[f"offset_{comp}"] = off[:, k]
    if noise is not None:
        std = np.asarray(noise[0])
        for k, comp in enumerate(cfglib.NOISE_COMPONENTS):
            cols[f"noise_std_{comp}"] = std[:, k]
    return cols


def metric_columns() -> list[str]:
    cols = []
    for k in PER_AXIS:
        names = CONTROLS if k in ("rms_control", "control_variation_per_s") else AXES
        cols += [f"{k}_{a}" for a in names]
    return [*cols, "weighted_rms_error", "diverged", "diverged_at"]


def _fmt(v: float) -> str:
    return "" if not math.isfinite(v) else format(v, ".10g")


class TableWriter:
    """The per-scenario CSV, streamed to a temporary file and renamed into place by
    :meth:`commit` (so the folder never holds a partial table)."""

    def __init__(self, path: Path):
        self.path = Path(path)
        fd, self.tmp = tempfile.mkstemp(
            dir=self.path.parent, prefix=f".{self.path.name}.", suffix=".tmp"
        )
        self.file = os.fdopen(fd, "w", newline="")
        self.writer = csv.writer(self.file)
        self.header = None

    def write(self, start: int, labels: list[str], params: dict, metrics: list[dict]) -> None:
        names = list(params)
        if self.header is None:
            self.header = ["gain_set", "scenario", *names, *metric_columns()]
            self.writer.writerow(self.header)
        n = len(next(iter(params.values())))
        pcols = [[_fmt(float(x)) for x in params[k]] for k in names]
        for m in metrics:
            div = m["diverged"]
            mcols = []
            for k in PER_AXIS:
                for a in range(2):
                    mcols.append([_fmt(float(x)) for x in m[k][:, a]])
            mcols.append([_fmt(float(x)) for x in m["weighted_rms_error"]])
            m["_cols"] = (mcols, div, m["diverged_at"])
        rows = []
        for i in range(n):
            p = [c[i] for c in pcols]
            for label, m in zip(labels, metrics, strict=True):
                mcols, div, at = m["_cols"]
                vals = [""] * len(mcols) if div[i] else [c[i] for c in mcols]
                rows.append(
                    [label, start + i, *p, *vals, int(div[i]), _fmt(float(at[i])) if div[i] else ""]
                )
        for m in metrics:
            del m["_cols"]
        self.writer.writerows(rows)

    def commit(self) -> Path:
        self.file.close()
        os.chmod(self.tmp, io.file_mode())
        os.replace(self.tmp, self.path)
        return self.path

    def abort(self) -> None:
        self.file.close()
        Path(self.tmp).unlink(missing_ok=True)


# ----------------------------------------------------------------------------- the run


class Results(NamedTuple):
    """Per gain set: per-scenario arrays (length N) and streamed sums of the other metrics."""

    labels: list[str]
    rms_error: list[np.ndarray]  # (N, 2)
    weighted: list[np.ndarray]  # (N,)
    diverged: list[np.ndarray]  # (N,) bool
    diverged_at: list[np.ndarray]  # (N,)
    sums: list[dict[str, dict[str, np.ndarray]]]  # metric -> {"sum", "max", "count"}
    params: dict[str, np.ndarray]  # the first INFLUENCE_SAMPLE scenarios' parameters
    chunk: int
    n_chunks: int
    memory_bytes: int | None
    wall_s: float


def run(
    engine: Engine,
    sets: list[GainSet],
    n: int,
    *,
    chunk: int | None = None,
    budget_mib: float = 1024,
    table: TableWriter | None = None,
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
    rms = [np.empty((n, 2)) for _ in sets]
    weighted = [np.empty(n) for _ in sets]
    diverged = [np.zeros(n, bool) for _ in sets]
    diverged_at = [np.empty(n) for _ in sets]
    others = [k for k in PER_AXIS if k != "rms_error"]
    sums = [
        {k: {"sum": np.zeros(2), "max": np.full(2, -np.inf), "count": np.zeros(2)} for k in others}
        for _ in sets
    ]
    kept: dict[str, list[np.ndarray]] = {}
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
            ok = ~m["diverged"]
            for k in others:
                v = m[k][ok]
                fin = np.isfinite(v)
                s = sums[g][k]
                s["sum"] += np.where(fin, v, 0.0).sum(axis=0)
                s["count"] += fin.sum(axis=0)
                if v.size:
                    s["max"] = np.maximum(s["max"], np.where(fin, v, -np.inf).max(axis=0))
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
            cols = parameter_columns(host_sc, host_nz)
            if start < INFLUENCE_SAMPLE:
                take = min(valid, INFLUENCE_SAMPLE - start)
                for k, v in cols.items():
                    kept.setdefault(k, []).append(v[:take])
            if table is not None:
                table.write(start, [s.label for s in sets], cols, per_set)
    params = {k: np.concatenate(v) for k, v in kept.items()}
    return Results(
        [s.label for s in sets], rms, weighted, diverged, diverged_at, sums, params, size,
        n_chunks, mem, time.perf_counter() - t0,
    )  # fmt: skip


# ----------------------------------------------------------------------------- summaries


def _stats(v: np.ndarray):
    """mean, p50, p90, p99 and max along axis 0 (lists per axis, or scalars); None if empty."""
    if v.shape[0] == 0:
        return None

    def plain(x):
        return np.asarray(x).tolist()

    return {
        "mean": plain(np.mean(v, axis=0)),
        "p50": plain(np.percentile(v, 50, axis=0)),
        "p90": plain(np.percentile(v, 90, axis=0)),
        "p99": plain(np.percentile(v, 99, axis=0)),
        "max": plain(np.max(v, axis=0)),
    }


def _ranks(x: np.ndarray) -> np.ndarray:
    """Ranks 0..n-1 with ties given their mean rank."""
    order = np.argsort(x, kind="stable")
    r = np.empty(len(x))
    r[order] = np.arange(len(x), dtype=float)
    xs = x[order]
    # average the ranks of tied values
    _, first, counts = np.unique(xs, return_index=True, return_counts=True)
    if np.any(counts > 1):
        for f, c in zip(first[counts > 1], counts[counts > 1], strict=True):
            r[order[f : f + c]] = f + (c - 1) / 2.0
    return r


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman's rank correlation (Pearson's of the ranks); 0 if either is constant."""
    if len(x) < 3:
        return 0.0
    rx, ry = _ranks(x), _ranks(y)
    rx -= rx.mean()
    ry -= ry.mean()
    den = math.sqrt(float(np.sum(rx * rx) * np.sum(ry * ry)))
    return 0.0 if den == 0.0 else float(np.sum(rx * ry) / den)


def influence(params: dict[str, np.ndarray], weighted: np.ndarray, ok: np.ndarray) -> dict:
    """Spearman's rank correlation of each varying parameter with the weighted RMS error over the
    non-diverged scenarios of the influence sample; the parameter of largest ``|rho|`` wins."""
    m = min(len(weighted), *(len(v) for v in params.values()))
    keep = ok[:m] & np.isfinite(weighted[:m])
    y = weighted[:m][keep]
    rho = {}
    for k, v in params.items():
        x = v[:m][keep]
        if x.size >= 3 and np.ptp(x) > 0:
            rho[k] = spearman(x, y)
    if not rho:
        return {"parameter": None, "spearman": None, "all": {}, "scenarios": int(keep.sum())}
    best = max(rho, key=lambda k: abs(rho[k]))
    return {"parameter": best, "spearman": rho[best], "all": rho, "scenarios": int(keep.sum())}


def worst_index(weighted: np.ndarray, diverged: np.ndarray, diverged_at: np.ndarray) -> dict:
    """The earliest divergence if any scenario diverged, else the largest weighted RMS error."""
    if diverged.any():
        idx = np.flatnonzero(diverged)
        i = int(idx[np.argmin(diverged_at[idx])])
        return {"index": i, "diverged": True, "diverged_at": float(diverged_at[i])}
    i = int(np.argmax(weighted))
    return {"index": i, "diverged": False, "weighted_rms_error": float(weighted[i])}


def summarise(res: Results, sets: list[GainSet]) -> dict[str, Any]:
    """Per gain set: ``n``, ``diverged`` (count), ``diverged_index``, statistics of the RMS error
    (per axis) and of the weighted RMS error, means and maxima of the other metrics, the worst
    scenario and the most influential parameter."""
    out = {}
    for g, s in enumerate(sets):
        div = res.diverged[g]
        ok = ~div & np.all(np.isfinite(res.rms_error[g]), axis=1)
        others = {}
        for k, acc in res.sums[g].items():
            cnt = acc["count"]
            others[k] = {
                "mean": [float(a / c) if c else None for a, c in zip(acc["sum"], cnt, strict=True)],
                "max": [float(a) if c else None for a, c in zip(acc["max"], cnt, strict=True)],
            }
        out[s.label] = {
            "source": s.source,
            "n": int(div.size),
            "diverged": int(div.sum()),
            "diverged_index": np.flatnonzero(div).tolist(),
            "rms_error": _stats(res.rms_error[g][ok]),
            "weighted_rms_error": _stats(res.weighted[g][ok]),
            **others,
            "worst": worst_index(res.weighted[g], div, res.diverged_at[g]),
            "influence": influence(res.params, res.weighted[g], ok),
        }
    return out


def _cell(v, digits=4):
    if v is None:
        return "n/a"
    if isinstance(v, list):
        return ", ".join("n/a" if x is None else f"{x:.{digits}g}" for x in v)
    return f"{v:.{digits}g}"


def comparison_table(summary: dict[str, Any]) -> str:
    """Markdown: every gain set side by side (RMS error statistics per axis [phi rad, l m])."""
    rows = [
        "| gain set | diverged | RMS error mean [phi, l] | p50 | p90 | p99 | max "
        "| mean RMS control [u1, u2] | mean control variation [1/s] "
        "| most influential parameter (Spearman) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for label, s in summary["gain_sets"].items():
        r = s["rms_error"] or {}
        inf = s["influence"]
        who = "n/a" if inf["parameter"] is None else f"{inf['parameter']} ({inf['spearman']:+.2f})"
        rows.append(
            f"| {label} | {s['diverged']}/{s['n']} | {_cell(r.get('mean'))} | {_cell(r.get('p50'))}"
            f" | {_cell(r.get('p90'))} | {_cell(r.get('p99'))} | {_cell(r.get('max'))}"
            f" | {_cell(s['rms_control']['mean'])} | {_cell(s['control_variation_per_s']['mean'])}"
            f" | {who} |"
        )
    return "\n".join(rows)


def make_engine(cfg: dict, *, devices=None) -> Engine:
    """The :class:`Engine` of a validated config."""
    sim = cfg["simulation"]
    return Engine(
        cfg["controller"], cfglib.distribution(cfg), cfglib.noise_distribution(cfg),
        horizon=sim["horizon"], dt=sim["dt"], error_weights=cfg["objective"]["error_weights"],
        seed=cfg["evaluation"]["seed"], devices=devices,
    )  # fmt: skip


def evaluate(
    cfg: dict,
    sets: list[GainSet],
    out: Path | None,
    *,
    devices=None,
    progress=None,
    plots: bool = True,
    engine: Engine | None = None,
) -> dict[str, Any]:
    """The whole job for a validated config: runs, and writes into ``out`` (if given)
    ``scenarios.csv``, ``summary.json`` and the figures. Returns the summary document.

    ``engine`` (default: :func:`make_engine` of the config) may be passed to reuse its compiled
    programs.
    """
    e = cfg["evaluation"]
    engine = make_engine(cfg, devices=devices) if engine is None else engine
    writes = out is not None and jax.process_index() == 0
    table = TableWriter(Path(out) / "scenarios.csv") if writes else None
    try:
        res = run(
            engine, sets, e["scenarios"], chunk=e["chunk"], budget_mib=e["memory_budget_mib"],
            table=table, progress=progress,
        )  # fmt: skip
        doc = _document(cfg, engine, sets, res)
        if not writes:
            return doc
        import json

        out = Path(out)
        written = _figures(out, engine, sets, res, doc) if plots else []
        summary = json.dumps(doc, indent=2, allow_nan=False) + "\n"
        written.append(io.write_text_atomic(out / "summary.json", summary))
        written.insert(0, table.commit())  # the table last: no partial output if interrupted
    except BaseException:
        if table is not None:
            table.abort()
        raise
    doc["written"] = [str(p) for p in written]
    return doc


def _document(cfg: dict, engine: Engine, sets, res: Results) -> dict[str, Any]:
    e, sim = cfg["evaluation"], cfg["simulation"]
    return {
        "format": FORMAT,
        "controller": cfg["controller"],
        "scenarios": e["scenarios"],
        "seed": e["seed"],
        "horizon": sim["horizon"],
        "dt": sim["dt"],
        "measurement_noise": engine.noise is not None,
        "axes": {"error": ["phi [rad]", "l [m]"], "control": list(CONTROLS)},
        "execution": {
            "devices": [str(d) for d in engine.devices],
            "processes": jax.process_count(),
            "chunk": res.chunk,
            "chunks": res.n_chunks,
            "compiled_bytes_per_device": res.memory_bytes,
            "wall_s": res.wall_s,
        },
        "influence_sample": min(e["scenarios"], INFLUENCE_SAMPLE),
        "gain_sets": summarise(res, sets),
        "config": cfg,
        "versions": gainset.versions(),
    }


def _figures(out: Path, engine: Engine, sets, res: Results, doc) -> list[Path]:
    from tuning import plots

    gs = doc["gain_sets"]
    dist = []
    for g, s in enumerate(sets):
        ok = ~res.diverged[g]
        dist.append((s.label, res.rms_error[g][ok], int((~ok).sum())))
    infl = []
    for g, s in enumerate(sets):
        inf = gs[s.label]["influence"]
        if inf["parameter"] is None:
            continue
        m = len(res.params[inf["parameter"]])
        ok = ~res.diverged[g][:m]
        infl.append(
            (s.label, inf["parameter"], res.params[inf["parameter"]][ok], res.weighted[g][:m][ok],
             inf["spearman"])
        )  # fmt: skip
    worst = []
    for s in sets:
        w = gs[s.label]["worst"]
        traj = jax.tree.map(np.asarray, engine.trajectory(s.gains, w["index"]))
        w["check_weighted_rms_error"] = (
            None if w["diverged"] else _weighted(compute_metrics(traj), engine.error_weights)
        )
        worst.append((s.label, w["index"], traj))
    paths = [plots.rms_distribution_figure(out / "fig_rms_error.png", dist)]
    if infl:
        paths.append(plots.influence_figure(out / "fig_influence.png", infl))
    paths.append(plots.worst_figure(out / "fig_worst.png", worst))
    return paths


def _weighted(m, weights) -> float:
    # the Metrics of a trajectory; the weighted RMS is sqrt(sum w rms^2)
    return float(np.sqrt(np.sum(np.asarray(weights) * np.asarray(m.rms_error) ** 2)))
