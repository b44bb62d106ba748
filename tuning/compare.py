"""The tuners side by side: ``dobjax tune`` with each method, controller and seed, one table.

``python -m tuning.compare run`` runs ``dobjax tune`` once per controller, method and seed, each
as a fresh process with an empty compilation cache (what a first run costs a user), keeps the
gain-set files in a work folder (a file that exists is not run again, so an interrupted batch
goes on where it stopped), and writes a summary: per run the final training cost, the held-out
mean RMS error (64 scenarios of seed + 1), the command's wall time, the optimisation's wall time
and compile time, the rollouts, and the training cost against wall time.

``python -m tuning.compare report SUMMARY`` prints the table (medians over the seeds) and draws
the training cost against wall time of the three methods (``--figure``).

Bad input is one line (``dobjax compare: error: ...``, exit code 2) with nothing written, found
before the first tune: the ``--extra`` arguments are parsed by ``dobjax tune``'s own parser (and
may not set what each run sets: ``--controller``, ``--method``, ``--seed``, ``--out``), each
run's config is loaded and its ``--init`` file read, ``--out`` and ``--work`` are checked
writable, and a summary (an existing ``--out``, or ``report``'s file) must be one this module
wrote. A tune that fails anyway is reported in one line naming the run and its last line.
"""

from __future__ import annotations

import argparse
import contextlib
import io as _io
import json
import math
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from tuning import errors, io, methods, registry
from tuning.errors import UsageError, UserError

PROG = "dobjax compare"

#: The controllers, in the registry's order.
CONTROLLERS = registry.NAMES


def methods_for(cfg=None) -> tuple[str, ...]:
    """The methods (:mod:`tuning.methods`) that take a config (the default one by default): the
    epigraph only the worst-case aggregate."""
    from tuning import config

    cfg = config.load() if cfg is None else cfg
    return tuple(n for n, spec in methods.SPECS.items() if spec.check(cfg) is None)


METHODS = methods_for()


class RunError(UserError):
    """A run's ``dobjax tune`` ended with an error: ``code`` is its exit status (2: the user's
    input, which :func:`main` passes on; anything else is exit 1)."""

    def __init__(self, message: str, code: int):
        super().__init__(message)
        self.code = code
        self.exit_code = 2 if code == 2 else 1


def run_one(work: Path, controller: str, method: str, seed: int, extra: list[str], label: str):
    """One ``dobjax tune`` in a fresh process and an empty cache; returns its record."""
    out, meta = run_files(work, label)
    if not (out.exists() and meta.exists()):
        with tempfile.TemporaryDirectory() as cache:
            env = {**os.environ, "DOBJAX_CACHE_DIR": cache}
            argv = [sys.executable, "-m", "tuning.cli", "tune", *tune_args(controller, method,
                    seed, out), *extra]  # fmt: skip
            t0 = time.perf_counter()
            proc = subprocess.run(argv, env=env, capture_output=True, text=True)
            wall = time.perf_counter() - t0
        if proc.returncode:
            last = (proc.stderr.strip().splitlines() or ["no error output"])[-1]
            raise RunError(
                f"run {label} failed (dobjax tune exit status {proc.returncode}): {last}",
                proc.returncode,
            )
        io.write_text_atomic(meta, json.dumps({"command_s": wall, "argv": argv[3:]}))
    return record_of(out, meta, controller, method, seed, extra, label)


def run_files(work: Path, label: str) -> tuple[Path, Path]:
    """A run's gain-set file and its record of the command's wall time."""
    return work / f"{label}.json", work / f"{label}.run.json"


def tune_args(controller: str, method: str, seed: int, out) -> list[str]:
    """The arguments of ``dobjax tune`` that each run sets."""
    return ["--controller", controller, "--method", method, "--seed", str(seed), "--out", str(out)]


def record_of(out: Path, meta: Path, controller, method, seed, extra, label) -> dict:
    """The summary's record of a finished run, from its gain-set file and its ``.run.json``;
    a file that is not what a run wrote is one line naming it."""
    doc = io.read_json(out, f"run {label}: gain file")
    command = io.read_json(meta, f"run {label}: record")
    try:
        h = doc["history"]
        rows = h["per_step"]
        # the best cost so far; a rejected step's cost (null, or NaN in files of older
        # versions) is no candidate, and inf until a first valid one
        costs = [np.inf if r["cost"] is None else r["cost"] for r in rows]
        best = np.fmin.accumulate(np.where(np.isnan(costs), np.inf, costs)) if costs else []
        return {
            "label": label,
            "controller": controller,
            "method": method,
            "seed": seed,
            "args": extra,
            "command_s": command["command_s"],
            "optimise_s": h["wall_s"],
            "compile_s": h.get("compile_s"),
            "final_cost": h["final_cost"],
            "rollouts": h["rollouts"],
            "evaluations": h.get("evaluations", len(rows)),
            "reason": h.get("reason"),
            "heldout_rms_error": doc["heldout"]["tuned"]["rms_error"],
            "heldout_diverged": doc["heldout"]["tuned"]["diverged"],
            "start_rms_error": doc["heldout"]["start"]["rms_error"],
            "curve": {"wall_s": [r["wall_s"] for r in rows], "cost": list(map(float, best))},
        }
    except (KeyError, TypeError, ValueError) as e:
        what = f"no {e.args[0]!r}" if isinstance(e, KeyError) else "an entry of the wrong type"
        raise UsageError(
            f"run {label}: {str(out)!r} or {str(meta)!r} is not what dobjax tune wrote ({what}): "
            "remove both to run it again"
        ) from None


