"""The trade-off of one hard goal: ``python -m tuning.pareto`` sweeps its bound and traces the
held-out tracking error against it.

    python -m tuning.pareto --config configs/deployable.json \\
        --metric control_variation_per_s --stat mean \\
        --fractions 0.8:1.5,0.6:1.5,0.4:1.5,0.2:1.5 --no-warm-start --no-continuation \\
        --out results/pareto_deployable_cold.json --figure docs/pareto_deployable_cold.png

Each point is one ``dobjax tune`` (:func:`tuning.tune.tune`, in this process) of the config
with one more goal (:mod:`tuning.goals`): ``metric`` / ``stat`` bounded by the point's bound;
a goal of the config on the same metric and statistic is replaced, its other goals are kept.
The first point is always the config without that goal (``"unconstrained"``). A bound is a
number per input (``--bounds 9e4,6e4`` applies each to every input, ``--bounds 9e4:6000``
gives one per input) or a fraction of the unconstrained gains' training value of the metric
(``--fractions 0.8,0.6``, per input). The points run from the loosest bound to the tightest;
with the warm start (the default) each starts from the previous point's gains, on the
configured loop without ``training.continuation`` (the unconstrained point runs the config as
it is, from its start). ``--no-warm-start`` starts every point from the config's start, and
``--no-continuation`` then runs the constrained points directly on the configured loop: under
``configs/deployable.json`` that is the sweep that traces the trade-off (docs/tradeoff.md),
the warm start's feasibility phase stalls there.

Per point the output holds the bound, the tuned gains' training and held-out values of the
goal's statistic (per input; the unconstrained point's from :func:`tuning.tune.goal_report`,
the others' from the gain file's ``goals`` list, the same computation), whether the goal was
met on the training batch, the held-out mean RMS error per axis and divergences, the run's end
reason, iterations, final cost and wall time, and the tuned variables. The JSON is strict (no
NaN) and written atomically after every point (``"complete": false`` until the last), the
figure at the end; ``--replot FILE`` redraws the figure of a results file without tuning.

Bad input (an unknown metric or statistic, an empty, negative, repeated or wrong-length bound,
a goal on a metric the loop does not have) is a one-line error, exit code 2, nothing written:
every goal is checked by the config's own goal parser before the first tune.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import shlex
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from tuning import errors
from tuning.errors import UsageError, UserError

PROG = "dobjax pareto"
UNCONSTRAINED = "unconstrained"


# ----------------------------------------------------------------------------- the sweep


def goal_json(metric: str, stat: str, alpha: float | None, bound) -> dict[str, Any]:
    """The swept goal as the config writes it."""
    g: dict[str, Any] = {"metric": metric, "stat": stat}
    if alpha is not None:
        g["alpha"] = alpha
    g["bound"] = bound
    return g


def config_with(base: dict, goal: dict, *, continuation: bool | None = None):
    """The validated config ``base`` (a config's ``to_dict()``) with ``goal`` last, in place of
    any goal of the same metric and statistic; ``continuation`` overrides
    ``training.continuation`` when given. Raises :class:`tuning.config.ConfigError`."""
    from tuning import config

    d = copy.deepcopy(base)
    same = (goal["metric"], goal["stat"])
    d["goals"] = [g for g in d.get("goals", []) if (g["metric"], g["stat"]) != same] + [goal]
    if continuation is not None:
        d["training"]["continuation"] = continuation
    return config.load(None, d)


def without_goal(base: dict, metric: str, stat: str):
    """``base`` without its goal on ``metric`` / ``stat`` (the unconstrained point's config)."""
    from tuning import config

    d = copy.deepcopy(base)
    d["goals"] = [g for g in d.get("goals", []) if (g["metric"], g["stat"]) != (metric, stat)]
    return config.load(None, d)


def check_bound(base: dict, metric: str, stat: str, alpha, bound, flag: str) -> None:
    """The goals parser's checks (:func:`tuning.goals.parse` through the config) of one
    point's bound: one line naming ``flag`` on a problem."""
    from tuning.schema import ConfigError

    try:
        config_with(base, goal_json(metric, stat, alpha, bound))
    except ConfigError as e:
        raise UsageError(f"{flag}: {e}") from None


def parse_list(text: str, flag: str) -> list[list[float] | float]:
    """``"a,b,c"`` as numbers; an item ``"x:y"`` as one number per input."""
    items = [s.strip() for s in text.split(",")]
    if not text.strip() or any(not s for s in items):
        raise UsageError(f"{flag} must list at least one number, comma-separated, got {text!r}")
    out: list = []
    for s in items:
        try:
            vals = [float(v) for v in s.split(":")]
        except ValueError:
            raise UsageError(f"{flag}: {s!r} is not a number") from None
        if not all(math.isfinite(v) for v in vals):
            raise UsageError(f"{flag}: {s!r} is not finite")
        out.append(vals[0] if len(vals) == 1 else vals)
    if len({json.dumps(v) for v in out}) != len(out):
        raise UsageError(f"{flag} repeats a value: {text!r}")
    return out


def _loosest_first(values: list) -> list:
    """Bounds or fractions sorted from the loosest (largest) to the tightest."""
    return sorted(values, key=lambda v: -min(v) if isinstance(v, list) else -v)


def measure(cfg, job) -> tuple[list[float], list[float]]:
    """The training and held-out statistic of the last goal of ``cfg`` (the swept one) for the
    variables of a finished tune (:class:`tuning.tune.Job`), on the job's batches: forward
    rollouts only."""
    from tuning.problem import Problem

    problem = Problem(cfg, extra=job.problem.extra)
    entries, _ = problem.goal_report(job.z)
    return entries[-1]["training"], entries[-1]["heldout"]


def _point(label, fraction, bound, training, heldout, met, doc, wall, start, continuation):
    """One point of the results file, from its tune's gain-set document."""
    h, ho = doc["history"], doc["heldout"]["tuned"]
    return {
        "label": label,
        "fraction": fraction,
        "bound": bound,
        "training": training,
        "heldout": heldout,
        "met": met,
        "heldout_rms_error": ho["rms_error"],
        "heldout_max_rms_error": ho.get("max_rms_error"),
        "heldout_diverged": ho["diverged"],
        "heldout_n": ho["n"],
        "reason": h.get("reason"),
        "method_reason": h.get("method_reason"),
        "iterations": h.get("iterations"),
        "rollouts": h.get("rollouts"),
        "final_cost": h.get("final_cost"),
        "optimisation_s": h.get("wall_s"),
        "wall_s": wall,
        "start": start,
        "continuation": continuation,
        "gains": doc.get("gains"),
        "variables": doc["variables"],
    }


def sweep(
    base: dict,
    metric: str,
    stat: str,
    alpha: float | None = None,
    *,
    fractions: Sequence[float | list[float]] | None = None,
    bounds: Sequence[float | list[float]] | None = None,
    warm: bool = True,
    continuation: bool | None = None,
    init_z=None,
    work: Path,
    progress: Callable[[str], Any] | None = None,
    tune_progress: Callable[[str, int], Callable] | None = None,
    on_point: Callable[[list[dict]], Any] | None = None,
) -> list[dict]:
    """The points of the sweep (see the module docstring) of the config ``base`` (a config's
    ``to_dict()``), each tune writing its checkpoints under ``work``. ``on_point(points)`` is
    called after each point; ``progress(text)`` before each; ``tune_progress(label, total)``
    returns the ``progress`` callback of that point's tune. Without ``warm``, ``continuation``
    (when given) sets ``training.continuation`` of the constrained points."""
    from tuning import plants, stages, tune

    if (fractions is None) == (bounds is None):
        raise UsageError("give either fractions or bounds")
    cfg0 = without_goal(base, metric, stat)
    n = len(plants.get(cfg0.plant).axes)
    say = progress or (lambda text: None)
    steps = fractions if fractions is not None else bounds
    steps = _loosest_first(list(steps))
    total = 1 + len(steps)
    points: list[dict] = []

    def run(cfg, label, init):
        cb = None
        if tune_progress is not None:
            cb = tune_progress(label, stages.total_steps(cfg, stages.plan(cfg)))
        t0 = time.perf_counter()
        job = tune.run(cfg, init_z=init, out=work / f"point{len(points)}.json", progress=cb)
        return job.doc, job, time.perf_counter() - t0

    say(f"point 1/{total}: {UNCONSTRAINED}")
    doc, job, wall = run(cfg0, UNCONSTRAINED, init_z)
    placeholder = goal_json(metric, stat, alpha, [1.0] * n)
    final_cfg = config_with(base, placeholder, continuation=False)
    training, heldout = measure(final_cfg, job)
    start0 = "the config's start" if init_z is None else "the given start"
    points.append(
        _point(
            UNCONSTRAINED,
            None,
            None,
            training,
            heldout,
            None,
            doc,
            wall,
            start0,
            cfg0.training.continuation,
        )
    )
    reference = training
    if fractions is not None and not all(v > 0 for v in reference):
        raise UsageError(
            f"--fractions: the unconstrained gains' training {metric} {stat} is {reference}: "
            "a fraction of zero bounds nothing; give --bounds"
        )
    if on_point is not None:
        on_point(points)
    z_prev = job.z
    for i, s in enumerate(steps):
        if fractions is not None:
            f = [s] * n if not isinstance(s, list) else s
            bound = [fj * r for fj, r in zip(f, reference, strict=True)]
            label = ":".join(f"{v:g}" for v in f) if isinstance(s, list) else f"{s:g}"
            fraction = s
        else:
            bound = [s] * n if not isinstance(s, list) else list(s)
            label = ":".join(f"{v:g}" for v in bound) if isinstance(s, list) else f"{s:g}"
            fraction = None
        goal = goal_json(metric, stat, alpha, bound)
        cfg = config_with(base, goal, continuation=False if warm else continuation)
        say(f"point {i + 2}/{total}: bound {', '.join(f'{b:.5g}' for b in bound)}")
        init = z_prev if warm else init_z
        doc, job, wall = run(cfg, label, init)
        entry = doc["goals"][-1]
        start = f"point {i + 1}'s gains" if warm else start0
        points.append(
            _point(
                label,
                fraction,
                bound,
                entry["training"],
                entry["heldout"],
                entry["met"],
                doc,
                wall,
                start,
                cfg.training.continuation,
            )
        )
        if on_point is not None:
            on_point(points)
        z_prev = job.z
    return points


# ----------------------------------------------------------------------------- the output


def document(
    args_text: str,
    config_path,
    goal: dict,
    mode: str,
    warm: bool,
    overrides: dict,
    cfg,
    points: list[dict],
    complete: bool,
    wall: float,
    no_continuation: bool = False,
) -> dict:
    """The results file."""
    from tuning import gainset

    return {
        "command": f"{PROG} {args_text}".strip(),
        "config_file": None if config_path is None else str(config_path),
        "overrides": overrides,
        "goal": goal,
        "mode": mode,
        "warm_start": warm,
        "warm_start_note": (
            "each constrained point starts from the previous point's gains (the tighter bound "
            "after the looser), on the configured loop without training.continuation; the "
            "unconstrained point runs the config as it is"
            if warm
            else "every point starts from the config's start"
            + (
                "; the constrained points without training.continuation (directly on the "
                "configured loop)"
                if no_continuation
                else " and runs the config as it is"
            )
        ),
        "reference_training": points[0]["training"] if points else None,
        "seed": cfg.seed,
        "heldout_seed": cfg.seed + 1,
        "config": cfg.to_dict(),  # the effective config, as a gain file records it
        "points": points,
        "complete": complete,
        "wall_s": wall,
        "versions": gainset.versions(),
    }


def _fmt(v) -> str:
    if v is None:
        return "n/a"
    return ", ".join("n/a" if x is None else f"{x:.4g}" for x in v)


def table(doc: dict) -> str:
    """The points as a markdown table."""
    g = doc["goal"]
    rows = [
        f"| bound | {g['metric']} {g['stat']} bound | training | held-out | met "
        "| held-out mean RMS error | diverged | end | iterations | wall [s] |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for p in doc["points"]:
        met = "" if p["met"] is None else ("yes" if p["met"] else "no")
        rows.append(
            f"| {p['label']} | {_fmt(p['bound'])} | {_fmt(p['training'])} "
            f"| {_fmt(p['heldout'])} | {met} | {_fmt(p['heldout_rms_error'])} "
            f"| {p['heldout_diverged']}/{p['heldout_n']} | {p['reason']} | {p['iterations']} "
            f"| {p['wall_s']:.0f} |"
        )
    return "\n".join(rows)


def _num(v) -> float:
    return math.nan if v is None else float(v)


def _labels(pts: list[dict], x, y) -> dict:
    """``{(x, y): "label / label"}``: the points' labels (with their held-out divergences),
    joined where points coincide."""
    out: dict = {}
    for p, xv, yv in zip(pts, x, y, strict=True):
        key = next((k for k in out if math.isclose(k[0], xv, rel_tol=1e-6)
                    and math.isclose(k[1], yv, rel_tol=1e-6)), (xv, yv))  # fmt: skip
        text = p["label"]
        if p.get("heldout_diverged"):
            text += f" ({p['heldout_diverged']}/{p['heldout_n']} diverged)"
        out[key] = f"{out[key]} / {text}" if key in out else text
    return out


def figure(doc: dict, path: Path, *, xscale: str = "linear", yscale: str = "log") -> Path:
    """Held-out mean RMS error (each axis) against the held-out statistic of the goal (each
    input), one panel per input, each point labelled with its bound (hollow: goal not met)."""
    import matplotlib.pyplot as plt

    from tuning import goals, plants
    from tuning.plots import _save

    g = doc["goal"]
    cfg = doc["config"]
    axes = plants.get(cfg.get("plant", "arm")).axes
    units = ("rad", "m") if tuple(axes) == ("phi", "l") else ("",) * len(axes)
    pts = [p for p in doc["points"] if p["heldout"] is not None and p["heldout_rms_error"]]
    n_in = len(pts[0]["heldout"]) if pts else len(axes)
    fig, axs = plt.subplots(1, n_in, figsize=(5.2 * n_in, 4.0), squeeze=False)
    colours = ("tab:blue", "tab:orange", "tab:green", "tab:red")
    for j in range(n_in):
        ax = axs[0, j]
        x = [_num(p["heldout"][j]) for p in pts]
        for i, name in enumerate(axes):
            y = [_num(p["heldout_rms_error"][i]) for p in pts]
            ax.plot(x, y, "-", color=colours[i % 4], lw=1.0, alpha=0.7)
            for p, xv, yv in zip(pts, x, y, strict=True):
                hollow = p["met"] is False
                ax.plot(
                    xv,
                    yv,
                    "o",
                    ms=6,
                    color=colours[i % 4],
                    mfc="white" if hollow else colours[i % 4],
                    label=f"{name} [{units[i]}]" if p is pts[0] else None,
                )
            if i == 0:  # one label per place: points that coincide share it
                for xy, text in _labels(pts, x, y).items():
                    ax.annotate(text, xy, textcoords="offset points", xytext=(4, 6), fontsize=7)
        what = f"u{j + 1}" if g["metric"] in goals.INPUT_METRICS else axes[j]
        ax.set_xlabel(f"held-out {g['metric']} ({g['stat']}) [{what}]")
        ax.set_ylabel("held-out mean RMS error")
        ax.set_xscale(xscale)
        ax.set_yscale(yscale)
        if xscale == "linear":
            ax.ticklabel_format(axis="x", style="sci", scilimits=(-3, 4))
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    name = Path(doc["config_file"]).name if doc.get("config_file") else "default config"
    by = "fraction of the unconstrained training value" if doc["mode"] == "fractions" else "bound"
    fig.suptitle(
        f"Trade-off: {g['metric']} {g['stat']} bound swept ({name})\nlabels: {by}; "
        "hollow: goal not met on the training batch",
        fontsize=9,
    )
    fig.tight_layout()
    return _save(fig, Path(path))


# ----------------------------------------------------------------------------- command line


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        message = " ".join(str(message).split())
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    from tuning import goals

    p = _Parser(prog=PROG, description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default=None, help="JSON config merged over the defaults")
    p.add_argument("--metric", required=False, help=f"one of {', '.join(goals.METRICS)}")
    p.add_argument("--stat", default="mean", help="mean (default), max or cvar")
    p.add_argument("--alpha", type=float, default=None, help="the CVaR's level (stat cvar)")
    which = p.add_mutually_exclusive_group()
    which.add_argument(
        "--fractions",
        default=None,
        help="comma-separated fractions of the unconstrained gains' training value, per input "
        "(x:y for one per input)",
    )
    which.add_argument(
        "--bounds",
        default=None,
        help="comma-separated bounds, each for every input (x:y for one per input)",
    )
    p.add_argument(
        "--no-warm-start",
        action="store_true",
        help="start every point from the config's start (default: the previous point's gains)",
    )
    p.add_argument(
        "--no-continuation",
        action="store_true",
        help="with --no-warm-start: the constrained points without training.continuation, "
        "from the config's start directly on the configured loop",
    )
    p.add_argument(
        "--steps",
        type=int,
        default=None,
        help="every tune's budget (L-BFGS iterations, ...), as dobjax tune --steps",
    )
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--init", default=None, help="the unconstrained point's start (a gain file)")
    p.add_argument(
        "--out", default="out/pareto.json", help="results JSON (default out/pareto.json)"
    )
    p.add_argument("--figure", default=None, help="PNG of the trade-off")
    p.add_argument("--xscale", choices=("linear", "log"), default="linear")
    p.add_argument("--yscale", choices=("linear", "log"), default="log")
    p.add_argument(
        "--replot",
        default=None,
        metavar="FILE",
        help="redraw --figure from this results file; no tuning",
    )
    return p


def _check_png(path: str | None) -> Path | None:
    from tuning import io

    if path is None:
        return None
    out = io.check_out_file(path, "--figure")
    if not str(path).lower().endswith(".png"):  # a PNG under another name: a .json, say
        raise UsageError(f"--figure {path!r} must be a .png file")
    return out


def _is_number(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _numbers_or_none(v, n: int | None) -> bool:
    """``v`` is None or a list (of ``n`` entries, when given) of finite numbers or nulls."""
    if v is None:
        return True
    return (
        isinstance(v, list)
        and bool(v)
        and (n is None or len(v) == n)
        and all(x is None or _is_number(x) for x in v)
    )


def check_results(doc: dict, path) -> None:
    """That ``doc`` (read from ``path``) is a sweep's results file, as :func:`document` writes
    it, with everything :func:`figure` and :func:`table` read: one line naming the first
    problem (raises :class:`UsageError`)."""
    from tuning import goals, plants

    where = f"--replot {str(path)!r} is not a sweep result (a {PROG} results file):"
    missing = [k for k in ("goal", "mode", "config", "points") if k not in doc]
    if missing:
        raise UsageError(f"{where} it has no {missing[0]!r}")
    g = doc["goal"]
    if not isinstance(g, dict) or g.get("metric") not in goals.METRICS:
        raise UsageError(f"{where} 'goal.metric' is not one of {list(goals.METRICS)}")
    if g.get("stat") not in goals.STATS:
        raise UsageError(f"{where} 'goal.stat' is not one of {list(goals.STATS)}")
    if doc["mode"] not in ("fractions", "bounds"):
        raise UsageError(f"{where} 'mode' must be 'fractions' or 'bounds'")
    if not isinstance(doc["config"], dict):
        raise UsageError(f"{where} 'config' must be an object (the effective config)")
    if doc.get("config_file") is not None and not isinstance(doc["config_file"], str):
        raise UsageError(f"{where} 'config_file' must be a path or null")
    try:
        n_axes = len(plants.get(doc["config"].get("plant", "arm")).axes)
    except (UserError, ValueError, TypeError, OSError) as e:
        raise UsageError(f"{where} its config's plant cannot be built: {e}") from None
    pts = doc["points"]
    if not isinstance(pts, list) or not pts or not all(isinstance(p, dict) for p in pts):
        raise UsageError(f"{where} 'points' must be a non-empty list of objects")
    n_in = None
    for i, p in enumerate(pts):
        at = f"points[{i}]"
        for key in ("label", "bound", "training", "heldout", "met", "heldout_rms_error",
                    "heldout_diverged", "heldout_n", "reason", "iterations", "wall_s"):  # fmt: skip
            if key not in p:
                raise UsageError(f"{where} '{at}' has no {key!r}")
        if not isinstance(p["label"], str):
            raise UsageError(f"{where} '{at}.label' must be a string")
        if p["met"] not in (None, True, False):
            raise UsageError(f"{where} '{at}.met' must be true, false or null")
        if p["heldout"] is not None and n_in is None and isinstance(p["heldout"], list):
            n_in = len(p["heldout"])
        for key, n in (("bound", n_in), ("training", n_in), ("heldout", n_in),
                       ("heldout_rms_error", n_axes)):  # fmt: skip
            if not _numbers_or_none(p[key], n):
                size = "" if n is None else f" of {n}"
                raise UsageError(f"{where} '{at}.{key}' must be null or a list{size} of numbers")
        for key in ("heldout_diverged", "heldout_n"):
            v = p[key]
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise UsageError(f"{where} '{at}.{key}' must be a count")
        if p["iterations"] is not None and not _is_number(p["iterations"]):
            raise UsageError(f"{where} '{at}.iterations' must be a number or null")
        if not _is_number(p["wall_s"]):
            raise UsageError(f"{where} '{at}.wall_s' must be a number")
        if p.get("reason") is not None and not isinstance(p["reason"], str):
            raise UsageError(f"{where} '{at}.reason' must be a string or null")


def main(argv: list[str] | None = None) -> int:
    from tuning.runtime import configure_jax

    configure_jax()
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    return errors.report(PROG, lambda: _main(args, argv))


def _main(args, argv: list[str]) -> int:
    from tuning import config, gainset, io
    from tuning.progress import Progress

    png = _check_png(args.figure)
    if args.replot is not None:
        if png is None:
            raise UsageError("--replot needs --figure")
        if io.same_file(args.replot, png):
            raise UsageError("--figure must not be the --replot file: it would be overwritten")
        doc = io.read_json(args.replot, "results file")
        check_results(doc, args.replot)
        figure(doc, png, xscale=args.xscale, yscale=args.yscale)
        print(table(doc))
        print(f"wrote {png}")
        return 0
    if args.metric is None:
        raise UsageError("--metric is required")
    if args.fractions is None and args.bounds is None:
        raise UsageError("give --fractions or --bounds")
    if args.steps is not None and args.steps < 0:
        raise UsageError(f"--steps must be at least 0, got {args.steps}")
    overrides: dict = {}
    if args.seed is not None:
        overrides["seed"] = args.seed
    cfg = config.load(args.config, overrides)
    if args.steps is not None:
        section, key = config.budget_key(cfg.optimizer.method)
        overrides[section] = {key: args.steps}
        cfg = config.load(args.config, overrides)
    base = cfg.to_dict()
    flag = "--fractions" if args.fractions is not None else "--bounds"
    values = parse_list(args.fractions if args.fractions is not None else args.bounds, flag)
    for v in values:  # the goals parser's checks, each point's bound (a fraction as one)
        check_bound(base, args.metric, args.stat, args.alpha, v, f"{flag} {_show(v)}")
    out = io.check_out_file(args.out)
    if png is not None and io.same_file(out, png):
        raise UsageError("--figure and --out must be different files")
    init_z = None
    if args.init is not None:
        _, init_z, _, _ = gainset.read(
            args.init, expect_controller=cfg.controller, expect_plant=cfg.plant
        )
    goal = {"metric": args.metric, "stat": args.stat}
    if args.alpha is not None:
        goal["alpha"] = args.alpha
    mode = "fractions" if args.fractions is not None else "bounds"
    warm = not args.no_warm_start
    text = shlex.join(argv)
    t0 = time.perf_counter()

    def write(points, complete):
        doc = document(
            text,
            args.config,
            goal,
            mode,
            warm,
            overrides,
            cfg,
            points,
            complete,
            time.perf_counter() - t0,
            args.no_continuation,
        )
        io.write_text_atomic(out, io.dumps_strict(doc, indent=2) + "\n")
        return doc

    def tune_progress(label, total):
        bar = Progress(total, f"tune {label}")
        return lambda done, total, text: bar.update(done, text)

    with tempfile.TemporaryDirectory(prefix="pareto-") as work:
        points = sweep(
            base,
            args.metric,
            args.stat,
            args.alpha,
            fractions=values if mode == "fractions" else None,
            bounds=values if mode == "bounds" else None,
            warm=warm,
            continuation=False if args.no_continuation else None,
            init_z=init_z,
            work=Path(work),
            progress=lambda s: print(f"{PROG}: {s}", file=sys.stderr, flush=True),
            tune_progress=tune_progress,
            on_point=lambda pts: write(pts, False),
        )
    doc = write(points, True)
    if png is not None:
        figure(doc, png, xscale=args.xscale, yscale=args.yscale)
    print(table(doc))
    print(f"wrote {out}" + ("" if png is None else f" and {png}"))
    return 0


def _show(v) -> str:
    return ":".join(f"{x:g}" for x in v) if isinstance(v, list) else f"{v:g}"


if __name__ == "__main__":
    sys.exit(main())
