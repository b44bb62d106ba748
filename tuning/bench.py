"""``dobjax bench``: rollout throughput, gradient cost, memory and compile time, side by side.

Everything runs the DOB closed loop of the paper's scenario (``dobjax.paper.setups()["dob"]``,
dt = 1e-3) on batches whose plant parameters are spread +-10% per scenario
(:func:`make_batch`). :func:`run_bench` measures, on this machine:

1. forward throughput (scenario-steps per second) of dobjax and of the independent baselines
   of :mod:`tuning.baselines` (numpy RK4 over the batch, ``solve_ivp`` DOP853 per scenario,
   diffrax RK4 vmapped, the last only if diffrax imports), each baseline's state trajectory
   first checked against ``dobjax.simulation.rollout`` (:data:`AGREEMENT_TOL`; a baseline that
   fails is refused). dobjax runs twice (:data:`OUTPUTS`): ``"final_state"``
   (``jit(vmap(rollout_final))``, the same work as the baselines: integrate the closed loop to
   the horizon) and ``"summary"`` (``jit(vmap(rollout_summary))``, the path of evaluation: also
   the control's time derivative and every metric at every step);
2. ``value_and_grad`` of the tuner's tracking cost (``tuning.objective``, gains through
   ``make_dob_gains``, checkpointed as ``dobjax tune`` runs it: ``"auto"``) as a ratio to the
   cost alone (the forward pass of the same function: ``ratio``) and to the summary;
3. the peak memory of that gradient, checkpointed and not, each case in a fresh process
   (the kernel's peak resident size during the call above the size before it, with XLA's
   own estimate of temp + argument + output bytes; a case whose estimate exceeds the limit
   is not run);
4. cold and warm compile time of the forward rollout and of the tuning step
   (``tuning.optimise.make_step``), each in a fresh process with the command line's persistent
   compilation cache: empty folder, then the folder the cold run filled;
5. float32 throughput and its deviation from float64.

Timings are the best of a few warm runs. Nothing here is used by tests as a timing.
Each fresh-process case is also a command of its own, ``python -m tuning.bench KIND PARAMS``
(JSON parameters; it prints one ``BENCH_RESULT`` line): ``memory``, ``compile_rollout``,
``compile_tune_step``, and ``grad_split``, which is not part of the run: it times the gradient's
forward pass (``jax.vjp``) and backward pass (the pullback) apart, beside the cost, e.g.
``python -m tuning.bench grad_split '{"batch":1024,"horizon":1.0,"dt":0.001}'``.
"""

from __future__ import annotations

import functools
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

AGREEMENT_TOL = 1e-8  # largest scaled state difference a baseline may have against dobjax
MEMORY_LIMIT_BYTES = 12 * 2**30  # a memory case whose XLA estimate is above this is not run
DT = 1e-3
SPREAD = 0.1  # plant parameters uniform in [1 - SPREAD, 1 + SPREAD] times the paper's

#: Sizes of the full run and of ``--quick`` (same keys, small sizes).
SIZES: dict[bool, dict[str, Any]] = {
    False: dict(
        batches=(1, 64, 1024, 8192),
        horizon=1.0,  # forward and gradient timings [s]
        check_batch=4,  # scenarios of the agreement checks
        check_horizon=1.0,
        numpy_horizon={8192: 0.25},  # shorter numpy runs at these batches
        ivp_scenarios=4,  # = check_batch: one reference rollout serves both checks
        ivp_horizon=1.0,
        float32_batch=1024,
        memory_batch=1024,
        memory_horizons=(5.0, 20.0),
        memory_parallel=False,
        compile_rollout=dict(batch=64, horizon=5.0),  # the held-out evaluation of dobjax tune
        compile_tune=dict(batch=16, horizon=5.0),  # the default training batch and horizon
        min_time_s=1.0,  # repeat a timing until this much time is spent (at least twice)
        max_repeats=5,
    ),
    True: dict(
        batches=(4,),
        horizon=0.05,
        check_batch=2,
        check_horizon=0.05,
        numpy_horizon={},
        ivp_scenarios=2,
        ivp_horizon=0.05,
        float32_batch=4,
        memory_batch=4,
        memory_horizons=(0.05,),  # one horizon, checkpointed and not: the keys, not the trend
        memory_parallel=True,
        compile_rollout=dict(batch=2, horizon=0.05),
        compile_tune=dict(batch=2, horizon=0.05),
        min_time_s=0.0,
        max_repeats=2,
    ),
}


class BaselineMismatchError(RuntimeError):
    """A baseline's trajectory does not agree with dobjax's: its timing is not reported."""


class WorkerError(RuntimeError):
    """A measurement process failed; the message ends with its last line of stderr."""


# ----------------------------------------------------------------------------- inputs


