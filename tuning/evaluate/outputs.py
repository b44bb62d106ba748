"""The outputs of ``dobjax evaluate``: the per-scenario table, the comparison table, the figures.

:class:`TableWriter` streams ``scenarios.csv`` chunk by chunk to a temporary file renamed into
place at the end; :func:`comparison_table` is the markdown the command prints; :func:`figures`
draws the distribution, influence and worst-scenario figures (the worst scenarios re-simulated
in full).
"""

from __future__ import annotations

import csv
import math
import os
import tempfile
from pathlib import Path
from typing import Any

import jax
import numpy as np

from dobjax.metrics import compute_metrics
from tuning import io, plots
from tuning.evaluate.engine import AXES, CONTROLS, PER_AXIS, PER_INPUT, Engine, Results


def metric_columns(axes=AXES, controls=CONTROLS) -> list[str]:
    cols = []
    for k in PER_AXIS:
        names = controls if k in PER_INPUT else axes
        cols += [f"{k}_{a}" for a in names]
    return [*cols, "weighted_rms_error", "diverged", "diverged_at"]


def _fmt(v: float) -> str:
    return "" if not math.isfinite(v) else format(v, ".10g")


class TableWriter:
    """The per-scenario CSV, streamed to a temporary file and renamed into place by
    :meth:`commit` (so the folder never holds a partial table)."""

    def __init__(self, path: Path, axes=AXES, controls=CONTROLS):
        self.path = Path(path)
        self.axes, self.controls = tuple(axes), tuple(controls)
        fd, self.tmp = tempfile.mkstemp(
            dir=self.path.parent, prefix=f".{self.path.name}.", suffix=".tmp"
        )
        self.file = os.fdopen(fd, "w", newline="")
        self.writer = csv.writer(self.file)
        self.header = None

    def write(self, start: int, labels: list[str], params: dict, metrics: list[dict]) -> None:
        names = list(params)
        if self.header is None:
            self.header = [
                "gain_set", "scenario", *names, *metric_columns(self.axes, self.controls)
            ]  # fmt: skip
            self.writer.writerow(self.header)
        n = len(next(iter(params.values())))
        pcols = [[_fmt(float(x)) for x in params[k]] for k in names]
        for m in metrics:
            div = m["diverged"]
            mcols = []
            for k in PER_AXIS:
                for a in range(m[k].shape[1]):  # the plant's axes (inputs)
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


def _cell(v, digits=4):
    if v is None:
        return "n/a"
    if isinstance(v, list):
        return ", ".join("n/a" if x is None else f"{x:.{digits}g}" for x in v)
    return f"{v:.{digits}g}"


def _bound(b) -> str:
    """A failure bound's cell: ``<= 6.9e-05 (99.9%)``."""
    if b is None:
        return "n/a"
    return f"<= {b['upper']:.2g} ({100 * b['confidence']:.10g}%)"


def _input_labels(plant, names) -> tuple[list[str], list[str]]:
    """The inputs' names with their units (``u1 [N m]``) and with their rates' (``u1 [N m/s]``)
    as the plant's spec gives them; the names alone (``u1 [1/s]`` for the rates) for a plant
    this process does not know."""
    from tuning import plants
    from tuning.plantspec import input_labels

    bare = (list(names), input_labels([None] * len(names), "/s"))
    try:
        spec = plants.get(plant)
    except ValueError:
        return bare
    if len(spec.input_labels) != len(names):
        return bare
    return spec.input_labels, spec.rate_labels


def comparison_table(summary: dict[str, Any]) -> str:
    """Markdown: every gain set side by side (the divergences with the one-sided Clopper-Pearson
    bound on the probability of divergence, RMS error statistics per axis, ...)."""
    named = summary.get("axes", {"error": ["phi [rad]", "l [m]"], "control": ["u1", "u2"]})
    axes = ", ".join(named["error"])
    inputs, rates = _input_labels(summary.get("plant", "arm"), named["control"])
    controls = ", ".join(inputs)
    rows = [
        "| gain set | diverged | P(divergence) bound "
        f"| RMS error mean ({axes}) | p50 | p90 | p99 | max "
        f"| mean RMS control ({controls}) | mean control variation ({', '.join(rates)}) "
        f"| peak control ({controls}) | mean saturated fraction "
        "| most influential parameter (Spearman) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for label, s in summary["gain_sets"].items():
        r = s["rms_error"] or {}
        inf = s["influence"]
        who = "n/a" if inf["parameter"] is None else f"{inf['parameter']} ({inf['spearman']:+.2f})"
        rows.append(
            f"| {label} | {s['diverged']}/{s['n']} | {_bound(s.get('failure_bound'))}"
            f" | {_cell(r.get('mean'))} | {_cell(r.get('p50'))}"
            f" | {_cell(r.get('p90'))} | {_cell(r.get('p99'))} | {_cell(r.get('max'))}"
            f" | {_cell(s['rms_control']['mean'])} | {_cell(s['control_variation_per_s']['mean'])}"
            f" | {_cell(s.get('max_abs_control', {}).get('max'))}"
            f" | {_cell(s.get('saturated_fraction', {}).get('mean'))} | {who} |"
        )
    return "\n".join(rows)


def figures(out: Path, engine: Engine, sets, res: Results, doc) -> list[Path]:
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
    axes = tuple(doc["axes"]["error"])
    paths = [plots.rms_distribution_figure(out / "fig_rms_error.png", dist, axes)]
    if infl:
        paths.append(plots.influence_figure(out / "fig_influence.png", infl))
    paths.append(plots.worst_figure(out / "fig_worst.png", worst, axes))
    return paths


def _weighted(m, weights) -> float:
    # the Metrics of a trajectory; the weighted RMS is sqrt(sum w rms^2)
    return float(np.sqrt(np.sum(np.asarray(weights) * np.asarray(m.rms_error) ** 2)))
