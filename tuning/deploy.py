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
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from tuning.runtime import configure_jax

configure_jax()  # as the command line does, before JAX is imported

from tuning import config as cfglib  # noqa: E402
from tuning import evaluate, gainset, io, tune  # noqa: E402
from tuning.parameterisation import MAX_POLE_PERIOD  # noqa: E402
from tuning.schema import Config  # noqa: E402

DEPLOYABLE = "configs/deployable.json"
IDEAL_GAINS = "results/tuned_dob.json"
DEPLOYABLE_GAINS = "results/tuned_dob_deployable.json"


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
        # period 0, the continuous loop: the ideal-tuned gains are its tune
        path = Path(IDEAL_GAINS if p == 0 else f"results/tuned_dob_T{p:g}ms{tag}.json")
        if not path.exists():
            doc = tune.tune(cfg, init_z=init_z, out=path)
            gainset.write(path, doc)
            tune.checkpoint_path(path).unlink(missing_ok=True)
        retune = json.loads(path.read_text())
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
    return ", ".join(f"{x:.{digits}g}" for x in v)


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


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="dobjax deploy", description=__doc__.split("\n")[0])
    p.add_argument("--scenarios", type=int, default=1000)
    p.add_argument(
        "--periods", type=float, nargs="*", default=[1, 2, 5, 10],
        help="the sweep's periods [ms]; none: keep the sweep of --out",
    )  # fmt: skip
    p.add_argument("--iterations", type=int, default=None, help="re-tunes' L-BFGS budget")
    p.add_argument("--init", default=None, help="re-tune from this gain file, not the paper's")
    p.add_argument("--skip-table", action="store_true", help="re-use the table of --out")
    p.add_argument("--out", default="docs/deployment_results.json")
    p.add_argument("--peaks", action="store_true", help="only the ideal-tuned gains' peaks")
    args = p.parse_args(argv)
    if args.peaks:
        print(steady_peaks())
        return 0
    out = Path(args.out)
    t0 = time.perf_counter()
    old = json.loads(out.read_text()) if out.exists() else {}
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
    io.write_text_atomic(out, json.dumps(doc, indent=2) + "\n")
    figure(doc, out.with_name("deployment.png"))
    print(table_markdown(table))
    if sweep:
        print()
        print(sweep_markdown(sweep))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