def make_batch(batch: int, *, seed: int = 0, spread: float = SPREAD, dtype=None):
    """``batch`` copies of the paper's scenario, each plant parameter but g scaled by an
    independent factor uniform in ``[1 - spread, 1 + spread]``; leading batch axis."""
    import jax.numpy as jnp

    from dobjax import paper
    from dobjax.plant import ArmParams

    rng = np.random.default_rng(seed)
    base = paper.scenario()
    factors = rng.uniform(1.0 - spread, 1.0 + spread, (len(ArmParams._fields) - 1, batch))
    true = paper.TRUE_PARAMS
    params = ArmParams(
        *(jnp.asarray(float(v) * f) for v, f in zip(true[:-1], factors, strict=True)),
        g=jnp.full(batch, float(true.g)),
    )
    sc = base._replace(params=params)
    leaves = {
        "reference": base.reference,
        "disturbance": base.disturbance,
        "initial_offset": base.initial_offset,
    }
    for name, tree in leaves.items():
        sc = sc._replace(
            **{name: _tree_map(lambda a: jnp.broadcast_to(a, (batch, *jnp.shape(a))), tree)}
        )
    sc = cast(sc, dtype) if dtype is not None else sc
    return shard(sc)


def shard(tree, axis: int = 0):
    """Spreads the batch axis (``axis`` of every leaf) over every local device when it divides.

    The command line exposes one CPU device per core (``tuning.runtime``), so a jitted batch then
    runs on every core, as ``dobjax evaluate`` does; the diffrax baseline gets the same. With
    one device this is the identity.
    """
    import jax

    from tuning.sharding import batch_sharding

    batch = jax.tree.leaves(tree)[0].shape[axis]

    def put(a):
        sharding = batch_sharding(batch, a.ndim, axis)
        return a if sharding is None else jax.device_put(a, sharding)

    return jax.tree.map(put, tree)


def cast(tree, dtype):
    """Every leaf of ``tree`` as a jax array of ``dtype``."""
    import jax.numpy as jnp

    return _tree_map(lambda a: jnp.asarray(a, dtype), tree)


def _tree_map(fn, tree):
    import jax

    return jax.tree.map(fn, tree)


def dob_setup():
    """The DOB of the paper: ``(controller, gains, dt)``."""
    from dobjax import paper

    s = paper.setups()["dob"]
    return s.controller, s.gains, s.dt


#: What dobjax's forward rows compute: the end state (the baselines' work), or the summary.
OUTPUTS = ("final_state", "summary")


def forward_fn(horizon: float, dt: float = DT, output: str = "summary"):
    """``jit(f)(gains, scenarios)``: dobjax's batched forward rollout, returning the
    ``Summary`` (``output="summary"``) or the ``FinalState`` (``"final_state"``)."""
    import jax

    from dobjax.simulation import rollout_final, rollout_summary

    controller, _, _ = dob_setup()
    entry = {"summary": rollout_summary, "final_state": rollout_final}[output]

    def run(gains, scenarios):
        return jax.vmap(lambda s: entry(controller, gains, s, horizon=horizon, dt=dt))(scenarios)

    return jax.jit(run)


def grad_problem(horizon: float, *, checkpoint=True, dt: float = DT, value: bool = False):
    """The tuner's cost and its variables: ``(jit(value_and_grad(loss)), z0)``, or with
    ``value`` also ``jit(loss)``: ``(vg, z0, loss)``.

    ``loss(z, scenarios)`` is ``tuning.objective``'s batch tracking cost, the gains coming from
    ``z`` through the DOB parameterisation (``make_dob_gains``: Lyapunov and K_o solves).
    """
    import jax

    from tuning import config, objective
    from tuning import parameterisation as pz

    cfg = config.load(
        None, {"simulation": {"horizon": horizon, "dt": dt, "checkpoint": checkpoint}}
    )
    obj = objective.make_objective(cfg, config.distribution(cfg))
    z0 = obj.param.from_gains(pz.paper_gains("dob"))
    vg = jax.jit(jax.value_and_grad(lambda z, s: obj.batch_loss(z, s)[0]))
    if value:
        return vg, z0, jax.jit(lambda z, s: obj.batch_loss(z, s)[0])
    return vg, z0


# ----------------------------------------------------------------------------- timing


def _block(out):
    import jax

    return jax.block_until_ready(out)


def best_time(fn: Callable[[], Any], *, min_time_s: float, max_repeats: int) -> float:
    """Best wall time of ``fn()`` over warm calls (the first call, which compiles, not
    counted): at least two, more while less than ``min_time_s`` was spent, at most
    ``max_repeats``."""
    _block(fn())
    times: list[float] = []
    while len(times) < min(2, max_repeats) or (
        sum(times) < min_time_s and len(times) < max_repeats
    ):
        t0 = time.perf_counter()
        _block(fn())
        times.append(time.perf_counter() - t0)
    return min(times)


# ----------------------------------------------------------------------------- machine


