"""The tuners side by side: ``dobjax tune`` with each method, controller and seed, one table.

``python -m tuning.compare run`` runs ``dobjax tune`` once per controller, method and seed, each
as a fresh process with an empty compilation cache (what a first run costs a user), keeps the
gain-set files in a work folder (a file that exists is not run again, so an interrupted batch
goes on where it stopped), and writes a summary: per run the final training cost, the held-out
mean RMS error (64 scenarios of seed + 1), the command's wall time, the optimisation's wall time
and compile time, the rollouts, and the training cost against wall time.

``python -m tuning.compare report SUMMARY`` prints the table (medians over the seeds) and draws
the training cost against wall time of the three methods (``--figure``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from tuning import io, methods, registry

#: The controllers, in the registry's order.
CONTROLLERS = registry.NAMES


def methods_for(cfg=None) -> tuple[str, ...]:
    """The methods (:mod:`tuning.methods`) that take a config (the default one by default): the
    epigraph only the worst-case aggregate."""
    from tuning import config

    cfg = config.load() if cfg is None else cfg
    return tuple(n for n, spec in methods.SPECS.items() if spec.check(cfg) is None)


METHODS = methods_for()


def run_one(work: Path, controller: str, method: str, seed: int, extra: list[str], label: str):
    """One ``dobjax tune`` in a fresh process and an empty cache; returns its record."""
    out = work / f"{label}.json"
    meta = work / f"{label}.run.json"
    if not (out.exists() and meta.exists()):
        with tempfile.TemporaryDirectory() as cache:
            env = {**os.environ, "DOBJAX_CACHE_DIR": cache}
            argv = [sys.executable, "-m", "tuning.cli", "tune", "--controller", controller,
                    "--method", method, "--seed", str(seed), "--out", str(out), *extra]  # fmt: skip
            t0 = time.perf_counter()
            proc = subprocess.run(argv, env=env, capture_output=True, text=True)
            wall = time.perf_counter() - t0
        if proc.returncode:
            raise SystemExit(f"{' '.join(argv)} failed:\n{proc.stderr[-2000:]}")
        meta.write_text(json.dumps({"command_s": wall, "argv": argv[3:]}))
    doc = json.loads(out.read_text())
    h = doc["history"]
    rows = h["per_step"]
    # the best cost so far; a rejected step's cost (null, or NaN in files of older versions) is
    # no candidate, and inf until a first valid one
    costs = [np.inf if r["cost"] is None else r["cost"] for r in rows]
    best = np.fmin.accumulate(np.where(np.isnan(costs), np.inf, costs)) if costs else np.array([])
    return {
        "label": label,
        "controller": controller,
        "method": method,
        "seed": seed,
        "args": extra,
        "command_s": json.loads(meta.read_text())["command_s"],
        "optimise_s": h["wall_s"],
        "compile_s": h.get("compile_s"),
        "final_cost": h["final_cost"],
        "rollouts": h["rollouts"],
        "evaluations": h.get("evaluations", len(rows)),
        "reason": h.get("reason"),
        "heldout_rms_error": doc["heldout"]["tuned"]["rms_error"],
        "heldout_diverged": doc["heldout"]["tuned"]["diverged"],
        "start_rms_error": doc["heldout"]["start"]["rms_error"],
        "curve": {"wall_s": [r["wall_s"] for r in rows], "cost": best.tolist()},
    }


def time_to_reach(record: dict, cost: float) -> float | None:
    """The optimisation wall time at which ``record``'s best cost first reached ``cost``."""
    for t, c in zip(record["curve"]["wall_s"], record["curve"]["cost"], strict=True):
        if c <= cost:
            return t
    return None


def cmd_run(args) -> int:
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    records = []
    for controller in args.controllers:
        for seed in args.seeds:
            for method in args.methods:
                label = f"{controller}-{method}-s{seed}" + (f"-{args.tag}" if args.tag else "")
                print(f"  {label} ...", file=sys.stderr, flush=True)
                records.append(run_one(work, controller, method, seed, args.extra, label))
    out = Path(args.out)
    old = json.loads(out.read_text())["runs"] if out.exists() else []
    keep = {r["label"] for r in records}
    doc = {"runs": [r for r in old if r["label"] not in keep] + records}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(io.dumps_strict(doc, indent=1) + "\n")
    print(f"wrote {out}")
    return 0


def _median(values):
    v = [x for x in values if x is not None]
    return float(np.median(v)) if v else None


def table(runs: list[dict]) -> str:
    """Medians over the seeds, per controller and method (the plain runs, without extra
    arguments), with each method's wins against the others."""
    lines = [
        "| controller | method | seeds | final training cost | held-out RMS error [phi, l] "
        "| held-out diverged | optimisation [s] | compile [s] | command [s] | rollouts |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for controller in CONTROLLERS:
        for method in METHODS:
            rs = [r for r in runs if r["controller"] == controller and r["method"] == method
                  and not r["args"]]  # fmt: skip
            if not rs:
                continue
            err = np.median([r["heldout_rms_error"] for r in rs], axis=0)
            cost = _median([r["final_cost"] for r in rs])
            lines.append(
                f"| {controller} | {method} | {len(rs)} | {cost:.3g} "
                f"| {err[0]:.3g}, {err[1]:.3g} | {sum(r['heldout_diverged'] for r in rs)} "
                f"| {_median([r['optimise_s'] for r in rs]):.1f} "
                f"| {_median([r['compile_s'] for r in rs]):.1f} "
                f"| {_median([r['command_s'] for r in rs]):.1f} "
                f"| {_median([r['rollouts'] for r in rs]):.0f} |"
            )
    return "\n".join(lines)


def figure(runs: list[dict], path: Path, controller: str = "dob") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2))
    colours = {m: f"C{i}" for i, m in enumerate(methods.NAMES)}
    for method in METHODS:
        rs = [r for r in runs if r["controller"] == controller and r["method"] == method
              and not r["args"]]  # fmt: skip
        for i, r in enumerate(rs):
            ax.plot(r["curve"]["wall_s"], r["curve"]["cost"], color=colours[method], lw=1.2,
                    alpha=0.8, label=f"{method} (seeds {rs[0]['seed']}..{rs[-1]['seed']})"
                    if i == 0 else None)  # fmt: skip
    ax.set_yscale("log")
    ax.set_xlabel("optimisation wall time after compile [s]")
    ax.set_ylabel("best training cost [m$^2$]")
    ax.set_title(f"{controller}: training cost against wall time, default config")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def cmd_report(args) -> int:
    runs = json.loads(Path(args.summary).read_text())["runs"]
    print(table(runs))
    if args.figure:
        figure(runs, Path(args.figure))
        print(f"wrote {args.figure}")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="dobjax compare", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run dobjax tune per controller, method and seed")
    r.add_argument("--controllers", nargs="+", default=list(CONTROLLERS), choices=CONTROLLERS)
    r.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    r.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    r.add_argument("--work", default="out/compare", help="gain-set files (default out/compare)")
    r.add_argument("--out", default="results/compare.json", help="the summary")
    r.add_argument("--tag", default="", help="a suffix of the run labels (with --extra)")
    r.add_argument("--extra", nargs=argparse.REMAINDER, default=[],
                   help="further arguments of dobjax tune (last)")  # fmt: skip
    r.set_defaults(func=cmd_run)
    t = sub.add_parser("report", help="the table and the figure of a summary")
    t.add_argument("summary")
    t.add_argument("--figure", default=None, help="PNG of cost against wall time (the DOB)")
    t.set_defaults(func=cmd_report)
    args = p.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
