"""The measurements that need a fresh process, and how the benchmark runs them.

:func:`run_worker` starts ``python -m tuning.bench KIND PARAMS`` (:mod:`tuning.bench.__main__`)
with its own compilation cache folder and reads back the one ``BENCH_RESULT`` line that
:func:`main` prints there. The kinds (:data:`WORKERS`): ``memory`` (the gradient's peak memory),
``compile_rollout`` and ``compile_tune_step`` (cold or warm compile time, by the cache folder
given), ``plants`` (throughput of each plant's loop, from its config: the arm beside a URDF
robot) and ``grad_split`` (the gradient's forward and backward passes timed apart; not part of
the bench run).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import jax
from jax.flatten_util import ravel_pytree

from tuning import config, objective
from tuning.bench import machine
from tuning.bench.cases import dob_objective, dob_setup, forward_fn, grad_problem, make_batch
from tuning.bench.timing import best_time, first_and_steady
from tuning.bench.timing import block as _block
from tuning.methods import lbfgs
from tuning.problem import Problem

RESULT = "BENCH_RESULT "


class WorkerError(RuntimeError):
    """A measurement process failed; the message ends with its last line of stderr."""


def _worker_memory(p: dict) -> dict:
    H, B, ck = p["horizon"], p["batch"], p["checkpointed"]
    vg, z0 = grad_problem(H, checkpoint=ck, dt=p["dt"])
    sc = make_batch(B)
    _block(jax.numpy.zeros(()) + 1.0)  # the runtime is up
    base = machine.rss_now()
    machine.reset_peak_rss()
    compiled = vg.lower(z0, sc).compile()
    compile_peak = machine.peak_rss() - base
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
    before = machine.rss_now()
    # Peak of the call alone where the kernel lets the high-water mark be reset after
    # compiling; otherwise it includes compilation (peak_includes_compile).
    row["peak_includes_compile"] = not machine.reset_peak_rss()
    start = before if not row["peak_includes_compile"] else base
    t0 = time.perf_counter()
    with machine.RssSampler() as s:
        _block(compiled(z0, sc))
    row["seconds"] = time.perf_counter() - t0
    row["peak_bytes"] = machine.peak_rss() - start
    row["sampled_peak_bytes"] = s.peak - before
    return row


def _worker_compile_rollout(p: dict) -> dict:
    _, gains, _ = dob_setup()
    sc = make_batch(p["batch"])
    run = forward_fn(p["horizon"], p["dt"])
    return {
        **first_and_steady(lambda: run(gains, sc)),
        "batch": p["batch"],
        "horizon_s": p["horizon"],
    }


def _worker_compile_tune_step(p: dict) -> dict:
    """The compile of the default tuner's step (one L-BFGS evaluation: cost and gradient of
    the training batch), built as ``dobjax tune`` builds it (``tuning.methods.lbfgs.programs``)."""
    cfg = config.load(
        None,
        {
            "simulation": {"horizon": p["horizon"], "dt": p["dt"]},
            "training": {"batch": p["batch"]},
        },
    )
    problem = Problem.of(cfg)
    z0 = problem.start()
    x0, unravel = ravel_pytree(z0)
    _block(problem.training)
    t0 = time.perf_counter()
    # as dobjax tune does: traced and exported once, loaded by a warm start (tuning.programs)
    _, evaluate, X = lbfgs.programs(problem, x0, unravel, 1)
    load_s = time.perf_counter() - t0
    X = X + x0
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        _block(evaluate(X))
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
    H, B = p["horizon"], p["batch"]
    policy = p.get("checkpoint", "auto")
    obj, z0 = dob_objective(H, dt=p["dt"], checkpoint=policy)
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


def _worker_plants(p: dict) -> dict:
    """Throughput per plant (``plants``): for each config of ``p["configs"]`` (a path, from the
    current folder as the config's URDF path is, or None for the defaults: the arm), its closed
    loop (:func:`tuning.loop.closed_loop`, the controller's start gains) on ``p["batch"]``
    scenarios of its distribution over ``p["horizon"]`` s at its step: the forward summary
    rollout as ``dobjax evaluate`` runs it, and ``value_and_grad`` of the tuner's cost beside the
    cost, each the best of a few warm calls; a first call's excess over a warm one is the
    compile."""
    reps = dict(min_time_s=p.get("min_time_s", 1.0), max_repeats=p.get("max_repeats", 5))
    return {"rows": [_plant_row(c, p["batch"], p["horizon"], reps) for c in p["configs"]]}


def _plant_row(path, B: int, H: float, reps: dict) -> dict:
    from dobjax.sampling import sample_scenarios
    from dobjax.simulation import SaveSummary, num_steps, simulate
    from tuning import loop as tloop
    from tuning import plants, registry
    from tuning.bench.cases import shard

    cfg = config.load(path, {"simulation": {"horizon": H}})
    dt, spec = cfg.simulation.dt, plants.get(cfg.plant)
    sc = shard(sample_scenarios(config.distribution(cfg), jax.random.PRNGKey(0), B))
    loop, rec = tloop.closed_loop(cfg), SaveSummary()
    gains = registry.paper_gains(cfg.controller, cfg.plant)
    forward = jax.jit(jax.vmap(lambda s: simulate(loop, gains, s, horizon=H, dt=dt, record=rec)))
    first = first_and_steady(lambda: forward(sc))
    t_forward = best_time(lambda: forward(sc), **reps)
    obj = Problem.of(cfg)
    z0 = obj.param.from_gains(gains)
    cost = jax.jit(lambda z, s: obj.batch_loss(z, s)[0])
    vg = jax.jit(jax.value_and_grad(lambda z, s: obj.batch_loss(z, s)[0]))
    grad_first = first_and_steady(lambda: vg(z0, sc))
    t_grad = best_time(lambda: vg(z0, sc), **reps)
    t_cost = best_time(lambda: cost(z0, sc), **reps)
    n = num_steps(H, dt)
    return {
        "plant": spec.name, "config": path, "dof": spec.plant.dof, "controller": cfg.controller,
        "batch": B, "horizon_s": H, "dt": dt, "steps": n,
        "forward_seconds": t_forward, "forward_scenario_steps_per_s": B * n / t_forward,
        "forward_compile_s": first["compile_s"],
        "grad_seconds": t_grad, "cost_seconds": t_cost, "grad_ratio": t_grad / t_cost,
        "grad_scenario_steps_per_s": B * n / t_grad, "grad_compile_s": grad_first["compile_s"],
    }  # fmt: skip


WORKERS = {
    "plants": _worker_plants,
    "grad_split": _worker_grad_split,
    "memory": _worker_memory,
    "compile_rollout": _worker_compile_rollout,
    "compile_tune_step": _worker_compile_tune_step,
}


def main(argv: list[str]) -> int:
    """Runs one worker in this process (JAX configured already) and prints its result line."""
    kind, params = argv[0], json.loads(argv[1])
    result = WORKERS[kind](params)
    print(RESULT + json.dumps(result), flush=True)
    return 0


def _worker_env(cache_dir: str | None) -> dict[str, str]:
    env = dict(os.environ)
    root = str(machine.ROOT)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
    env["DOBJAX_CACHE_DIR"] = cache_dir or ""  # empty: no persistent cache
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    return env


def run_worker(
    kind: str, params: dict, *, cache_dir: str | None = None, cwd: str | Path | None = None
) -> dict[str, Any]:
    """Runs one measurement in a fresh ``python -m tuning.bench`` process (in the folder
    ``cwd``, by default this one's); its JSON result."""
    proc = subprocess.run(
        [sys.executable, "-m", "tuning.bench", kind, json.dumps(params)],
        capture_output=True, text=True, env=_worker_env(cache_dir), cwd=cwd,
    )  # fmt: skip
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith(RESULT)]
    if proc.returncode != 0 or not lines:
        tail = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
        raise WorkerError(f"bench worker {kind} failed (exit {proc.returncode}): {tail}")
    return json.loads(lines[-1][len(RESULT) :])


def cache_dir() -> str | None:
    """This process's compilation cache folder (a worker given it loads what was compiled here)."""
    return jax.config.jax_compilation_cache_dir or None


def cache_files(folder: str) -> int:
    return sum(1 for p in Path(folder).rglob("*") if p.is_file())