def machine_info() -> dict[str, Any]:
    import jax

    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    dev = jax.devices()[0]
    info = {
        "cpu_model": model,
        "cpu_cores": os.cpu_count(),
        "cpu_cores_usable": usable,
        "memory_bytes": _total_memory(),
        "jax_version": jax.__version__,
        "backend": jax.default_backend(),
        "device_kind": dev.device_kind,
        "device_count": jax.device_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "platform": platform.platform(),
    }
    for name in ("scipy", "diffrax"):
        try:
            info[name] = __import__(name).__version__
        except ImportError:
            info[name] = None
    return info


def _meminfo(key: str) -> int | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def _total_memory() -> int | None:
    return _meminfo("MemTotal")


def memory_limit() -> int:
    """:data:`MEMORY_LIMIT_BYTES`, or 60% of the memory available now if that is less."""
    avail = _meminfo("MemAvailable")
    return MEMORY_LIMIT_BYTES if avail is None else min(MEMORY_LIMIT_BYTES, int(0.6 * avail))


def _git_state() -> dict[str, Any] | None:
    """The commit of the code measured, and whether the working tree differed from it."""
    root = Path(__file__).resolve().parents[1]
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=root, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            capture_output=True, text=True, cwd=root, check=True,
        ).stdout.strip()  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        return None
    return {"commit": commit, "modified_files": dirty.splitlines()}


def _load() -> list[float] | None:
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:
        return None


# ----------------------------------------------------------------------------- agreement


@functools.lru_cache(maxsize=4)
def _reference(batch: int, horizon: float, dt: float):
    return reference_trajectory(make_batch(batch), horizon, dt)


def reference_trajectory(scenarios, horizon: float, dt: float = DT):
    """dobjax's sampled trajectory of a batch: plant states (4, N+1, B) and estimates (2, N+1, B),
    the layout of :mod:`tuning.baselines`."""
    import jax

    from dobjax.simulation import rollout

    controller, gains, _ = dob_setup()
    run = jax.jit(jax.vmap(lambda s: rollout(controller, gains, s, horizon=horizon, dt=dt)))
    tr = run(scenarios)
    x = np.transpose(np.asarray(tr.x), (2, 1, 0))
    est = np.transpose(np.asarray(tr.estimate), (2, 1, 0))
    return x, est


def check_agreement(name: str, y, data, x_ref, est_ref, *, horizon: float) -> dict[str, Any]:
    """Compares a baseline's closed-loop states ``y`` (10, N+1, B) with dobjax's; raises
    :class:`BaselineMismatchError` above :data:`AGREEMENT_TOL`."""
    from tuning import baselines as bl

    state = bl.agreement(np.asarray(y)[:4], x_ref)
    est = bl.agreement(bl.estimate(data, np.asarray(y)), est_ref)
    result = {
        "max_scaled_state_diff": state,
        "max_scaled_estimate_diff": est,
        "horizon_s": horizon,
        "scenarios": int(x_ref.shape[-1]),
        "tolerance": AGREEMENT_TOL,
    }
    if not (state <= AGREEMENT_TOL and est <= AGREEMENT_TOL):
        raise BaselineMismatchError(
            f"{name} baseline disagrees with dobjax: scaled state difference {state:.3g}, "
            f"estimate difference {est:.3g} (tolerance {AGREEMENT_TOL:g}); timing not reported"
        )
    return result


# ----------------------------------------------------------------------------- measurements


def _steps(horizon: float, dt: float) -> int:
    from dobjax.simulation import num_steps

    return num_steps(horizon, dt)


def bench_dobjax_forward(sz, gains, dt, say) -> tuple[list[dict], dict]:
    """The forward rows of dobjax, both outputs; the times returned are the summary's."""
    rows, times = [], {}
    H = sz["horizon"]
    runs = {output: forward_fn(H, dt, output) for output in OUTPUTS}
    for B in sz["batches"]:
        sc = make_batch(B)
        for output, run in runs.items():
            say(f"dobjax forward ({output}), batch {B}")
            t = best_time(
                lambda sc=sc, run=run: run(gains, sc),
                min_time_s=sz["min_time_s"], max_repeats=sz["max_repeats"],
            )  # fmt: skip
            if output == "summary":
                times[B] = t
            rows.append(_row("dobjax", B, "float64", H, dt, t, output=output))
    return rows, times


def _row(impl, B, dtype, horizon, dt, seconds, **extra) -> dict[str, Any]:
    n = _steps(horizon, dt)
    return {
        "impl": impl,
        "batch": B,
        "dtype": dtype,
        "scenario_steps_per_s": B * n / seconds,
        "horizon_s": horizon,
        "steps": n,
        "seconds": seconds,
        **extra,
    }


