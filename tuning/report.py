"""Tables from gain-set files: ``python -m tuning.report FILE [FILE ...]``.

Prints, for every file, the held-out metrics of its starting (paper) gains and of its tuned
gains, and, for the optimisation itself, the final training cost against rollouts and wall time.
Files tuned with the same seed share one held-out batch, so their rows compare directly.
"""

from __future__ import annotations

import json
import sys

from tuning import gainset


def _fmt(v, digits=4):
    return "n/a" if v is None else ", ".join(f"{x:.{digits}g}" for x in v)


def heldout_table(docs: list[tuple[str, dict]]) -> str:
    rows = [
        "| controller | gains | mean RMS error [phi rad, l m] | RMS control [u1 N m, u2 N] "
        "| control variation [u1 N m/s, u2 N/s] | diverged |",
        "|---|---|---|---|---|---|",
    ]
    seen = set()  # each controller's paper row once (files of one controller share the start)
    for _, d in docs:
        h = d["heldout"]
        method = d["config"]["optimizer"]["method"]
        start = (d["controller"], json.dumps(h["start"], sort_keys=True))
        labelled = [(f"tuned ({method})", h["tuned"])]
        if start not in seen:
            seen.add(start)
            labelled.insert(0, ("paper", h["start"]))
        for label, m in labelled:
            rows.append(
                f"| {d['controller']} | {label} | {_fmt(m['rms_error'])} | {_fmt(m['rms_control'])}"
                f" | {_fmt(m['control_variation_per_s'])} | {m['diverged']}/{m['n']} |"
            )
    return "\n".join(rows)


def optimisation_table(docs: list[tuple[str, dict]]) -> str:
    rows = [
        "| file | controller | method | rollouts | wall time [s] | initial cost | final cost "
        "| held-out RMS change at dt/4 |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for path, d in docs:
        hist = d["history"]
        per = hist.get("per_step") or []
        first = hist.get("initial_cost")
        if first is None:  # CMA-ES: the best cost of its first generation
            first = next((r["cost"] for r in per if r.get("valid", True) and "cost" in r), None)
        change = d["heldout"]["rms_error_change_at_quarter_step"]
        rows.append(
            f"| {path} | {d['controller']} | {hist['method']} | {hist['rollouts']} "
            f"| {hist['wall_s']:.0f} | {first if first is None else f'{first:.4g}'} "
            f"| {hist['final_cost']:.4g} | {'n/a' if change is None else f'{100 * change:.2g}%'} |"
        )
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    paths = sys.argv[1:] if argv is None else argv
    if not paths:
        print("usage: python -m tuning.report FILE [FILE ...]", file=sys.stderr)
        return 2
    try:
        docs = [(p, gainset.read(p)[3]) for p in paths]
    except gainset.GainSetError as e:
        print(f"tuning.report: error: {e}", file=sys.stderr)
        return 2
    print(heldout_table(docs))
    print()
    print(optimisation_table(docs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
