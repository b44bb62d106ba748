"""``python -m tuning.deploy``: do the tuned gains survive deployment? (docs/deployment.md)

Two studies, each on the evaluation's scenarios (``dobjax evaluate``'s engine: scenario ``i``
drawn from the evaluation seed and ``i`` alone, the same for every gain set):

- **the table**: the paper's gains, the ideal-tuned gains (``results/tuned_dob.json``) and the
  gains tuned under the deployable config (``results/tuned_dob_deployable.json``, from ``dobjax
  tune --config configs/deployable.json --out results/tuned_dob_deployable.json``), each
  evaluated on the ideal loop (the default config), under ``configs/deployable.json`` and under
  it with ``actuator.anti_windup`` off (the DOB's observer driven by the commanded input): mean
  RMS error per axis over the scenarios that did not diverge, the peak ``|u|`` over every
  scenario, the mean saturated fraction, and the divergences;
- **the period sweep**: the ideal loop with a sampled-data controller of period ``T`` (no delay,
  limit or noise, so that only the sample rate changes), for the ideal-tuned gains and for gains
  re-tuned at that period (``dobjax tune`` with ``simulation.control_period = T`` and
  ``constraints.max_pole = min(200, MAX_POLE_PERIOD / T)``, from the paper's gains; written to
  ``results/tuned_dob_T<ms>ms.json``, re-used when present); period 0 is the continuous loop,
  where the ideal-tuned gains are the tune.

It writes ``docs/deployment_results.json`` and ``docs/deployment.png`` and prints both tables as
markdown. ``--scenarios`` sets how many scenarios each evaluation uses (default 1000),
``--periods`` the sweep's periods in ms, ``--iterations`` the re-tunes' L-BFGS budget,
``--init`` another start for the re-tunes (rows ``<period>_from_<stem>``, added to the sweep of
``--out``).

Every input is checked before the first evaluation, each problem one line (``dobjax deploy:
error: ...``, exit code 2) with nothing written: the numbers (``--scenarios`` at least 1,
``--periods`` finite and non-negative, each period's config), ``--init`` (a DOB gain file of
the arm), ``--out`` and ``deployment.png`` beside it (writable files, not devices), an existing
``--out`` (read as a results file of this module: its table with ``--skip-table``, its sweep),
the files the studies read (``configs/deployable.json``, the two gain files) and each re-tune's
file (re-used when it is a DOB gain file, else checked writable).
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from tuning.runtime import configure_jax

configure_jax()  # as the command line does, before JAX is imported

from tuning import config as cfglib  # noqa: E402
from tuning import errors, evaluate, gainset, io, tune  # noqa: E402
from tuning.errors import UsageError, UserError  # noqa: E402
from tuning.parameterisation import MAX_POLE_PERIOD  # noqa: E402
from tuning.schema import Config  # noqa: E402

DEPLOYABLE = "configs/deployable.json"
IDEAL_GAINS = "results/tuned_dob.json"
DEPLOYABLE_GAINS = "results/tuned_dob_deployable.json"
#: The figure, written beside ``--out``.
FIGURE = "deployment.png"
PROG = "dobjax deploy"


def evaluate_gain_sets(cfg: Config, files: list[str], include_paper: bool) -> dict[str, Any]:
    """Per gain set (the paper's first when ``include_paper``): scenarios, divergences, RMS
    error statistics per axis, peak ``|u|`` and mean saturated fraction under ``cfg``."""
    sets = evaluate.load_gain_sets(files, "dob", include_paper=include_paper)
    doc = evaluate.evaluate(cfg, sets, None, plots=False)
    out = {}
    for label, s in doc["gain_sets"].items():
        r = s["rms_error"] or {}
        out[label] = {
            "n": s["n"],
            "diverged": s["diverged"],
            "rms_error_mean": r.get("mean"),
            "rms_error_p50": r.get("p50"),
            "rms_error_p99": r.get("p99"),
            "rms_error_max": r.get("max"),
            "max_abs_control": s["max_abs_control"]["max"],
            "saturated_fraction": s["saturated_fraction"]["mean"],
        }
    return out


def table_study(scenarios: int) -> dict[str, Any]:
    """The gain sets of the table on the ideal loop and under the deployable config."""
    ev = {"evaluation": {"scenarios": scenarios}}
    loops = {
        "ideal": cfglib.load(None, ev),
        "deployable": cfglib.load(DEPLOYABLE, ev),
        "deployable, no anti-windup": cfglib.load(
            DEPLOYABLE, {**ev, "actuator": {"anti_windup": False}}
        ),
    }
    return {
        name: evaluate_gain_sets(cfg, [IDEAL_GAINS, DEPLOYABLE_GAINS], True)
        for name, cfg in loops.items()
    }


def period_config(period_ms: float, scenarios: int, iterations: int | None) -> Config:
    """The ideal loop with a control period of ``period_ms`` (0: the continuous loop)."""
    period = period_ms * 1e-3
    over: dict[str, Any] = {"evaluation": {"scenarios": scenarios}}
    if period:
        over["simulation"] = {"control_period": period}
        over["constraints"] = {"max_pole": min(200.0, MAX_POLE_PERIOD / period)}
    if iterations is not None:
        over["lbfgs"] = {"iterations": iterations}
    return cfglib.load(None, over)


def sweep_study(
    periods_ms, scenarios: int, iterations: int | None, init: str | None = None
) -> dict[str, Any]:
    """The ideal-tuned gains and gains re-tuned at each period, on the sampled ideal loop;
    re-tuned from the paper's gains, or from the gain file ``init`` (its rows are keyed and its
    files named with ``_from_<init's stem>``)."""
    rows = {}
    tag = "" if init is None else f"_from_{Path(init).stem}"
    init_z = None if init is None else gainset.read(init, expect_controller="dob")[1]
    for p in periods_ms:
        cfg = period_config(p, scenarios, iterations)
        path = retune_path(p, init)
        if not path.exists():
            doc = tune.tune(cfg, init_z=init_z, out=path)
            gainset.write(path, doc)
            tune.checkpoint_path(path).unlink(missing_ok=True)
        retune = gainset.read(path, expect_controller="dob")[3]
        res = evaluate_gain_sets(cfg, [IDEAL_GAINS] if p == 0 else [IDEAL_GAINS, str(path)], False)
        rows[f"{p:g}{tag}"] = {
            "period_ms": p,
            "start": "paper" if init is None else init,
            "max_pole": cfg.constraints.max_pole,
            "retuned_file": str(path),
            "retune_iterations": retune["history"].get("iterations"),
            "retune_reason": retune["history"].get("reason"),
            "ideal_tuned": res["tuned_dob"],
            "retuned": res[path.stem],
        }
    return rows


def retune_path(period_ms: float, init: str | None = None) -> Path:
    """The gain file of the re-tune at that period (from ``init``, or the paper's gains); period
    0, the continuous loop, is the ideal-tuned gains' own tune."""
    tag = "" if init is None else f"_from_{Path(init).stem}"
    return Path(IDEAL_GAINS if period_ms == 0 else f"results/tuned_dob_T{period_ms:g}ms{tag}.json")


def steady_peaks(n: int = 64) -> str:
    """The peak ``|u|`` the ideal-tuned gains need on the ideal loop, per time window, over the
    ``n`` held-out scenarios of ``dobjax tune``'s default seed (what ``actuator.limit`` of the
    deployable config is sized from)."""
    import jax

    from tuning.problem import Problem

    problem = Problem.of(cfglib.load(None, {"training": {"heldout_batch": n}}))
    gains = gainset.read(IDEAL_GAINS)[2]
    run = jax.jit(jax.vmap(lambda sc: problem.rollout(gains, sc).u))
    u = np.abs(np.asarray(run(problem.heldout)))
    lines = []
    for a, b in ((0.0, 0.2), (0.2, 1.0), (1.0, 5.0)):
        peak = u[:, round(a / 1e-3) : round(b / 1e-3) + 1].max(axis=1)
        lines.append(
            f"[{a:g}, {b:g}] s: per-scenario peak |u| [u1, u2]: median "
            f"{_cell(np.median(peak, 0))}, p90 {_cell(np.percentile(peak, 90, 0))}, "
            f"max {_cell(peak.max(0))}"
        )
    return "\n".join(lines)


def _cell(v, digits=4) -> str:
    if v is None:
        return "n/a"
    return ", ".join("n/a" if x is None else f"{x:.{digits}g}" for x in v)


def table_markdown(table: dict[str, Any]) -> str:
    rows = [
        "| gain set | loop | RMS error [phi rad, l m]: mean | median | p99 | max "
        "| peak abs u [u1, u2] | mean saturated fraction | diverged |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    labels = list(next(iter(table.values())))
    for label in labels:
        for loop, res in table.items():
            m = res[label]
            rows.append(
                f"| {label} | {loop} | {_cell(m['rms_error_mean'])} "
                f"| {_cell(m.get('rms_error_p50'))} | {_cell(m.get('rms_error_p99'))} "
                f"| {_cell(m['rms_error_max'])} "
                f"| {_cell(m['max_abs_control'])} | {_cell(m['saturated_fraction'], 3)} "
                f"| {m['diverged']}/{m['n']} |"
            )
    return "\n".join(rows)


def sweep_markdown(sweep: dict[str, Any]) -> str:
    rows = [
        "| period [ms] | max_pole [1/s] | ideal-tuned: mean RMS error [phi, l] | median "
        "| diverged | re-tuned from | re-tuned: mean RMS error [phi, l] | median | diverged |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in sorted(sweep.values(), key=lambda r: (r["period_ms"], r.get("start", "paper"))):
        a, b = r["ideal_tuned"], r["retuned"]
        rows.append(
            f"| {r['period_ms']:g} | {r['max_pole']:g} | {_cell(a['rms_error_mean'])} "
            f"| {_cell(a.get('rms_error_p50'))} | {a['diverged']}/{a['n']} "
            f"| {r.get('start', 'paper')} | {_cell(b['rms_error_mean'])} "
            f"| {_cell(b.get('rms_error_p50'))} "
            f"| {b['diverged']}/{b['n']} |"
        )
    return "\n".join(rows)


def figure(doc: dict[str, Any], path: Path) -> Path:
    import matplotlib.pyplot as plt

    from tuning.plots import _save

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    table = doc["table"]
    labels = list(next(iter(table.values())))
    width = 0.8 / (2 * len(table))

    def stat(m, key, a):
        return np.nan if m.get(key) is None else m[key][a]

    for j, (loop, res) in enumerate(table.items()):
        for a, axis in enumerate(("phi", "l")):
            x = np.arange(len(labels)) + (2 * j + a - (2 * len(table) - 1) / 2) * width
            med = [stat(res[k], "rms_error_p50", a) for k in labels]
            mean = [stat(res[k], "rms_error_mean", a) for k in labels]
            hatch = (None, "//", "..")[j % 3]
            ax1.bar(x, med, width, label=f"{loop}, {axis}", hatch=hatch)
            ax1.plot(x, mean, "k.", label="mean" if j == a == 0 else None)
    ax1.set_xticks(np.arange(len(labels)), labels)
    ax1.set_yscale("log")
    ax1.set_ylabel("RMS error [rad | m]: median (bars), mean (dots)")
    ax1.set_title("ideal loop vs configs/deployable.json")
    ax1.legend(fontsize=7)
    rows = [r for r in (doc.get("sweep") or {}).values()]
    for r in rows:
        if r["period_ms"] == 0:  # the continuous loop
            for a, c in enumerate(("tab:blue", "tab:orange")):
                v = stat(r["ideal_tuned"], "rms_error_p50", a)
                ax2.axhline(v, color=c, ls=":", lw=1, label=f"continuous, {('phi', 'l')[a]}")
    periods = sorted({r["period_ms"] for r in rows if r["period_ms"] > 0})
    if periods:

        def rank(r):
            m = r["retuned"]
            return (m["diverged"], stat(m, "rms_error_p50", 0))

        best = {p: min((r for r in rows if r["period_ms"] == p), key=rank) for p in periods}
        ideal = [best[p]["ideal_tuned"] for p in periods]
        retuned = [best[p]["retuned"] for p in periods]
        for name, ms, style in (("ideal-tuned", ideal, "o-"), ("re-tuned", retuned, "s--")):
            for a, axis in enumerate(("phi", "l")):
                v = [stat(m, "rms_error_p50", a) for m in ms]
                ax2.plot(periods, v, style, label=f"{name}, {axis}")
            for p, m in zip(periods, ms, strict=True):
                if m["diverged"]:
                    y = stat(m, "rms_error_p50", 0)
                    y = 1e-3 if not np.isfinite(y) else y
                    ax2.annotate(f"{name}: {m['diverged']}/{m['n']} diverged", (p, y),
                                 fontsize=7, xytext=(4, 6), textcoords="offset points")  # fmt: skip
        others = [r for r in rows if r["period_ms"] > 0 and r is not best[r["period_ms"]]]
        for i, r in enumerate(others):
            v = [stat(r["retuned"], "rms_error_p50", a) for a in range(2)]
            label = f"re-tuned from {Path(str(r.get('start', 'paper'))).stem}" if i == 0 else None
            ax2.plot([r["period_ms"]] * 2, v, "kx", label=label)
        T = periods
        ax2.set_xscale("log")
        ax2.set_yscale("log")
        ax2.set_xticks(T, [f"{t:g}" for t in T])
        ax2.set_xlabel("control period [ms]")
        ax2.set_ylabel("median RMS error [rad | m] (non-diverged)")
        ax2.set_title("error against the sample period (ideal loop otherwise)")
        ax2.legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, path)


# ----------------------------------------------------------------------------- checks


def _is_number(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _pair(v) -> bool:
    """A statistic per axis of the arm: two numbers (or nulls: no scenario survived)."""
    return isinstance(v, list) and len(v) == 2 and all(x is None or _is_number(x) for x in v)


#: What :func:`table_markdown`, :func:`sweep_markdown` and :func:`figure` read of one gain set's
#: statistics; the optional ones may be absent. Each may be null (no scenario survived).
STAT_KEYS = ("rms_error_mean", "rms_error_max", "max_abs_control", "saturated_fraction")
OPTIONAL_STAT_KEYS = ("rms_error_p50", "rms_error_p99")


def _check_stats(m, where: str, at: str) -> None:
    if not isinstance(m, dict):
        raise UsageError(f"{where} '{at}' must be an object")
    for key in ("n", "diverged"):
        if key not in m:
            raise UsageError(f"{where} '{at}' has no {key!r}")
        if not (isinstance(m[key], int) and not isinstance(m[key], bool)):
            raise UsageError(f"{where} '{at}.{key}' must be an integer")
    for key in STAT_KEYS + OPTIONAL_STAT_KEYS:
        if key not in m:
            if key in OPTIONAL_STAT_KEYS:
                continue
            raise UsageError(f"{where} '{at}' has no {key!r}")
        if m[key] is not None and not _pair(m[key]):
            raise UsageError(f"{where} '{at}.{key}' must be null or a list of 2 numbers or nulls")


def check_results(doc: dict, path, *, table: bool) -> None:
    """That ``doc``, read from ``path`` (an existing ``--out``), is a results file of this
    module: its sweep (if any) and, with ``table`` (``--skip-table``), its table and its
    scenario count, holding what the tables and the figure read. Raises :class:`UsageError`
    naming the first problem."""
    where = f"--out {str(path)!r} is not a results file of {PROG}:"
    if table:
        for key in ("table", "table_scenarios"):
            if key not in doc:
                raise UsageError(f"{where} it has no {key!r} (drop --skip-table to compute it)")
        t = doc["table"]
        if not isinstance(t, dict) or not t or not all(isinstance(v, dict) for v in t.values()):
            raise UsageError(f"{where} 'table' must be a non-empty object of loops")
        labels = list(next(iter(t.values())))
        if not labels:
            raise UsageError(f"{where} 'table' has no gain sets")
        for loop, res in t.items():
            if list(res) != labels:
                raise UsageError(f"{where} 'table.{loop}' must have the gain sets {labels}")
            for label, m in res.items():
                _check_stats(m, where, f"table.{loop}.{label}")
    sweep = doc.get("sweep")
    if sweep is None:
        return
    if not isinstance(sweep, dict):
        raise UsageError(f"{where} 'sweep' must be an object of rows")
    for key, r in sweep.items():
        at = f"sweep.{key}"
        if not isinstance(r, dict):
            raise UsageError(f"{where} '{at}' must be an object")
        for k in ("period_ms", "max_pole", "ideal_tuned", "retuned"):
            if k not in r:
                raise UsageError(f"{where} '{at}' has no {k!r}")
        for k in ("period_ms", "max_pole"):
            if not (_is_number(r[k]) and math.isfinite(r[k]) and r[k] >= 0):
                raise UsageError(f"{where} '{at}.{k}' must be a number, at least 0")
        if "start" in r and not isinstance(r["start"], str):
            raise UsageError(f"{where} '{at}.start' must be a string")
        for k in ("ideal_tuned", "retuned"):
            _check_stats(r[k], where, f"{at}.{k}")


def check_inputs(args) -> tuple[Path, Path, dict]:
    """Every input of a run (module docstring), before any evaluation: returns ``--out``, the
    figure's path and the document of an existing ``--out`` (empty if none)."""
    if args.scenarios < 1:
        raise UsageError(f"--scenarios must be at least 1, got {args.scenarios}")
    if args.iterations is not None and args.iterations < 0:
        raise UsageError(f"--iterations must be at least 0, got {args.iterations}")
    for p in args.periods or []:
        if not (math.isfinite(p) and p >= 0):
            raise UsageError(f"--periods must be finite and at least 0 ms, got {p:g}")
        try:
            period_config(p, args.scenarios, args.iterations)
        except UserError as e:
            raise UsageError(f"--periods {p:g}: {e}") from None
    if args.init is not None:
        gainset.read(args.init, expect_controller="dob", expect_plant="arm")
    out = io.check_out_file(args.out)
    png = out.with_name(FIGURE)
    if io.same_file(out, png):
        raise UsageError(f"--out must not be named {FIGURE}: the figure is written beside it")
    io.check_out_file(png, "the figure beside --out")
    old = io.read_json(out, "--out: results file") if out.exists() else {}
    if args.skip_table and not old:
        raise UsageError(f"--skip-table re-uses the table of --out, but {args.out!r} "
                         + ("holds none" if out.exists() else "does not exist"))  # fmt: skip
    check_results(old, out, table=args.skip_table)
    # the files the studies read, and each re-tune's, re-used or written
    if not args.skip_table:
        cfglib.load(DEPLOYABLE, {"evaluation": {"scenarios": args.scenarios}})
        gainset.read(DEPLOYABLE_GAINS, expect_controller="dob", expect_plant="arm")
    if args.periods or not args.skip_table:
        gainset.read(IDEAL_GAINS, expect_controller="dob", expect_plant="arm")
    for p in args.periods or []:
        path = retune_path(p, args.init)
        if path.exists():
            gainset.read(path, expect_controller="dob", expect_plant="arm")
        else:
            io.check_out_file(path, f"the re-tune file of --periods {p:g}")
    return out, png, old


def build_parser() -> argparse.ArgumentParser:
    from tuning.cli import OneLineParser, whole

    p = OneLineParser(prog=PROG, description=__doc__.split("\n")[0])
    p.add_argument("--scenarios", type=whole, default=1000)
    p.add_argument(
        "--periods", type=float, nargs="*", default=[1, 2, 5, 10],
        help="the sweep's periods [ms]; none: keep the sweep of --out",
    )  # fmt: skip
    p.add_argument("--iterations", type=whole, default=None, help="re-tunes' L-BFGS budget")
    p.add_argument("--init", default=None, help="re-tune from this gain file, not the paper's")
    p.add_argument("--skip-table", action="store_true", help="re-use the table of --out")
    p.add_argument("--out", default="docs/deployment_results.json")
    p.add_argument("--peaks", action="store_true", help="only the ideal-tuned gains' peaks")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return errors.report(PROG, lambda: _main(args))


def _main(args) -> int:
    if args.peaks:
        print(steady_peaks())
        return 0
    out, png, old = check_inputs(args)
    t0 = time.perf_counter()
    table = old["table"] if args.skip_table else table_study(args.scenarios)
    # "--periods" with no value keeps the sweep of --out; new rows replace those of --out
    sweep = dict(old.get("sweep", {}))
    if args.periods:
        sweep.update(sweep_study(args.periods, args.scenarios, args.iterations, args.init))
    doc = {
        "command": "python -m tuning.deploy",
        "table_scenarios": old["table_scenarios"] if args.skip_table else args.scenarios,
        "table": table,
        "sweep_scenarios": args.scenarios if args.periods else old.get("sweep_scenarios"),
        "sweep": sweep,
        "wall_s": time.perf_counter() - t0,
    }
    io.write_text_atomic(out, io.dumps_strict(doc, indent=2) + "\n")
    figure(doc, png)
    print(table_markdown(table))
    if sweep:
        print()
        print(sweep_markdown(sweep))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