def bench_numpy(sz, gains, model, dt, say) -> tuple[list[dict], dict]:
    from tuning import baselines as bl

    say("numpy baseline: agreement check")
    Hc = sz["check_horizon"]
    check = make_batch(sz["check_batch"])
    x_ref, est_ref = _reference(sz["check_batch"], Hc, dt)
    data = bl.loop_data(check, gains, model)
    agree = check_agreement(
        "numpy", bl.numpy_rk4(data, horizon=Hc, dt=dt, record=True), data, x_ref, est_ref,
        horizon=Hc,
    )  # fmt: skip
    rows = []
    for B in sz["batches"]:
        H = sz["numpy_horizon"].get(B, sz["horizon"])
        say(f"numpy baseline, batch {B}, horizon {H} s")
        d = bl.loop_data(make_batch(B), gains, model)
        t = _time_plain(lambda d=d, H=H: bl.numpy_rk4(d, horizon=H, dt=dt), sz)
        rows.append(_row("numpy", B, "float64", H, dt, t, agreement=agree["max_scaled_state_diff"]))
    return rows, agree


def _time_plain(fn, sz) -> float:
    times: list[float] = []
    while len(times) < 1 or (sum(times) < sz["min_time_s"] and len(times) < sz["max_repeats"]):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def bench_solve_ivp(sz, gains, model, dt, say) -> tuple[list[dict], dict]:
    from tuning import baselines as bl

    S, H = sz["ivp_scenarios"], sz["ivp_horizon"]
    say(f"solve_ivp baseline: {S} scenarios, horizon {H} s")
    sc = make_batch(S)
    x_ref, est_ref = _reference(S, H, dt)
    data = bl.loop_data(sc, gains, model)
    ys, seconds, nfev = [], 0.0, 0
    for i in range(S):
        one = bl.select(data, slice(i, i + 1))
        y, _ = bl.solve_ivp_dop853(one, horizon=H, dt=dt)
        ys.append(y)
        t0 = time.perf_counter()
        _, nf = bl.solve_ivp_dop853(one, horizon=H, dt=dt, t_eval=False)
        seconds += time.perf_counter() - t0
        nfev += nf
    agree = check_agreement(
        "solve_ivp", np.concatenate(ys, axis=-1), data, x_ref, est_ref, horizon=H
    )
    n = _steps(H, dt)
    row = _row(
        "solve_ivp", 1, "float64", H, dt, seconds / S, agreement=agree["max_scaled_state_diff"],
        scenarios_timed=S, field_evaluations_per_step=nfev / (S * n), rtol=1e-12, atol=1e-12,
        note="one scenario at a time: a batch of B takes B times as long",
    )  # fmt: skip
    return [row], agree


def bench_diffrax(sz, gains, model, dt, say) -> tuple[list[dict], dict | None]:
    from tuning import baselines as bl

    if not bl.diffrax_available():
        say("diffrax not installed: its baseline is left out")
        return [], None
    import jax.numpy as jnp

    say("diffrax baseline: agreement check")
    Hc = sz["check_horizon"]
    check = make_batch(sz["check_batch"])
    x_ref, est_ref = _reference(sz["check_batch"], Hc, dt)
    data = bl.loop_data(check, gains, model)
    y = bl.diffrax_rk4(horizon=Hc, dt=dt, record=True)(_tree_map(jnp.asarray, data))
    agree = check_agreement("diffrax", y, data, x_ref, est_ref, horizon=Hc)
    H = sz["horizon"]
    solve = bl.diffrax_rk4(horizon=H, dt=dt)
    rows = []
    for B in sz["batches"]:
        say(f"diffrax baseline, batch {B}")
        d = shard(_tree_map(jnp.asarray, bl.loop_data(make_batch(B), gains, model)), axis=-1)
        t = best_time(
            lambda d=d: solve(d), min_time_s=sz["min_time_s"], max_repeats=sz["max_repeats"]
        )
        rows.append(
            _row("diffrax", B, "float64", H, dt, t, agreement=agree["max_scaled_state_diff"])
        )
    return rows, agree


def bench_grad(sz, forward_times, dt, say) -> list[dict]:
    H = sz["horizon"]
    from tuning.objective import checkpoint_policy

    vg, z0, cost = grad_problem(H, checkpoint="auto", dt=dt, value=True)  # as dobjax tune runs
    rows = []
    for B in sz["batches"]:
        say(f"value_and_grad, batch {B}")
        sc = make_batch(B)
        reps = dict(min_time_s=sz["min_time_s"], max_repeats=sz["max_repeats"])
        t = best_time(lambda sc=sc: vg(z0, sc), **reps)
        # the cost alone: the same rollouts, keeping only what the cost reads (XLA drops the
        # control's time derivative and the other metrics of the forward pass)
        t_cost = best_time(lambda sc=sc: cost(z0, sc), **reps)
        # ratio: value_and_grad of the cost over the cost itself, the same function's value
        rows.append({
            "batch": B, "ratio": t / t_cost, "horizon_s": H, "grad_seconds": t,
            "cost_seconds": t_cost,
            "forward_seconds": forward_times[B], "ratio_to_summary": t / forward_times[B],
            "checkpointed": True, "checkpoint_policy": checkpoint_policy("auto", B, H, dt),
            "cost_scenario_steps_per_s": B * _steps(H, dt) / t_cost,
        })  # fmt: skip
    return rows


