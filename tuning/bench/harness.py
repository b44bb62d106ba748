"""The benchmark run: every measurement of :mod:`tuning.bench`, in order, as one JSON document.

:func:`run_bench` times dobjax's forward rollouts, each baseline after its agreement check
(:mod:`tuning.bench.agreement`), the gradient against the cost, float32 against float64, and
starts the fresh processes of the memory and compile cases (:mod:`tuning.bench.workers`).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from dobjax import paper
from dobjax.metrics import from_summary
from tuning.bench import baselines as bl
from tuning.bench import machine, workers
from tuning.bench.agreement import check_agreement, reference
from tuning.bench.cases import (
    OUTPUTS,
    SPREAD,
    cast,
    dob_setup,
    forward_fn,
    grad_problem,
    make_batch,
    shard,
    steps,
)
from tuning.bench.timing import best_time, time_plain
from tuning.objective import checkpoint_policy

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
        # each plant's loop from its config (workers' "plants"): the arm, the URDF example
        plants=dict(
            configs=(None, "configs/urdf_planar3.json", "configs/urdf_arm7.json"),
            batch=64,
            horizon=1.0,
        ),
        # dobjax tune on this config from the command line, cold (an empty compilation cache)
        cold_tune="configs/urdf_arm7.json",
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
        plants=dict(
            configs=(None, "configs/urdf_planar3.json", "configs/urdf_arm7.json"),
            batch=2,
            horizon=0.05,
        ),
        cold_tune=None,  # a whole tune: full sizes only
        min_time_s=0.0,
        max_repeats=2,
    ),
}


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
    n = steps(horizon, dt)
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
    say("numpy baseline: agreement check")
    Hc = sz["check_horizon"]
    check = make_batch(sz["check_batch"])
    x_ref, est_ref = reference(sz["check_batch"], Hc, dt)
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
        t = time_plain(
            lambda d=d, H=H: bl.numpy_rk4(d, horizon=H, dt=dt),
            min_time_s=sz["min_time_s"], max_repeats=sz["max_repeats"],
        )  # fmt: skip
        rows.append(_row("numpy", B, "float64", H, dt, t, agreement=agree["max_scaled_state_diff"]))
    return rows, agree


def bench_solve_ivp(sz, gains, model, dt, say) -> tuple[list[dict], dict]:
    S, H = sz["ivp_scenarios"], sz["ivp_horizon"]
    say(f"solve_ivp baseline: {S} scenarios, horizon {H} s")
    sc = make_batch(S)
    x_ref, est_ref = reference(S, H, dt)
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
    n = steps(H, dt)
    row = _row(
        "solve_ivp", 1, "float64", H, dt, seconds / S, agreement=agree["max_scaled_state_diff"],
        scenarios_timed=S, field_evaluations_per_step=nfev / (S * n), rtol=1e-12, atol=1e-12,
        note="one scenario at a time: a batch of B takes B times as long",
    )  # fmt: skip
    return [row], agree


def bench_diffrax(sz, gains, model, dt, say) -> tuple[list[dict], dict | None]:
    if not bl.diffrax_available():
        say("diffrax not installed: its baseline is left out")
        return [], None
    say("diffrax baseline: agreement check")
    Hc = sz["check_horizon"]
    check = make_batch(sz["check_batch"])
    x_ref, est_ref = reference(sz["check_batch"], Hc, dt)
    data = bl.loop_data(check, gains, model)
    y = bl.diffrax_rk4(horizon=Hc, dt=dt, record=True)(jax.tree.map(jnp.asarray, data))
    agree = check_agreement("diffrax", y, data, x_ref, est_ref, horizon=Hc)
    H = sz["horizon"]
    solve = bl.diffrax_rk4(horizon=H, dt=dt)
    rows = []
    for B in sz["batches"]:
        say(f"diffrax baseline, batch {B}")
        d = shard(jax.tree.map(jnp.asarray, bl.loop_data(make_batch(B), gains, model)), axis=-1)
        t = best_time(
            lambda d=d: solve(d), min_time_s=sz["min_time_s"], max_repeats=sz["max_repeats"]
        )
        rows.append(
            _row("diffrax", B, "float64", H, dt, t, agreement=agree["max_scaled_state_diff"])
        )
    return rows, agree


def bench_grad(sz, forward_times, dt, say) -> list[dict]:
    H = sz["horizon"]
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
            "cost_scenario_steps_per_s": B * steps(H, dt) / t_cost,
        })  # fmt: skip
    return rows


def bench_float32(sz, gains, dt, say) -> tuple[dict, dict]:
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


def bench_memory(sz, dt, say) -> list[dict]:
    """One fresh process per case; with ``sz["memory_parallel"]`` the (small) cases run at once
    (memory is per process, so their figures do not mix; their seconds do)."""
    limit = machine.memory_limit()
    B = sz["memory_batch"]
    cases = [(H, ck) for H in sz["memory_horizons"] for ck in (True, False)]
    say(f"gradient memory: horizons {sz['memory_horizons']} s, batch {B}, checkpoint on / off")

    cache = workers.cache_dir()  # a case compiled in this process loads from its cache

    def one(case):
        H, ck = case
        params = dict(horizon=H, batch=B, checkpointed=ck, dt=dt, limit=limit)
        return workers.run_worker("memory", params, cache_dir=cache)

    with ThreadPoolExecutor(len(cases) if sz["memory_parallel"] else 1) as pool:
        return list(pool.map(one, cases))


def bench_compile(sz, dt, say) -> tuple[dict, dict]:
    out, detail = {}, {}
    for kind, size in (("rollout", sz["compile_rollout"]), ("tune_step", sz["compile_tune"])):
        with tempfile.TemporaryDirectory(prefix="dobjax-bench-cache-") as cache:
            for phase in ("cold", "warm"):
                say(f"compile time: {kind}, {phase} cache")
                r = workers.run_worker(f"compile_{kind}", dict(size, dt=dt), cache_dir=cache)
                r["cache_files"] = workers.cache_files(cache)
                out[f"{kind}_{phase}"] = r["compile_s"]
                detail[f"{kind}_{phase}"] = r
    return out, detail


def bench_plants(sz, say) -> list[dict]:
    """Each plant's forward and gradient throughput (:func:`tuning.bench.workers` ``plants``),
    in a fresh process run from the repository's root (the configs' paths, and the URDF path in
    them, are from there)."""
    size = sz["plants"]
    say(f"plants: {', '.join(str(c) for c in size['configs'])}, batch {size['batch']}")
    params = {**size, "configs": list(size["configs"]), "min_time_s": sz["min_time_s"],
              "max_repeats": sz["max_repeats"]}  # fmt: skip
    return workers.run_worker("plants", params, cache_dir=workers.cache_dir(), cwd=machine.ROOT)[
        "rows"
    ]


def bench_cold_tune(sz, say) -> dict[str, Any] | None:
    """``dobjax tune --config C`` as a user runs it, in a fresh process with an empty compilation
    cache (``DOBJAX_CACHE_DIR``), from the repository's root: its wall time, compilation
    included, and what the gain file says of the held-out batch (the RMS error cut per axis,
    start over tuned, and the diverged count). None where the sizes name no config."""
    path = sz.get("cold_tune")
    if not path:
        return None
    say(f"cold tune: dobjax tune --config {path}")
    with tempfile.TemporaryDirectory() as folder:
        cache, out = Path(folder) / "cache", Path(folder) / "gains.json"
        cache.mkdir()
        env = {**os.environ, "DOBJAX_CACHE_DIR": str(cache)}
        t0 = time.perf_counter()
        proc = subprocess.run(
            [sys.executable, "-m", "tuning.cli", "tune", "--config", path, "--out", str(out)],
            capture_output=True, text=True, env=env, cwd=machine.ROOT,
        )  # fmt: skip
        wall = time.perf_counter() - t0
        if proc.returncode != 0 or not out.exists():
            tail = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
            raise workers.WorkerError(f"cold tune failed (exit {proc.returncode}): {tail}")
        doc = json.loads(out.read_text())
    start, tuned = doc["heldout"]["start"], doc["heldout"]["tuned"]
    cut = [a / b for a, b in zip(start["rms_error"], tuned["rms_error"], strict=True)]
    return {
        "config": path, "dof": len(cut), "wall_s": wall,
        "iterations": doc["history"]["iterations"], "method": doc["history"]["method"],
        "heldout_n": tuned["n"], "diverged": tuned["diverged"],
        "rms_error_cut": cut, "min_rms_error_cut": min(cut),
    }  # fmt: skip


def run_bench(
    quick: bool = False, *, progress: Callable[[str], None] | None = None
) -> dict[str, Any]:
    """Runs every measurement (small sizes with ``quick``) and returns the JSON document."""
    say = progress or (lambda msg: None)
    if not jax.config.jax_enable_x64:
        raise RuntimeError("dobjax bench needs float64: enable jax_enable_x64 first")
    t_start = time.perf_counter()
    sz = SIZES[bool(quick)]
    _, gains, dt = dob_setup()
    model = paper.NOMINAL_PARAMS
    doc: dict[str, Any] = {
        "machine": {**machine.machine_info(), "load_average_start": machine.load()},
        "quick": bool(quick),
        "code": machine.git_state(),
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
    doc["plants"] = timed("plants", bench_plants, sz, say)
    doc["cold_tune"] = timed("cold_tune", bench_cold_tune, sz, say)
    doc["machine"]["load_average_end"] = machine.load()
    doc["section_s"] = sections
    doc["wall_s"] = time.perf_counter() - t_start
    return doc
