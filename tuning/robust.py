"""Robust rounds (``training.worst_case_rounds``): tune, search the worst cases of the tuned gains,
add them to the training batch, tune again.

Round 0 is the plain tune of the config. After round ``r`` the ``training.worst_cases``
costliest scenarios of the training batch (the objective's per-scenario cost ``J`` under the
round's gains; a diverged scenario costs the divergence penalty and ranks first) are climbed to a
worst case of the distribution's box by the projected gradient ascent of
``dobjax evaluate --worst-case`` (:func:`tuning.worstcase.ascend`), and the worst cases found join
the training batch of round ``r + 1``, which starts from round ``r``'s gains. Every round keeps
the seed's batch and adds to it, so the last round is tuned on the batch and every worst case
found. The held-out batch and its report are those of a plain tune (the job's start against the
last round's gains); ``history.robust_rounds`` records, per round, the costs of the starts and
of the worst cases found and the held-out mean and worst case (mean RMS error, largest RMS error
and largest ``J``).

The rounds' own checkpoints sit beside ``out`` (``<out>.round<r>.json.ckpt.npz``): a
``--resume`` repeats finished rounds from them without a step, and :func:`tuning.tune.tune`
removes them when the job ends.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from dobjax import sampling
from tuning import config as cfglib
from tuning import worstcase
from tuning.objective import NoisyBatch, make_objective
from tuning.schema import Config


def round_path(out: Path, r: int, rounds: int) -> Path:
    """Where round ``r`` of ``rounds`` keeps its checkpoint: ``out`` for the last round."""
    out = Path(out)
    if r == rounds:
        return out
    return out.with_name(f"{out.stem}.round{r}{out.suffix or '.json'}")


def _concat(a, b):
    if b is None:
        return a
    return jax.tree.map(lambda x, y: jnp.concatenate([jnp.asarray(x), jnp.asarray(y)]), a, b)


def _row(batch, i: int):
    return jax.tree.map(lambda a: a[i], batch)


def worst_cases(cfg: Config, z, train, k: int) -> tuple[Any, dict[str, Any]]:
    """The ``k`` worst cases found from the costliest scenarios of ``train`` under the variables
    ``z`` (a batch like ``train``: scenarios, or a :class:`~tuning.objective.NoisyBatch`), and
    what the round records of the search."""
    dist = cfglib.distribution(cfg)
    objective = make_objective(cfg, dist)
    _, info = jax.jit(objective.batch_loss)(z, train)
    J = np.asarray(info.per_scenario, float)
    order = [int(i) for i in np.lexsort((np.arange(J.size), -J))[:k]]
    scenarios, noise = (train.scenarios, train.noise) if isinstance(train, NoisyBatch) else (
        train, None)  # fmt: skip
    gains = jax.tree.map(np.asarray, objective.param.to_gains(z))
    starts = [sampling.unit_of(dist, _row(scenarios, i)) for i in order]
    noises = None if noise is None else [_row(noise, i) for i in order]
    ascents = worstcase.ascend(worstcase.problem_of(cfg), [gains] * k, starts, noises)
    found = jax.vmap(lambda u: sampling.scenario_at(dist, u))(
        jax.tree.map(lambda *a: jnp.stack(a), *[a.u for a in ascents])
    )
    if noise is not None:
        found = NoisyBatch(found, jax.tree.map(lambda a: a[np.asarray(order)], noise))
    record = {
        "starts": order,
        "start_costs": [float(J[i]) for i in order],
        "found_costs": [a.cost for a in ascents],
        "found_diverged": [a.diverged for a in ascents],
    }
    return found, record


def heldout_worst(cfg: Config, z, heldout) -> dict[str, Any]:
    """The largest per-scenario cost ``J`` of the held-out batch under ``z`` (the penalty for a
    diverged scenario), and where it is."""
    dist = cfglib.distribution(cfg)
    objective = make_objective(cfg, dist)
    _, info = jax.jit(objective.batch_loss)(z, heldout)
    J = np.asarray(info.per_scenario, float)
    i = int(np.argmax(J))
    return {"worst_cost": float(J[i]), "worst_index": i, "mean_cost": float(np.mean(J))}


def tune_rounds(cfg: Config, *, tune_once, init_z, start_z, out: Path, resume: bool,
                progress, stop_after) -> dict[str, Any]:  # fmt: skip
    """The rounds of the module docstring; ``tune_once(cfg, init_z=, start_z=, out=, resume=,
    progress=, stop_after=, extra=)`` is one plain tune with ``extra`` training scenarios
    (:func:`tuning.tune._tune`) returning its document and its batches. Returns the last
    round's document with ``history.robust_rounds``, or ``{}`` if ``stop_after`` interrupted a
    round."""
    rounds, k = cfg.training.worst_case_rounds, cfg.training.worst_cases
    extra, z, rows, doc = None, init_z, [], {}
    for r in range(rounds + 1):
        doc, batches = tune_once(
            cfg, init_z=z, start_z=start_z, out=round_path(out, r, rounds), resume=resume,
            progress=progress, stop_after=stop_after, extra=extra,
        )  # fmt: skip
        if not doc:
            return {}
        train, heldout, z = batches
        tuned = doc["heldout"]["tuned"]
        row = {
            "round": r,
            "training_batch": int(jax.tree.leaves(train)[0].shape[0]),
            "final_cost": doc["history"].get("final_cost"),
            "heldout_rms_error": tuned["rms_error"],
            "heldout_max_rms_error": tuned["max_rms_error"],
            "heldout_diverged": tuned["diverged"],
            **heldout_worst(cfg, z, heldout),
        }
        if r < rounds:
            found, record = worst_cases(cfg, z, train, k)
            row.update(record)
            extra = _concat(extra, found) if extra is not None else found
        rows.append(row)
    doc["history"]["robust_rounds"] = rows
    return doc