def bench_float32(sz, gains, dt, say) -> tuple[dict, dict]:
    import jax
    import jax.numpy as jnp

    from dobjax.metrics import from_summary

    B, H = sz["float32_batch"], sz["horizon"]
    say(f"float32 forward, batch {B}")
    run = forward_fn(H, dt)
    sc64 = make_batch(B)
    sc32 = cast(sc64, jnp.float32)
    g32 = cast(gains, jnp.float32)
    t = best_time(
        lambda: run(g32, sc32), min_time_s=sz["min_time_s"], max_repeats=sz["max_repeats"]
    )
    s32 = run(g32, sc32)
    s64 = run(gains, sc64)
    if s32.sq_error.dtype != jnp.float32:
        raise RuntimeError("the float32 rollout did not stay in float32")
    m32, m64 = jax.vmap(from_summary)(s32), jax.vmap(from_summary)(s64)

    def rel(a, b):
        a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
        return float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-300)))

    fields = ("sq_error", "sq_control", "control_variation", "max_abs_error", "sq_control_rate")
    dev = {
        "batch": B,
        "horizon_s": H,
        "rms_error_max_rel_dev": rel(m32.rms_error, m64.rms_error),
        "rms_control_max_rel_dev": rel(m32.rms_control, m64.rms_control),
        "summary_max_rel_dev": {f: rel(getattr(s32, f), getattr(s64, f)) for f in fields},
        "diverged_differ": int(np.sum(np.asarray(s32.diverged) != np.asarray(s64.diverged))),
    }
    return _row("dobjax", B, "float32", H, dt, t, output="summary"), dev


# ----------------------------------------------------------------------------- subprocesses


def _worker_env(cache_dir: str | None) -> dict[str, str]:
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parents[1])
    env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
    env["DOBJAX_CACHE_DIR"] = cache_dir or ""  # empty: no persistent cache
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    return env


def run_worker(kind: str, params: dict, *, cache_dir: str | None = None) -> dict[str, Any]:
    """Runs one measurement in a fresh ``python -m tuning.bench`` process; its JSON result."""
    proc = subprocess.run(
        [sys.executable, "-m", "tuning.bench", kind, json.dumps(params)],
        capture_output=True, text=True, env=_worker_env(cache_dir),
    )  # fmt: skip
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith(_RESULT)]
    if proc.returncode != 0 or not lines:
        tail = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
        raise WorkerError(f"bench worker {kind} failed (exit {proc.returncode}): {tail}")
    return json.loads(lines[-1][len(_RESULT) :])


_RESULT = "BENCH_RESULT "


def bench_memory(sz, dt, say) -> list[dict]:
    """One fresh process per case; with ``sz["memory_parallel"]`` the (small) cases run at once
    (memory is per process, so their figures do not mix; their seconds do)."""
    from concurrent.futures import ThreadPoolExecutor

    limit = memory_limit()
    B = sz["memory_batch"]
    cases = [(H, ck) for H in sz["memory_horizons"] for ck in (True, False)]
    say(f"gradient memory: horizons {sz['memory_horizons']} s, batch {B}, checkpoint on / off")

    cache = _cache_dir()  # this process's compilation cache: a case compiled here loads from it

    def one(case):
        H, ck = case
        params = dict(horizon=H, batch=B, checkpointed=ck, dt=dt, limit=limit)
        return run_worker("memory", params, cache_dir=cache)

    with ThreadPoolExecutor(len(cases) if sz["memory_parallel"] else 1) as pool:
        return list(pool.map(one, cases))


def bench_compile(sz, dt, say) -> tuple[dict, dict]:
    out, detail = {}, {}
    for kind, size in (("rollout", sz["compile_rollout"]), ("tune_step", sz["compile_tune"])):
        with tempfile.TemporaryDirectory(prefix="dobjax-bench-cache-") as cache:
            for phase in ("cold", "warm"):
                say(f"compile time: {kind}, {phase} cache")
                r = run_worker(f"compile_{kind}", dict(size, dt=dt), cache_dir=cache)
                r["cache_files"] = sum(1 for p in Path(cache).rglob("*") if p.is_file())
                out[f"{kind}_{phase}"] = r["compile_s"]
                detail[f"{kind}_{phase}"] = r
    return out, detail


def _cache_dir() -> str | None:
    import jax

    return jax.config.jax_compilation_cache_dir or None


def _rss_now() -> int:
    try:
        pages = int(Path("/proc/self/statm").read_text().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE")
    except OSError:
        return 0


def _peak_rss() -> int:
    """This process's peak resident memory: the kernel's high-water mark ``VmHWM``.

    Not ``ru_maxrss``: on Linux that carries over the parent's resident size from the fork
    into the exec'd child, so a child of a large process starts with the parent's peak.
    """
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r if sys.platform == "darwin" else r * 1024  # Linux reports KiB


def _reset_peak_rss() -> bool:
    """Resets ``VmHWM`` to the current resident size (Linux ``clear_refs`` 5); False if not."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        return False
    return True


class _RssSampler:
    """Samples this process's resident memory every few milliseconds in a thread."""

    def __init__(self, every_s: float = 0.002):
        self.every, self.peak, self._stop = every_s, _rss_now(), threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self._stop.is_set():
            self.peak = max(self.peak, _rss_now())
            time.sleep(self.every)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, _rss_now())


