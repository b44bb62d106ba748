"""What a run may ask of the machine: seeds, step counts, sizes and their memory, checked before
anything is allocated or written (docs/validation.md states the limits and the formulas).

Every check raises :class:`tuning.errors.UserError` (:class:`SizeError`) with one line that
says the size, the estimate and the limit. The estimates are bounds on what XLA's
``memory_analysis()`` reports for the programs of this project on the CPU (measured with
JAX 0.4/0.5; ``tests/test_validation.py`` pins them against it):

* a full trajectory (``dobjax reproduce``, the worst-scenario figures of ``dobjax evaluate``):
  :data:`TRAJECTORY_BYTES_PER_STEP` per step (measured 248 to 488 B: temporaries and outputs,
  the adaptive loop's estimates the largest), and its host copy;
* one scenario's summary rollout (a batch of ``tune``, a chunk of ``evaluate``):
  :data:`SCENARIO_BYTES`, whatever the horizon (measured 1.3 to 1.5 kB);
* a gradient through a rollout of ``n`` steps keeps, per scenario, the carries of the
  reverse-mode policy (:func:`gradient_bytes_per_scenario`, from
  :data:`tuning.checkpointing.STEP_CARRY_BYTES`).
"""

from __future__ import annotations

import math
import os
from typing import TYPE_CHECKING

from tuning import methods
from tuning.errors import UserError

if TYPE_CHECKING:
    from tuning.schema import Config

#: Seeds are whole numbers in ``0 <= seed < SEED_LIMIT``: the held-out batch of ``tune`` uses
#: ``seed + 1`` and CMA-ES ``seed + 1``, which then stay below 2^31 (a signed 32-bit integer,
#: what every random-number generator used here takes).
SEED_LIMIT = 2**31 - 1
#: The most steps of one rollout. ``dobjax reproduce`` also runs a quarter of the step (4x the
#: steps) and ``dobjax tune`` evaluates the tuned gains at a quarter of the step, so for them
#: ``horizon / dt`` is at most a quarter of it. The fuzz test found ``reproduce --horizon 200
#: --no-step-check`` (4e6 steps of the adaptive loop's full trajectory) running past 300 s on
#: the project's 2-core machine; 10^6 steps finish in about a minute.
MAX_STEPS = 10**6
#: The most scenarios of a batch, a population or an evaluation (the sizes' own bound; their
#: memory is checked as well).
MAX_COUNT = 10**9
TRAJECTORY_BYTES_PER_STEP = 1024
SCENARIO_BYTES = 4096
#: Host memory per scenario and gain set that ``evaluate`` keeps for the statistics (33 B, and
#: the sampled parameters of the influence sample), rounded up.
EVALUATE_HOST_BYTES = 64
#: Of the memory available, what a run may plan to use.
MEMORY_FRACTION = 0.8


class SizeError(UserError, ValueError):
    """A size beyond what the run can do on this machine; the message says size, estimate and
    limit."""