def time_to_reach(record: dict, cost: float) -> float | None:
    """The optimisation wall time at which ``record``'s best cost first reached ``cost``."""
    for t, c in zip(record["curve"]["wall_s"], record["curve"]["cost"], strict=True):
        if c is not None and c <= cost:  # null: no valid cost yet (inf, written strict)
            return t
    return None


def cmd_run(args) -> int:
    runs = planned_runs(args)  # every input checked before the first tune
    out = io.check_out_file(args.out)
    old = check_summary(io.read_json(out, "summary"), out) if out.exists() else []
    work = io.check_out_folder(args.work, "--work")
    for label, controller, method, seed in runs:  # the files an interrupted batch left
        f, meta = run_files(work, label)
        if f.exists() and meta.exists():
            record_of(f, meta, controller, method, seed, args.extra, label)
    made = io.missing_folders(work)
    records = []
    try:
        work.mkdir(parents=True, exist_ok=True)
        for label, controller, method, seed in runs:
            print(f"  {label} ...", file=sys.stderr, flush=True)
            records.append(run_one(work, controller, method, seed, args.extra, label))
    except BaseException:
        io.remove_empty_folders(made)  # the work folder, if no run finished in it
        raise
    keep = {r["label"] for r in records}
    doc = {"runs": [r for r in old if r["label"] not in keep] + records}
    io.write_text_atomic(out, io.dumps_strict(doc, indent=1) + "\n")
    print(f"wrote {out}")
    return 0


def planned_runs(args) -> list[tuple[str, str, str, int]]:
    """``(label, controller, method, seed)`` of every run, after checking the arguments: the
    seeds, the tag, and the ``--extra`` arguments as ``dobjax tune`` takes them, with each run's
    config and ``--init`` file (:func:`check_extra`)."""
    from tuning import limits

    for seed in args.seeds:
        limits.check_seed(seed, "--seeds")
    if args.tag and not re.fullmatch(r"[A-Za-z0-9._-]+", args.tag):
        raise UsageError(f"--tag must be letters, digits, '.', '_' or '-' (a file name), got "
                         f"{args.tag!r}")  # fmt: skip
    if args.tag in (".", ".."):
        raise UsageError(f"--tag must be a name, got {args.tag!r}")
    check_extra(args.extra, args.controllers, args.methods)
    runs = []
    for controller in args.controllers:
        for seed in args.seeds:
            for method in args.methods:
                label = f"{controller}-{method}-s{seed}" + (f"-{args.tag}" if args.tag else "")
                runs.append((label, controller, method, seed))
    return runs


#: The arguments of ``dobjax tune`` each run sets, by the parser's name of them.
SET_PER_RUN = {"controller": "--controller", "method": "--method", "seed": "--seed",
               "out": "--out"}  # fmt: skip


def check_extra(extra: list[str], controllers, methods_) -> None:
    """That ``extra`` are arguments ``dobjax tune`` takes after those of each run (parsed by its
    own parser), that they set none of those (:data:`SET_PER_RUN`), and that each run's config
    (the ``--config`` of ``extra`` with its controller, method and ``--plant``) loads and its
    ``--init`` file is one for that controller and plant. Raises :class:`UsageError`."""
    from tuning import config, gainset

    base = tune_args(controllers[0], methods_[0], 0, "x.json")
    plain, ns = _parse_tune(base), _parse_tune(base + list(extra))
    for key, flag in SET_PER_RUN.items():
        if getattr(ns, key) != getattr(plain, key) or any(
            a == flag or a.startswith(flag + "=") for a in extra
        ):
            raise UsageError(f"--extra must not set {flag}: {PROG} sets it for each run")
    if ns.resume:
        raise UsageError(f"--extra must not set --resume: {PROG} runs each tune from the start")
    for controller in controllers:
        for method in methods_:
            over: dict = {"controller": controller, "optimizer": {"method": method}}
            if ns.plant is not None:
                over["plant"] = ns.plant
            try:
                cfg = config.load(ns.config, over)
                if ns.init is not None:
                    gainset.read(ns.init, expect_controller=controller, expect_plant=cfg.plant)
            except UserError as e:
                raise UsageError(f"--extra, run of {controller} with {method}: {e}") from None