def _worker_memory(p: dict) -> dict:
    import jax

    H, B, ck = p["horizon"], p["batch"], p["checkpointed"]
    vg, z0 = grad_problem(H, checkpoint=ck, dt=p["dt"])
    sc = make_batch(B)
    _block(jax.numpy.zeros(()) + 1.0)  # the runtime is up
    base = _rss_now()
    _reset_peak_rss()
    compiled = vg.lower(z0, sc).compile()
    compile_peak = _peak_rss() - base
    ma = compiled.memory_analysis()
    est = None
    if ma is not None:
        est = int(ma.temp_size_in_bytes + ma.argument_size_in_bytes + ma.output_size_in_bytes)
    row = {
        "horizon_s": H, "batch": B, "checkpointed": ck, "peak_bytes": None,
        "xla_estimate_bytes": est, "compile_peak_bytes": compile_peak,
    }  # fmt: skip
    if est is not None and est > p["limit"]:
        row["skipped"] = (
            f"not run: XLA estimate {est / 2**30:.3g} GiB exceeds the limit "
            f"{p['limit'] / 2**30:.3g} GiB"
        )
        return row
    before = _rss_now()
    # Peak of the call alone where the kernel lets the high-water mark be reset after
    # compiling; otherwise it includes compilation (peak_includes_compile).
    row["peak_includes_compile"] = not _reset_peak_rss()
    start = before if not row["peak_includes_compile"] else base
    t0 = time.perf_counter()
    with _RssSampler() as s:
        _block(compiled(z0, sc))
    row["seconds"] = time.perf_counter() - t0
    row["peak_bytes"] = _peak_rss() - start
    row["sampled_peak_bytes"] = s.peak - before
    return row


def _first_and_steady(call) -> dict:
    t0 = time.perf_counter()
    _block(call())
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    _block(call())
    steady = time.perf_counter() - t0
    return {"first_call_s": first, "steady_call_s": steady, "compile_s": max(first - steady, 0.0)}


def _worker_compile_rollout(p: dict) -> dict:
    _, gains, _ = dob_setup()
    sc = make_batch(p["batch"])
    run = forward_fn(p["horizon"], p["dt"])
    return {
        **_first_and_steady(lambda: run(gains, sc)),
        "batch": p["batch"],
        "horizon_s": p["horizon"],
    }


def _worker_compile_tune_step(p: dict) -> dict:
    import jax

    from tuning import config, optimise, programs
    from tuning import parameterisation as pz
    from tuning.objective import make_objective

    cfg = config.load(
        None,
        {
            "simulation": {"horizon": p["horizon"], "dt": p["dt"]},
            "training": {"batch": p["batch"]},
        },
    )
    objective = make_objective(cfg, config.distribution(cfg))
    z0 = objective.param.from_gains(pz.paper_gains(cfg["controller"]))
    train = objective.sample(jax.random.PRNGKey(cfg["seed"]))
    optimizer = optimise.make_optimizer(cfg["optimizer"])
    state = optimise.init_state(z0, optimizer)
    step = optimise.make_step(
        objective, optimizer, train, dt=cfg["simulation"]["dt"], constraints=cfg["constraints"]
    )
    _block(state)
    t0 = time.perf_counter()
    # as dobjax tune does: traced and exported once, loaded by a warm start (tuning.programs)
    step = programs.cached_jit(
        step, (state,), key={"program": "tune_step", "config": cfg},
        compiler_options=programs.quick_compile_options(),
    )  # fmt: skip
    load_s = time.perf_counter() - t0
    # the loop of dobjax tune: each call gets the state the last one returned, so a second
    # compile for the returned arrays' signature (committed, say) counts here too
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        state, _ = _block(step(state))
        times.append(time.perf_counter() - t0)
    first, second, steady = times
    return {
        "first_call_s": first + load_s, "second_call_s": second, "steady_call_s": steady,
        "compile_s": load_s + max(first - steady, 0.0) + max(second - steady, 0.0),
        "trace_or_load_s": load_s, "batch": p["batch"], "horizon_s": p["horizon"],
    }  # fmt: skip


