"""``dobjax evaluate``: batched robustness evaluation of gain sets over a scenario distribution.

Every gain set (gain-set files of ``dobjax tune``, and by default the paper's gains of the same
controller) is simulated on the same ``N`` scenarios of the config's ``"distribution"`` (plant
parameters, disturbance amplitudes, frequencies, phases and bias, initial offsets) with the
optional measurement noise of ``"evaluation.measurement_noise"``. Scenario ``i`` is drawn from
``fold_in(key, i)`` alone (:func:`dobjax.sampling.sample_scenarios_at`), so it is the same
whatever ``N``, the chunk size or the number of devices.

Execution. The batch runs in chunks of a fixed size, one ``jax.vmap`` of
:func:`dobjax.simulate` per chunk, so memory is bounded whatever ``N`` is. The
chunk axis is sharded over every device (the one-axis mesh of :mod:`tuning.sharding`, of
``jax.devices()``); the scenarios are drawn on the devices, inside the sharded program. The last
chunk is padded to the chunk size (a multiple of the device count) with further scenario
indices, whose results are dropped. The rollout is compiled once (ahead of time, for the chunk's
shapes) and reused for every chunk and every gain set: the gains are arguments, not constants.
By default the chunk is the smallest of: ``ceil(N / 16)`` (so the progress bar moves), at least
256 scenarios per device (so each step's vectorised work amortises its overhead), and what the
compiled program's own ``memory_analysis()`` says fits in ``memory_budget_mib`` per device (the
chunk is shrunk and recompiled if it does not). ``--chunk`` overrides it.

Host memory holds one chunk's results and, for the exact percentiles of the summary, 33 bytes
per scenario and gain set (per-axis RMS errors, weighted RMS error, divergence flag and time);
the per-scenario table is streamed to disk chunk by chunk (and renamed into place at the end),
and the influence analysis uses the first 100,000 scenarios (an i.i.d. sample of the rest).

Multi-host: call ``jax.distributed.initialize(...)`` in every process before
``tuning.cli.main(["evaluate", ...])`` (docs/evaluation.md has the launcher). ``jax.devices()``
then lists the devices of every process, the mesh spans them, each process draws and simulates
the scenarios of its own devices' shards, and the results are gathered with
``jax.experimental.multihost_utils.process_allgather``; only process 0 writes files.
``tests/test_multihost.py`` runs two such processes on one machine (CPU, a localhost
coordinator) and checks their summary against one process's; ``tests/test_evaluate.py`` checks
one device against two forced CPU devices (``XLA_FLAGS=--xla_force_host_platform_device_count=2``).

This package is the job (gain sets in, the summary document out); the work is in
:mod:`~tuning.evaluate.engine` (the compiled, sharded chunks), :mod:`~tuning.evaluate.statistics`
and :mod:`~tuning.evaluate.outputs` (the table, the printed comparison, the figures).

Diverged scenarios (``dobjax.simulation``: non-finite state, or arm length out of range) are
counted and listed; they have no metrics (empty cells in the table) and are left out of every
statistic, which are therefore never NaN (``null`` when every scenario diverged).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from tuning import gainset, io, plants, registry
from tuning.evaluate.engine import (
    INFLUENCE_SAMPLE,
    PER_AXIS,
    Engine,
    GainSet,
    Results,
    chunk_for,
    default_chunk,
    parameter_columns,
    run,
)
from tuning.evaluate.outputs import TableWriter, comparison_table, figures, metric_columns
from tuning.evaluate.statistics import (
    bound_in_words,
    clopper_pearson_upper,
    failure_bound,
    influence,
    spearman,
    summarise,
    worst_index,
)
from tuning.problem import Problem
from tuning.schema import Config

__all__ = [
    "PER_AXIS",
    "Engine",
    "GainSet",
    "Results",
    "TableWriter",
    "bound_in_words",
    "chunk_for",
    "clopper_pearson_upper",
    "comparison_table",
    "default_chunk",
    "evaluate",
    "failure_bound",
    "infer_controller",
    "infer_plant",
    "influence",
    "load_gain_sets",
    "make_engine",
    "metric_columns",
    "parameter_columns",
    "run",
    "spearman",
    "summarise",
    "worst_index",
]

FORMAT = "dobjax-evaluation/1"
#: The files :func:`evaluate` writes into its folder.
OUTPUT_NAMES = ("scenarios.csv", "summary.json", "fig_rms_error.png", "fig_influence.png",
                "fig_worst.png", "worst_case.json", "fig_worst_case.png")  # fmt: skip


def infer_controller(paths: list[str]) -> str:
    """The controller of the first gain file (raises a one-line GainSetError)."""
    return gainset.read(paths[0])[0]


def infer_plant(paths: list[str]) -> str:
    """The plant of the first gain file (the arm for a file that names none)."""
    return gainset.read(paths[0])[3].get("plant", "arm")


def load_gain_sets(
    paths: list[str], controller: str, *, include_paper: bool, plant: str = "arm"
) -> list[GainSet]:
    """Reads every gain file (each must be for ``controller`` on ``plant``), the paper's gains
    (the tuner's default start, on another plant) first."""
    sets = []
    if include_paper:
        sets.append(GainSet("paper", "paper", registry.paper_gains(controller, plant)))
    for p in paths:
        _, _, gains, _ = gainset.read(p, expect_controller=controller, expect_plant=plant)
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


def make_engine(cfg: Config, *, devices=None) -> Engine:
    """The :class:`Engine` of a validated config (of its :class:`~tuning.problem.Problem`)."""
    return Engine(Problem.of(cfg), devices=devices)


def evaluate(
    cfg: Config,
    sets: list[GainSet],
    out: Path | None,
    *,
    devices=None,
    progress=None,
    plots: bool = True,
    engine: Engine | None = None,
    worst_case: int | None = None,
) -> dict[str, Any]:
    """The whole job for a validated config: runs, and writes into ``out`` (if given)
    ``scenarios.csv``, ``summary.json`` and the figures. Returns the summary document.

    ``engine`` (default: :func:`make_engine` of the config) may be passed to reuse its compiled
    programs. ``worst_case`` K: also search for each gain set's worst case from its K costliest
    scenarios (:mod:`tuning.worstcase`), writing ``worst_case.json`` and ``fig_worst_case.png``;
    the returned document then holds it as ``"worst_case"`` (``summary.json`` does not).
    """
    e = cfg.evaluation
    if worst_case is not None and not (
        isinstance(worst_case, int) and 1 <= worst_case <= e.scenarios
    ):
        raise ValueError(
            f"worst_case must be between 1 and the {e.scenarios} scenarios, got {worst_case!r}"
        )
    engine = make_engine(cfg, devices=devices) if engine is None else engine
    writes = out is not None and jax.process_index() == 0
    table = (
        TableWriter(Path(out) / "scenarios.csv", engine.axes, engine.controls) if writes else None
    )
    before = set(Path(out).iterdir()) if writes else set()
    try:
        res = run(
            engine, sets, e.scenarios, chunk=e.chunk, budget_mib=e.memory_budget_mib,
            table=table, progress=progress,
        )  # fmt: skip
        doc = _document(cfg, engine, sets, res)
        wc = None
        if worst_case is not None:
            from tuning import worstcase

            wc, wc_rows = worstcase.search(cfg, engine, sets, res, worst_case)
        if not writes:
            return doc if wc is None else {**doc, "worst_case": wc}
        out = Path(out)
        written = figures(out, engine, sets, res, doc) if plots else []
        if wc is not None:
            written += worstcase.write(out, wc, wc_rows, engine.problem, plot=plots)
        summary = io.dumps_strict(doc, indent=2) + "\n"
        written.append(io.write_text_atomic(out / "summary.json", summary))
        written.insert(0, table.commit())  # the table last: no partial output if interrupted
    except BaseException:
        if table is not None:
            table.abort()
            # what this run wrote (a figure or two before the error): an error leaves nothing
            for p in set(Path(out).iterdir()) - before:
                if p.is_file() and p.name in OUTPUT_NAMES:
                    p.unlink(missing_ok=True)
        raise
    doc["written"] = [str(p) for p in written]
    if wc is not None:
        doc["worst_case"] = wc
    return doc


def _axis_labels(engine: Engine) -> list[str]:
    """Each axis with its unit, as the plant's spec gives them (``"phi [rad]"``)."""
    return plants.get(engine.plant_name).axis_labels


def _document(cfg: Config, engine: Engine, sets, res: Results) -> dict[str, Any]:
    c = cfg.to_dict()  # the values as the config wrote them
    e, sim = c["evaluation"], c["simulation"]
    return {
        "format": FORMAT,
        "controller": c["controller"],
        "plant": c["plant"],
        "scenarios": e["scenarios"],
        "seed": e["seed"],
        "horizon": sim["horizon"],
        "dt": sim["dt"],
        "measurement_noise": engine.noise is not None,
        "control_period": sim["control_period"],
        "control_delay": sim["control_delay"],
        "actuator_limit": c["actuator"]["limit"],
        "axes": {"error": _axis_labels(engine), "control": list(engine.controls)},
        "execution": {
            "devices": [str(d) for d in engine.devices],
            "processes": jax.process_count(),
            "chunk": res.chunk,
            "chunks": res.n_chunks,
            "compiled_bytes_per_device": res.memory_bytes,
            "wall_s": res.wall_s,
        },
        "influence_sample": min(e["scenarios"], INFLUENCE_SAMPLE),
        "gain_sets": summarise(res, sets, cfg.evaluation.confidence, cfg.evaluation.seed),
        "config": c,
        "versions": gainset.versions(),
    }