def _parse_tune(argv: list[str]):
    """``dobjax tune``'s parse of ``argv`` (its error as a :class:`UsageError`)."""
    from tuning import cli

    err, out = _io.StringIO(), _io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
            return cli.build_parser().parse_args(["tune", *argv])
    except SystemExit as e:
        if e.code == 0:  # --help
            raise UsageError("--extra must not ask for help: see dobjax tune --help") from None
        msg = " ".join(err.getvalue().split())
        msg = re.sub(r"^dobjax( tune)?: error: ", "", msg)
        msg = re.sub(r" \(see dobjax( tune)? --help\)$", "", msg)
        raise UsageError(f"--extra is not what dobjax tune takes: {msg}") from None


def _is_number(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _numbers(v, null_items: bool = False) -> bool:
    return isinstance(v, list) and all(_is_number(x) or (null_items and x is None) for x in v)


#: What :func:`table`, :func:`figure` and :func:`time_to_reach` read of a record: the key, the
#: check of its value and what the check asks for.
RECORD_FIELDS = (
    ("label", lambda v: isinstance(v, str), "a string"),
    ("controller", lambda v: isinstance(v, str), "a string"),
    ("method", lambda v: isinstance(v, str), "a string"),
    ("seed", lambda v: isinstance(v, int) and not isinstance(v, bool), "an integer"),
    ("args", lambda v: isinstance(v, list) and all(isinstance(a, str) for a in v),
     "a list of strings"),
    ("final_cost", lambda v: v is None or _is_number(v), "a number or null"),
    ("heldout_rms_error", lambda v: v is None or _numbers(v), "null or a list of numbers"),
    ("heldout_diverged", lambda v: isinstance(v, int) and not isinstance(v, bool),
     "an integer"),
    ("optimise_s", lambda v: v is None or _is_number(v), "a number or null"),
    ("compile_s", lambda v: v is None or _is_number(v), "a number or null"),
    ("command_s", lambda v: v is None or _is_number(v), "a number or null"),
    ("rollouts", lambda v: v is None or _is_number(v), "a number or null"),
    ("curve", lambda v: isinstance(v, dict) and _numbers(v.get("wall_s"))
     and _numbers(v.get("cost"), null_items=True) and len(v["wall_s"]) == len(v["cost"]),
     "an object of two lists of numbers of one length, 'wall_s' and 'cost'"),
)  # fmt: skip


def check_summary(doc: dict, path) -> list[dict]:
    """The runs of a summary ``doc`` read from ``path``, checked to hold what :func:`table` and
    :func:`figure` read: one line naming the first problem (raises :class:`UsageError`)."""
    where = f"{str(path)!r} is not a summary of {PROG} run:"
    if "runs" not in doc:
        raise UsageError(f"{where} it has no 'runs'")
    runs = doc["runs"]
    if not isinstance(runs, list) or not all(isinstance(r, dict) for r in runs):
        raise UsageError(f"{where} 'runs' must be a list of objects")
    for i, r in enumerate(runs):
        for key, ok, what in RECORD_FIELDS:
            if key not in r:
                raise UsageError(f"{where} 'runs[{i}]' has no {key!r}")
            if not ok(r[key]):
                raise UsageError(f"{where} 'runs[{i}].{key}' must be {what}")
    return runs


def _median(values):
    v = [x for x in values if x is not None]
    return float(np.median(v)) if v else None


def _show(v: float | None, spec: str) -> str:
    return "n/a" if v is None or not math.isfinite(v) else format(v, spec)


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
            errs = [r["heldout_rms_error"] for r in rs if r["heldout_rms_error"] is not None]
            err = ", ".join(f"{e:.3g}" for e in np.median(errs, axis=0)) if errs else "n/a"
            lines.append(
                f"| {controller} | {method} | {len(rs)} "
                f"| {_show(_median([r['final_cost'] for r in rs]), '.3g')} "
                f"| {err} | {sum(r['heldout_diverged'] for r in rs)} "
                f"| {_show(_median([r['optimise_s'] for r in rs]), '.1f')} "
                f"| {_show(_median([r['compile_s'] for r in rs]), '.1f')} "
                f"| {_show(_median([r['command_s'] for r in rs]), '.1f')} "
                f"| {_show(_median([r['rollouts'] for r in rs]), '.0f')} |"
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
    buf = _io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    io.write_bytes_atomic(path, buf.getvalue())


def cmd_report(args) -> int:
    png = None
    if args.figure:
        png = io.check_out_file(args.figure, "--figure")
        if not str(args.figure).lower().endswith(".png"):
            raise UsageError(f"--figure {args.figure!r} must be a .png file")
        if io.same_file(png, args.summary):
            raise UsageError("--figure must not be the summary file: it would be overwritten")
    runs = check_summary(io.read_json(args.summary, "summary"), args.summary)
    print(table(runs))
    if png is not None:
        figure(runs, png)
        print(f"wrote {args.figure}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from tuning.cli import OneLineParser

    p = OneLineParser(prog=PROG, description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True, parser_class=OneLineParser)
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
    return p


def main(argv: list[str] | None = None) -> int:
    from tuning.runtime import configure_jax

    configure_jax()
    args = build_parser().parse_args(argv)
    # a tune's own error (RunError) is passed on: its exit 2, or exit 1 for a crash of it
    return errors.report(PROG, lambda: args.func(args))


if __name__ == "__main__":
    sys.exit(main())