def _worker_grad_split(p: dict) -> dict:
    """``value_and_grad`` of the tuner's cost taken apart: the forward pass that keeps what the
    backward pass needs (``jax.vjp``), and the backward pass (its pullback) alone, each jitted
    and timed as the bench's gradient rows are, beside the cost itself."""
    import jax

    from tuning import config, objective
    from tuning import parameterisation as pz

    H, B = p["horizon"], p["batch"]
    policy = p.get("checkpoint", "auto")
    cfg = config.load(None, {"simulation": {"horizon": H, "dt": p["dt"], "checkpoint": policy}})
    obj = objective.make_objective(cfg, config.distribution(cfg))
    z0 = obj.param.from_gains(pz.paper_gains("dob"))
    sc = make_batch(B)

    def cost(z, s):
        return obj.batch_loss(z, s)[0]

    value = jax.jit(cost)
    vg = jax.jit(jax.value_and_grad(cost))
    forward = jax.jit(lambda z, s: jax.vjp(lambda z_: cost(z_, s), z))
    backward = jax.jit(lambda pullback: pullback(jax.numpy.ones(())))
    pullback = _block(forward(z0, sc))[1]
    (v, g), g_split = vg(z0, sc), backward(pullback)
    same = all(
        bool(jax.numpy.array_equal(a, b))
        for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(g_split), strict=True)
    )

    def timed(fn):
        return best_time(fn, min_time_s=p.get("min_time_s", 1.0), max_repeats=5)

    t = {
        "cost_s": timed(lambda: value(z0, sc)),
        "value_and_grad_s": timed(lambda: vg(z0, sc)),
        "forward_pass_s": timed(lambda: forward(z0, sc)),
        "backward_pass_s": timed(lambda: backward(pullback)),
    }
    return {
        **t, "batch": B, "horizon_s": H, "value": float(v), "same_gradient": same,
        "checkpoint_policy": objective.checkpoint_policy(policy, B, H, p["dt"]),
        "ratios": {k: t[k] / t["cost_s"] for k in t if k != "cost_s"},
    }  # fmt: skip


_WORKERS = {
    "grad_split": _worker_grad_split,
    "memory": _worker_memory,
    "compile_rollout": _worker_compile_rollout,
    "compile_tune_step": _worker_compile_tune_step,
}


def _worker_main(argv: list[str]) -> int:
    from tuning.runtime import configure_jax

    kind, params = argv[0], json.loads(argv[1])
    configure_jax()
    result = _WORKERS[kind](params)
    print(_RESULT + json.dumps(result), flush=True)
    return 0


# ----------------------------------------------------------------------------- the run


def run_bench(
    quick: bool = False, *, progress: Callable[[str], None] | None = None
) -> dict[str, Any]:
    """Runs every measurement (small sizes with ``quick``) and returns the JSON document."""
    import jax

    from dobjax import paper

    say = progress or (lambda msg: None)
    if not jax.config.jax_enable_x64:
        raise RuntimeError("dobjax bench needs float64: enable jax_enable_x64 first")
    t_start = time.perf_counter()
    sz = SIZES[bool(quick)]
    _, gains, dt = dob_setup()
    model = paper.NOMINAL_PARAMS
    doc: dict[str, Any] = {
        "machine": {**machine_info(), "load_average_start": _load()},
        "quick": bool(quick),
        "code": _git_state(),
        "scenario": (
            f"the paper's DOB closed loop (dobjax.paper.setups()['dob'], dt = {dt}), plant "
            f"parameters spread +-{SPREAD:.0%} per scenario (seed 0)"
        ),
        "sizes": {k: (dict(v) if isinstance(v, dict) else v) for k, v in sz.items()},
    }
    doc["sizes"]["numpy_horizon"] = {str(k): v for k, v in sz["numpy_horizon"].items()}
    sections: dict[str, float] = {}

    def timed(name, fn, *args):
        t0 = time.perf_counter()
        out = fn(*args)
        sections[name] = time.perf_counter() - t0
        return out

    forward, times = timed("dobjax_forward", bench_dobjax_forward, sz, gains, dt, say)
    agreement = {}
    for name, fn in (
        ("numpy", bench_numpy),
        ("solve_ivp", bench_solve_ivp),
        ("diffrax", bench_diffrax),
    ):
        rows, agree = timed(name, fn, sz, gains, model, dt, say)
        forward += rows
        if agree is not None:
            agreement[name] = agree
    row32, dev32 = timed("float32", bench_float32, sz, gains, dt, say)
    forward.append(row32)
    doc["forward"] = forward
    doc["agreement"] = agreement
    doc["float32"] = dev32
    doc["grad_ratio"] = timed("grad_ratio", bench_grad, sz, times, dt, say)
    doc["memory"] = timed("memory", bench_memory, sz, dt, say)
    doc["compile_s"], doc["compile_detail"] = timed("compile", bench_compile, sz, dt, say)
    doc["machine"]["load_average_end"] = _load()
    doc["section_s"] = sections
    doc["wall_s"] = time.perf_counter() - t_start
    return doc


# ----------------------------------------------------------------------------- report


def _fmt_rate(x: float | None) -> str:
    if x is None:
        return "-"
    if x >= 1e6:
        return f"{x / 1e6:.3g} M"
    if x >= 1e3:
        return f"{x / 1e3:.3g} k"
    return f"{x:.3g}"


