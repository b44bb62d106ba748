"""The markdown tables of a bench document (what ``dobjax bench`` prints).

``python -m tuning.bench.report FILE`` prints them again from a saved document (``out/bench.json``
or a file of ``results/``).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any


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
        "(e) `simulate(..., record=SaveFinal())`: the closed loop integrated to the horizon, the"
        " work the baselines do; the summary (`SaveSummary`) also takes the control's time"
        " derivative and every metric at every step, and the f32 column is the summary too."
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
    lines += plants_table(doc.get("plants"))
    lines += cold_tune_line(doc.get("cold_tune"))
    return "\n".join(lines)


def plants_table(rows: list[dict] | None) -> list[str]:
    """The per-plant rows (workers' ``plants``: the arm beside a URDF robot), or none for a
    document without them (one written before they were measured)."""
    if not rows:
        return []
    out = [
        "",
        "Per plant (the config's loop and start gains on a batch of its distribution):",
        "",
        "| plant | joints | batch | horizon [s] | forward [scenario-steps/s] | value_and_grad "
        "[scenario-steps/s] | grad / cost | compile forward / grad [s] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        out.append(
            f"| {r['plant']} | {r['dof']} | {r['batch']} | {r['horizon_s']:g} | "
            f"{_fmt_rate(r['forward_scenario_steps_per_s'])} | "
            f"{_fmt_rate(r['grad_scenario_steps_per_s'])} | {r['grad_ratio']:.3g} | "
            f"{r['forward_compile_s']:.3g} / {r['grad_compile_s']:.3g} |"
        )
    return out


def cold_tune_line(row: dict | None) -> list[str]:
    """The cold tune's line (``cold_tune``), or none where it was not run."""
    if not row:
        return []
    return [
        "",
        f"`dobjax tune --config {row['config']}` cold ({row['dof']} joints, {row['method']}, "
        f"{row['iterations']} iterations, empty cache): {row['wall_s']:.1f} s wall; held-out "
        f"RMS error cut {row['min_rms_error_cut']:.3g}x or more on every joint, "
        f"{row['diverged']}/{row['heldout_n']} diverged.",
    ]


if __name__ == "__main__":
    for path in sys.argv[1:]:
        print(table(json.loads(Path(path).read_text())))