def available_bytes() -> int:
    """Memory available to a new allocation: ``MemAvailable`` of ``/proc/meminfo`` where there
    is one, else the physical memory."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return 2**63 - 1


def device_bytes() -> int | None:
    """The accelerator's memory limit (the first device's), if JAX reports one."""
    try:
        import jax

        d = jax.devices()[0]
        if d.platform == "cpu":
            return None
        stats = d.memory_stats() or {}
        return int(stats["bytes_limit"]) if "bytes_limit" in stats else None
    except Exception:  # no stats on this backend: the host check alone
        return None


def memory_limit() -> int:
    """What a run may plan to use: :data:`MEMORY_FRACTION` of the available host memory (or of
    the accelerator's, if smaller)."""
    limit = available_bytes()
    dev = device_bytes()
    if dev is not None:
        limit = min(limit, dev)
    return int(MEMORY_FRACTION * limit)


def mib(b: float) -> str:
    return f"{b / 2**20:.4g} MiB"


def check_memory(what: str, estimate: float, limit: int | None = None) -> None:
    limit = memory_limit() if limit is None else limit
    if estimate > limit:
        raise SizeError(
            f"{what} needs about {mib(estimate)}, more than the {mib(limit)} this machine has "
            f"free for it ({MEMORY_FRACTION:.0%} of the available memory)"
        )


def steps(horizon: float, dt: float) -> int:
    return round(horizon / dt)


def check_steps(what: str, n: int) -> None:
    if n > MAX_STEPS:
        raise SizeError(f"{what} is {n:.3g} steps per rollout, beyond the limit of {MAX_STEPS:g}")


def check_seed(v: int, what: str) -> None:
    if not 0 <= v < SEED_LIMIT:
        raise SizeError(f"{what} must be in 0 <= seed < 2**31 - 1 = {SEED_LIMIT}, got {v}")


def gradient_bytes_per_scenario(policy, n: int) -> float:
    """The carries a gradient through ``n`` steps keeps per scenario under a reverse-mode
    policy (:data:`dobjax.simulation.CHECKPOINTS`): every step's residuals (``False``, four RK4
    stages), one carry per step (``"steps"``), per block of 10 (``"blocks"``, with one block's
    residuals), or ``2 sqrt(n)`` (``True``, ``"segments"``)."""
    from dobjax import simulation
    from tuning.checkpointing import BLOCK_CARRY_BYTES, STEP_CARRY_BYTES

    if policy is False or policy == "none":
        return 4 * STEP_CARRY_BYTES * n
    if policy == "steps":
        return STEP_CARRY_BYTES * n
    if policy == "blocks":
        b = simulation.BLOCK_STEPS
        return BLOCK_CARRY_BYTES * math.ceil(n / b) + 4 * STEP_CARRY_BYTES * b
    return 2 * STEP_CARRY_BYTES * math.ceil(math.sqrt(n))


def tune_bytes(cfg: Config) -> float:
    """The memory ``dobjax tune`` plans for a validated config: the training and held-out
    batches, and per parallel point (L-BFGS's starts, CMA-ES's population) the batch's
    gradient carries (Adam, L-BFGS) or its forward rollouts (CMA-ES)."""
    from tuning.checkpointing import checkpoint_policy

    sim, t = cfg.simulation, cfg.training
    n = steps(sim.horizon, sim.dt)
    batch, heldout = t.batch, t.heldout_batch
    spec = methods.get(cfg.optimizer.method)
    points, _ = spec.parallel(cfg)
    base = (batch + heldout) * SCENARIO_BYTES
    if spec.forward_only:
        return base + points * batch * SCENARIO_BYTES
    policy = checkpoint_policy(sim.checkpoint, batch, sim.horizon, sim.dt)
    per = gradient_bytes_per_scenario(policy, n) + SCENARIO_BYTES
    return base + points * batch * per


def evaluate_bytes(cfg: Config, gain_sets: int) -> float:
    """The memory ``dobjax evaluate`` plans: one chunk's rollouts (the chunk as given, at most
    the scenarios; by default it fits ``memory_budget_mib``), the host's statistics of every
    scenario and gain set, and the full trajectory of the worst scenario of each."""
    e, sim = cfg.evaluation, cfg.simulation
    n = e.scenarios
    chunk = min(n, e.chunk) if e.chunk is not None else 0
    device = max(chunk * SCENARIO_BYTES, 0)
    host = n * gain_sets * EVALUATE_HOST_BYTES
    trajectories = 2 * steps(sim.horizon, sim.dt) * TRAJECTORY_BYTES_PER_STEP
    return device + host + trajectories


def check_counts(cfg: Config) -> None:
    """Batch, held-out batch, population, starts, scenarios and chunk within :data:`MAX_COUNT`
    (their memory is checked by :func:`check_tune` and :func:`check_evaluate`)."""
    for key, v in (
        ("training.batch", cfg.training.batch),
        ("training.heldout_batch", cfg.training.heldout_batch),
        ("cmaes.popsize", cfg.cmaes.popsize),
        ("lbfgs.starts", cfg.lbfgs.starts),
        ("evaluation.scenarios", cfg.evaluation.scenarios),
        ("evaluation.chunk", cfg.evaluation.chunk),
    ):
        if v is not None and v > MAX_COUNT:
            raise SizeError(f"config key '{key}' = {v:.3g} is beyond the limit of {MAX_COUNT:g}")


def check_tune(cfg: Config) -> None:
    """The step count and the memory of ``dobjax tune`` for a validated config."""
    sim = cfg.simulation
    n = steps(sim.horizon, sim.dt)
    check_steps(
        f"tune's held-out check at a quarter of the step, 4 x simulation.horizon / "
        f"simulation.dt = 4 x {sim.horizon:g} / {sim.dt:g},", 4 * n
    )  # fmt: skip
    t = cfg.training
    method = cfg.optimizer.method
    _, par = methods.get(method).parallel(cfg)
    check_memory(
        f"tune ({method}, batch {t.batch}, held-out {t.heldout_batch}{par}, {n} steps)",
        tune_bytes(cfg),
    )


def check_evaluate(cfg: Config, gain_sets: int) -> None:
    sim, e = cfg.simulation, cfg.evaluation
    n = steps(sim.horizon, sim.dt)
    check_steps(f"simulation.horizon / simulation.dt = {sim.horizon:g} / {sim.dt:g}", n)
    chunk = "" if e.chunk is None else f", chunk {e.chunk}"
    check_memory(
        f"evaluate ({e.scenarios} scenarios x {gain_sets} gain sets{chunk}, {n} steps)",
        evaluate_bytes(cfg, gain_sets),
    )


def check_reproduce(setups: dict, horizon: float, check_step: bool) -> None:
    """Every setup's steps (a quarter of its step too, with ``check_step``) and the memory of
    their full trajectories, kept together for the figures."""
    total = 0.0
    for name, s in setups.items():
        n = steps(horizon, s.dt) * (4 if check_step else 1)
        what = f"--horizon {horizon:g} for {name} (dt = {s.dt:g}" + (
            " / 4 for the step check)" if check_step else ")"
        )
        check_steps(what, n)
        total += steps(horizon, s.dt) * TRAJECTORY_BYTES_PER_STEP
    worst = max(steps(horizon, s.dt) for s in setups.values()) * (4 if check_step else 1)
    total += worst * TRAJECTORY_BYTES_PER_STEP
    check_memory(f"reproduce of {len(setups)} setups over {horizon:g} s", total)