def _bytes(b: int | None) -> str:
    if b is None:
        return "-"
    for unit, size in (("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if abs(b) >= size:
            return f"{b / size:.3g} {unit}"
    return f"{b} B"


def table(doc: dict[str, Any]) -> str:
    """The markdown tables of a bench document."""
    m = doc["machine"]
    fw = doc["forward"]

    def rate(impl, B, dtype="float64", output="summary"):
        hits = [
            r for r in fw
            if r["impl"] == impl and r["batch"] == B and r["dtype"] == dtype
            and r.get("output", "summary") == output
        ]  # fmt: skip
        return hits[0]["scenario_steps_per_s"] if hits else None

    ivp = [r for r in fw if r["impl"] == "solve_ivp"]
    ivp_rate = ivp[0]["scenario_steps_per_s"] if ivp else None
    grad = {r["batch"]: r for r in doc["grad_ratio"]}
    has_diffrax = any(r["impl"] == "diffrax" for r in fw)
    batches = sorted({r["batch"] for r in fw if r["impl"] == "dobjax" and r["dtype"] == "float64"})
    head = ["batch", "dobjax end state (e)", "dobjax summary", "numpy", "solve_ivp (per scenario)"]
    head += ["diffrax"] if has_diffrax else []
    head += ["dobjax f32", "end state / numpy", "cost only (d)", "grad / cost", "grad / summary"]
    lines = [
        f"Machine: {m['cpu_model']}, {m['cpu_cores']} cores, JAX {m['jax_version']} "
        f"({m['backend']}, {m['device_kind']} x {m['device_count']} devices); "
        f"load average at start {m.get('load_average_start')}"
        f", at end {m.get('load_average_end')}.",
        "",
        "Forward throughput, scenario-steps per second (float64 unless stated):",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    for B in batches:
        e, n = rate("dobjax", B, output="final_state"), rate("numpy", B)
        cells = [str(B), _fmt_rate(e), _fmt_rate(rate("dobjax", B)), _fmt_rate(n)]
        cells += [_fmt_rate(ivp_rate)]
        cells += [_fmt_rate(rate("diffrax", B))] if has_diffrax else []
        cells += [
            _fmt_rate(rate("dobjax", B, "float32")),
            "-" if not (e and n) else f"{e / n:.3g}x",
        ]
        g = grad.get(B, {})
        cells += [
            _fmt_rate(g.get("cost_scenario_steps_per_s")),
            "-" if "ratio" not in g else f"{g['ratio']:.3g}",
            "-" if "ratio_to_summary" not in g else f"{g['ratio_to_summary']:.3g}",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    f32 = doc["float32"]
    lines += [
        "",
        "(e) `rollout_final`: the closed loop integrated to the horizon, the work the baselines"
        " do; the summary (`rollout_summary`) also takes the control's time derivative and every"
        " metric at every step, and the f32 column is the summary too."
        " (d) the tuner's tracking cost alone (`value` of what the gradient columns"
        " differentiate): the same rollouts, keeping only the squared error that the cost reads."
        " grad / cost divides the gradient's time by the cost alone (the value of the same"
        " function: the `ratio` of the JSON), grad / summary by the summary.",
        "",
        f"float32 (batch {f32['batch']}, {f32['horizon_s']} s): RMS error within "
        f"{f32['rms_error_max_rel_dev']:.2g} relative of float64, RMS control within "
        f"{f32['rms_control_max_rel_dev']:.2g}.",
        "",
        "Gradient memory (value_and_grad of the tracking cost):",
        "",
        "| horizon [s] | batch | checkpointed | peak RSS (a) | XLA estimate (b) | sampled (c) "
        "| run [s] |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in doc["memory"]:
        peak = _bytes(r["peak_bytes"]) if r["peak_bytes"] is not None else "not run (estimate)"
        sec = f"{r['seconds']:.3g}" if "seconds" in r else "-"
        lines.append(
            f"| {r['horizon_s']} | {r['batch']} | {'yes' if r['checkpointed'] else 'no'} | {peak} "
            f"| {_bytes(r['xla_estimate_bytes'])} | {_bytes(r.get('sampled_peak_bytes'))} | {sec} |"
        )
    c = doc["compile_s"]
    lines += [
        "",
        "(a) the process's peak resident memory during the call (kernel high-water mark VmHWM,"
        " reset after compiling) above its resident size before the call; (b) temp + argument"
        " + output bytes of the compiled executable; (c) the same peak sampled every 2 ms.",
        "",
        "Compile time [s] (first call minus a steady call, fresh process each; the tuning"
        " step: its first two calls, each fed the state the last returned, minus two steady"
        " calls):",
        "",
        "| | cold (empty cache) | warm (persistent cache) |",
        "|---|---|---|",
        f"| forward rollout | {c['rollout_cold']:.3g} | {c['rollout_warm']:.3g} |",
        f"| tuning step | {c['tune_step_cold']:.3g} | {c['tune_step_warm']:.3g} |",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(_worker_main(sys.argv[1:]))
