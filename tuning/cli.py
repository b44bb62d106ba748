"""The ``dobjax`` command line: a thin layer over :mod:`tuning` and :mod:`dobjax`.

Every failure the user can cause (bad arguments, files, infeasible gains) ends in one line on
stderr naming the problem and exit code 2, without a traceback or a half-written file.
"""

from __future__ import annotations

import argparse
import math
import sys
import time

from tuning.errors import UsageError, UserError
from tuning.runtime import configure_jax, cpu_devices

#: ``tests/test_tune_cli.py`` reaches the device setting as ``cli._cpu_devices``.
_cpu_devices = cpu_devices


def cmd_reproduce(args) -> int:
    from tuning import io, limits, reproduce

    t0 = time.perf_counter()
    if not (math.isfinite(args.horizon) and args.horizon > 0):
        raise UsageError(f"--horizon must be positive and finite, got {args.horizon}")
    out = io.check_out_folder(args.out)  # a folder that can be written: before any simulation
    from dobjax import paper

    if args.config is not None:
        from tuning import config, plants

        cfg = config.load(args.config)
        if plants.get(cfg.plant) is not plants.ARM_SPEC:
            return _reproduce_on_plant(args, cfg, out, t0)
    setups = paper.setups()
    scenario = None
    if args.gains is not None:
        from tuning import gainset

        name, _, gains, doc = gainset.read(args.gains, expect_plant="arm")
        # the paper's setup of that controller (its model and converged step), these gains
        setups[f"{name}_tuned"] = setups[name]._replace(
            gains=gains, description=f"{name} with the gains of {args.gains}"
        )
        # the task the file was tuned on, if any: every setup runs on it (docs/tasks.md)
        scenario = reproduce.gain_file_scenario(doc, args.gains, args.horizon, UsageError)
    _check_horizon(setups, args.horizon)
    limits.check_reproduce(setups, args.horizon, not args.no_step_check)
    results = reproduce.reproduce(
        setups,
        scenario,
        horizon=args.horizon,
        check_step=not args.no_step_check,
        progress=lambda name: print(f"  simulating {name} ...", file=sys.stderr, flush=True),
    )
    claims = reproduce.assess_claims(results)
    made = io.missing_folders(out)  # the folder is made only now, with everything computed
    try:
        io.prepare_out_dir(out)
        written = reproduce.write_outputs(out, results, claims)
    except BaseException:
        io.remove_empty_folders(made)
        raise
    print(reproduce.metrics_table(results))
    print()
    for c in claims:
        print(f"- [{'holds' if c.holds else 'does not hold'}] {c.claim}")
    print()
    print(f"wrote {len(written)} files to {out} in {time.perf_counter() - t0:.1f} s")
    return 0


def _check_horizon(setups, horizon: float) -> None:
    from dobjax import simulation
    from tuning import limits

    for name, setup in setups.items():
        if not horizon / setup.dt <= limits.MAX_STEPS:
            raise UsageError(
                f"--horizon {horizon:g} is {horizon / setup.dt:.3g} steps of dt = "
                f"{setup.dt:g} for {name}, beyond the limit of {limits.MAX_STEPS:g} steps per "
                "rollout"
            )
        try:
            simulation.num_steps(horizon, setup.dt)
        except ValueError as e:
            raise UsageError(f"--horizon {horizon}: {e}") from None


def _reproduce_on_plant(args, cfg, out, t0) -> int:
    """``dobjax reproduce --config`` on a plant other than the arm: every controller with a
    start there, with that start (the paper's per-axis design), on the config's scenario (the
    distribution's centre, with its task), and with ``--gains`` a gain file of that plant."""
    from tuning import io, limits, plants, reproduce

    spec = plants.get(cfg.plant)
    setups = reproduce.plant_setups(cfg.plant, cfg.simulation.dt)
    if args.gains is not None:
        from tuning import gainset

        name, _, gains, _ = gainset.read(args.gains, expect_plant=cfg.plant)
        setups[f"{name}_tuned"] = setups[name]._replace(
            gains=gains, description=f"{name} with the gains of {args.gains}"
        )
    scenario = reproduce.task_scenario(
        spec.scenario(), cfg, args.horizon, UsageError, "the config's task"
    )
    _check_horizon(setups, args.horizon)
    limits.check_reproduce(setups, args.horizon, not args.no_step_check)
    results = reproduce.reproduce(
        setups, scenario, horizon=args.horizon, check_step=not args.no_step_check,
        progress=lambda name: print(f"  simulating {name} ...", file=sys.stderr, flush=True),
        plant=spec.plant,
    )  # fmt: skip
    made = io.missing_folders(out)
    try:
        io.prepare_out_dir(out)
        written = reproduce.write_plant_outputs(out, results, cfg.to_dict()["plant"])
    except BaseException:
        io.remove_empty_folders(made)
        raise
    print(reproduce.plant_metrics_table(results, spec.axis_labels))
    print()
    print(f"wrote {len(written)} files to {out} in {time.perf_counter() - t0:.1f} s")
    return 0


def cmd_tune(args) -> int:
    from tuning import config, gainset, io, limits, stages, tune
    from tuning.progress import Progress

    if args.seed is not None:
        limits.check_seed(args.seed, "--seed")
    for flag, value in (("--steps", args.steps), ("--starts", args.starts)):
        if value is not None and value < (1 if flag == "--starts" else 0):
            raise UsageError(f"{flag} must be at least {int(flag == '--starts')}, got {value}")
    overrides: dict = {}
    if args.plant is not None:
        overrides["plant"] = args.plant
    if args.controller is not None:
        overrides["controller"] = args.controller
    if args.method is not None:
        overrides.setdefault("optimizer", {})["method"] = args.method
    if args.seed is not None:
        overrides["seed"] = args.seed
    if args.starts is not None:
        overrides["lbfgs"] = {"starts": args.starts}
    cfg = config.load(args.config, overrides)  # the config's own budget checked too
    if args.steps is not None:  # the budget of the method the config and flags chose
        section, key = config.budget_key(cfg.optimizer.method)
        cfg = config.load(args.config, {**overrides, section: {
            **overrides.get(section, {}), key: args.steps}})  # fmt: skip
    out = io.check_out_file(args.out)  # writable, before the compile: not at the first checkpoint
    limits.check_tune(cfg)
    init_z = None
    if args.init is not None:
        _, init_z, _, _ = gainset.read(
            args.init, expect_controller=cfg.controller, expect_plant=cfg.plant
        )
    method = cfg.optimizer.method
    total = stages.total_steps(cfg, stages.plan(cfg))  # every stage of the job
    # nothing exists yet: the folder is made at the first checkpoint, and on an error of the
    # user's (an infeasible start, found after the compile) what this run made is removed
    made = io.missing_folders(out.parent)
    ckpt = tune.checkpoint_path(out)
    had_checkpoint = ckpt.exists()
    from dobjax.design import DesignError

    bar = Progress(total, f"tune {cfg.controller} ({method})")
    try:
        doc = tune.tune(
            cfg, init_z=init_z, out=out, resume=args.resume,
            progress=lambda done, total, text: bar.update(done, text),
        )  # fmt: skip
        bar.close()
        gainset.write(out, doc)
    except (UserError, DesignError, OSError):
        bar.close()
        if not had_checkpoint:
            ckpt.unlink(missing_ok=True)
        io.remove_empty_folders(made)
        raise
    ckpt.unlink(missing_ok=True)
    print(tune.report(doc))
    print(f"wrote {out}")
    return 0


def cmd_bench(args) -> int:
    import importlib.util

    from tuning import io
    from tuning.bench import harness, report
    from tuning.bench.agreement import BaselineMismatchError
    from tuning.bench.workers import WorkerError

    if importlib.util.find_spec("scipy") is None:
        raise UsageError("the solve_ivp baseline needs scipy: install the extra '.[bench]'")
    out = io.check_out_file(args.out)  # writable, before the measurements; nothing made yet
    try:
        doc = harness.run_bench(
            args.quick, progress=lambda msg: print(f"  {msg} ...", file=sys.stderr, flush=True)
        )
    except (BaselineMismatchError, WorkerError) as e:  # not the user's doing: exit 1
        print(f"dobjax bench: error: {e}", file=sys.stderr)
        return 1
    io.write_text_atomic(out, io.dumps_strict(doc, indent=2) + "\n")
    print(report.table(doc))
    print(f"wrote {out} in {doc['wall_s']:.1f} s")
    return 0


def cmd_evaluate(args) -> int:
    from tuning import config, evaluate, io, limits
    from tuning.progress import Progress

    t0 = time.perf_counter()
    for flag, value in (("--scenarios", args.scenarios), ("--chunk", args.chunk)):
        if value is not None and value < 1:
            raise UsageError(f"{flag} must be at least 1, got {value}")
    if args.seed is not None:
        limits.check_seed(args.seed, "--seed")
    if args.memory_budget is not None and not (
        math.isfinite(args.memory_budget) and args.memory_budget > 0
    ):
        raise UsageError(f"--memory-budget must be positive and finite, got {args.memory_budget}")
    if args.confidence is not None and not 0.0 < args.confidence < 1.0:
        raise UsageError(f"--confidence must be in (0, 1), got {args.confidence}")
    out = io.check_out_path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {str(out)!r} exists and is not a folder")
    overrides: dict = {}
    if args.plant is not None:
        overrides["plant"] = args.plant
    elif args.config is None:  # no config to say which: the gain files' plant
        overrides["plant"] = evaluate.infer_plant(args.gains)
    if args.controller is not None:
        overrides["controller"] = args.controller
    elif args.config is None:  # no config to say which: the gain files' controller
        overrides["controller"] = evaluate.infer_controller(args.gains)
    ev = {
        "scenarios": args.scenarios, "seed": args.seed, "chunk": args.chunk,
        "memory_budget_mib": args.memory_budget, "include_paper": False if args.no_paper else None,
        "confidence": args.confidence,
    }  # fmt: skip
    ev = {k: v for k, v in ev.items() if v is not None}
    if ev:
        overrides["evaluation"] = ev
    cfg = config.load(args.config, overrides)
    k, n_eval = args.worst_case, cfg.evaluation.scenarios
    if k is not None and not 1 <= k <= n_eval:
        raise UsageError(f"--worst-case must be between 1 and the {n_eval} scenarios, got {k}")
    sets = evaluate.load_gain_sets(
        args.gains, cfg.controller, include_paper=cfg.evaluation.include_paper,
        plant=cfg.plant,
    )  # fmt: skip
    limits.check_evaluate(cfg, len(sets))
    made = io.missing_folders(out)
    out = io.prepare_out_dir(out)  # after every input has been checked
    bar = Progress(1, f"evaluate {cfg.controller}")

    def progress(done, total, text):
        bar.total = total
        bar.every = max(1, total // 20)
        bar.update(done, text)

    try:  # evaluate writes nothing it leaves behind on an error; the folder goes too
        doc = evaluate.evaluate(cfg, sets, out, progress=progress, worst_case=k)
    except BaseException:
        io.remove_empty_folders(made)
        raise
    bar.close()
    print(evaluate.comparison_table(doc))
    for label, w in doc.get("worst_case", {}).get("gain_sets", {}).items():
        s, f = w["sampled_worst"], w["found"]
        what = f"diverged at {f['diverged_at']:.3g} s" if f["diverged"] else f"J = {f['cost']:.4g}"
        ratio = "" if f["ratio"] is None else f", {f['ratio']:.4g}x"
        print(
            f"worst case of {label}: sampled J = {s['cost']:.4g} (scenario {s['index']}), found "
            f"{what}{ratio} ({'inside' if f['inside'] else 'outside'} the box, {f['steps']} steps)"
        )
    n, ex = cfg.evaluation.scenarios, doc["execution"]
    print(
        f"\n{n} scenarios x {len(sets)} gain sets on {len(ex['devices'])} device(s), chunk "
        f"{ex['chunk']}; wrote {len(doc.get('written', []))} files to {out} in "
        f"{time.perf_counter() - t0:.1f} s"
    )
    return 0


def cmd_export(args) -> int:
    from tuning.export import command

    t0 = time.perf_counter()
    out = command.check_out(args.out, args.force)  # before the work: a bad --out fails at once
    export = command.build(args.gains, period=args.period, samples=args.samples)
    written = command.write(export, out)
    g = export.generated
    print(
        f"exported {g.statements} C statements of "
        f"dobjax_step ({len(g.state_layout)} state components), {args.samples} golden samples"
    )
    print(f"wrote {len(written)} files to {out} in {time.perf_counter() - t0:.1f} s; "
          f"run `make -C {out} test`")  # fmt: skip
    if not args.check:
        return 0
    if command.compiler() is None:
        print("--check: no C compiler (cc, gcc or clang) found; nothing compiled")
        return 1
    r = command.check(export, out)
    cl = r["closed_loop"]
    print(f"compiled: {r['compile']}")
    print(r["replay"])
    print(
        f"closed around the plant, {cl['horizon']:g} s: largest relative difference from "
        f"dobjax.simulate {cl['max_state_difference']:.3g} in the state, "
        f"{cl['max_input_difference']:.3g} in the input"
        + (" (a run diverged)" if cl["diverged"] else "")
    )
    one = r["one_step"]
    print(
        f"stepped from the Python controller's state at each of the {one['samples']} samples: "
        f"largest relative difference {one['max_input_difference']:.3g} in the command, "
        f"{one['max_state_difference']:.3g} in the next state (the Python controller rerun: "
        f"{one['python_rerun_input_difference']:.3g})"
    )
    print(
        f"code: {r['source_bytes']} bytes of C, {r['object_text_bytes']} bytes of object code (-O2)"
    )
    ok = r["replay_passed"] and cl["max_state_difference"] <= command.TOLERANCE
    return 0 if ok and not cl["diverged"] else 1


def cmd_config(args) -> int:
    from tuning import config, io

    overrides = {} if args.plant is None else {"plant": args.plant}
    cfg = config.load(args.config, overrides)
    print(io.dumps_strict(cfg.to_dict(), indent=2))
    return 0


def version() -> str:
    """``dobjax <version>``, the installed package's version."""
    from importlib import metadata

    try:
        return f"dobjax {metadata.version('dobjax')}"
    except metadata.PackageNotFoundError:
        return "dobjax (not installed)"


class OneLineParser(argparse.ArgumentParser):
    """argparse, but an error is one line (``dobjax tune: error: ...``, exit code 2) like every
    other error of the command line; ``--help`` shows the usage."""

    def error(self, message):
        message = " ".join(str(message).split())
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def whole(text: str) -> int:
    """An integer flag as a user writes it: ``10``, ``10.0`` or ``1e3`` (a whole number, as the
    config takes JSON's ``16.0``); ``10.5``, ``inf``, ``nan`` or ``ten`` are refused."""
    try:
        return int(text)
    except ValueError:
        pass
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number, got {text!r}") from None
    if not (math.isfinite(v) and v == int(v)):
        raise argparse.ArgumentTypeError(f"must be a whole number, got {text!r}")
    return int(v)


def build_parser() -> argparse.ArgumentParser:
    from tuning import config, plants, registry  # imports JAX: call runtime.cpu_devices() first

    p = OneLineParser(
        prog="dobjax", description="Disturbance-observer-based tracking control in JAX."
    )
    p.add_argument("--version", action="version", version=version())
    sub = p.add_subparsers(dest="command", required=True, parser_class=OneLineParser)
    r = sub.add_parser("reproduce", help="run the paper's controllers on its scenario")
    r.add_argument("--out", default="out/reproduce", help="output folder (default out/reproduce)")
    r.add_argument(
        "--horizon", type=float, default=5.0, help="simulated time [s] (default 5, as in Sec. 5)"
    )
    r.add_argument(
        "--no-step-check",
        action="store_true",
        help="skip the rerun at a quarter of the step that shows the step is converged",
    )
    r.add_argument("--gains", default=None, help="also run a gain-set file from dobjax tune")
    r.add_argument(
        "--config", default=None,
        help="a config whose plant is not the arm: its controllers' starts on its scenario",
    )  # fmt: skip
    r.set_defaults(func=cmd_reproduce)

    t = sub.add_parser(
        "tune", help=f"tune a controller's gains by a method of {', '.join(config.METHODS)}"
    )
    t.add_argument("--config", default=None, help="JSON config merged over the defaults")
    t.add_argument("--plant", choices=plants.names(), help="default arm (or the config's)")
    t.add_argument("--controller", choices=registry.NAMES)
    t.add_argument("--method", choices=config.METHODS, help="default lbfgs")
    t.add_argument(
        "--steps", type=whole, default=None,
        help="L-BFGS iterations, Adam steps, or CMA-ES's budget in Adam steps x batch",
    )  # fmt: skip
    t.add_argument(
        "--starts", type=whole, default=None, help="L-BFGS starting points, run in one batch"
    )
    t.add_argument("--seed", type=whole, default=None)
    t.add_argument("--out", default="out/tuned.json", help="gain-set file (default out/tuned.json)")
    t.add_argument("--init", default=None, help="start from this gain-set file")
    t.add_argument("--resume", action="store_true", help="continue from the checkpoint of --out")
    t.set_defaults(func=cmd_tune)

    e = sub.add_parser("evaluate", help="evaluate gain sets on many sampled scenarios")
    e.add_argument("--gains", nargs="+", required=True, metavar="FILE", help="gain-set files")
    e.add_argument("--config", default=None, help="JSON config merged over the defaults")
    e.add_argument(
        "--plant", choices=plants.names(),
        help="the plant the gain files must be for (default: the config's, or without --config "
        "the first gain file's)",
    )  # fmt: skip
    e.add_argument(
        "--controller", choices=registry.NAMES,
        help="the controller the gain files must be for (default: the config's, or without "
        "--config the first gain file's)",
    )  # fmt: skip
    e.add_argument("--scenarios", type=whole, default=None, help="N (default 1024)")
    e.add_argument("--seed", type=whole, default=None, help="scenario seed (default 0)")
    e.add_argument("--out", default="out/evaluate", help="output folder (default out/evaluate)")
    e.add_argument("--chunk", type=whole, default=None, help="scenarios per compiled batch")
    e.add_argument(
        "--memory-budget", type=float, default=None, metavar="MIB",
        help="memory per device for one chunk (default 1024 MiB)",
    )  # fmt: skip
    e.add_argument("--no-paper", action="store_true", help="leave out the paper's gains")
    e.add_argument(
        "--confidence", type=float, default=None, metavar="C",
        help="confidence of each gain set's bound on P(divergence) (default 0.999)",
    )  # fmt: skip
    e.add_argument(
        "--worst-case", type=whole, default=None, metavar="K",
        help="also search the box for each gain set's worst case, by gradient ascent from its K "
        "costliest scenarios (worst_case.json, fig_worst_case.png)",
    )  # fmt: skip
    e.set_defaults(func=cmd_evaluate)

    c = sub.add_parser(
        "config", help="print the effective config (the defaults merged with --config) as JSON"
    )
    c.add_argument("--config", default=None, help="JSON config merged over the defaults")
    c.add_argument("--plant", choices=plants.names(), help="default arm (or the config's)")
    c.set_defaults(func=cmd_config)

    b = sub.add_parser("bench", help="rollout, gradient, memory and compile benchmarks")
    b.add_argument("--quick", action="store_true", help="small sizes (well under a minute)")
    b.add_argument("--out", default="out/bench.json", help="JSON file (default out/bench.json)")
    b.set_defaults(func=cmd_bench)

    x = sub.add_parser(
        "export", help="write a gain file's sampled-data controller as C99 (docs/export.md)"
    )
    x.add_argument("--gains", required=True, metavar="FILE", help="gain-set file from dobjax tune")
    x.add_argument("--out", required=True, metavar="DIR", help="output folder")
    x.add_argument(
        "--period", type=float, default=None, metavar="SECONDS",
        help="the control period, for a gain file tuned without simulation.control_period",
    )  # fmt: skip
    x.add_argument("--samples", type=whole, default=10_000, help="golden samples (default 10000)")
    x.add_argument("--force", action="store_true", help="write into a folder that is not empty")
    x.add_argument(
        "--check", action="store_true",
        help="compile the C, replay the golden file and close the C around the plant (5 s)",
    )  # fmt: skip
    x.set_defaults(func=cmd_export)
    for name, (_, text) in DELEGATED.items():  # listed here; main() hands them their arguments
        sub.add_parser(name, help=text, add_help=False)
    return p


#: Commands with a command line of their own module (``python -m tuning.NAME`` runs it too):
#: ``dobjax NAME ...`` hands the rest of the arguments to that module's ``main``.
DELEGATED = {
    "pareto": ("tuning.pareto", "sweep one goal's bound: the trade-off curve (docs/tradeoff.md)"),
    "compare": ("tuning.compare", "run every tuning method per controller and seed, one table"),
    "deploy": ("tuning.deploy", "the tuned gains under sample rate, limits and noise"),
}


def main(argv: list[str] | None = None) -> int:
    cpu_devices()  # before the parser, whose controller choices import JAX
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] in DELEGATED:
        import importlib

        return importlib.import_module(DELEGATED[argv[0]][0]).main(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    configure_jax()
    from dobjax.design import DesignError

    try:
        return args.func(args)
    except (UserError, DesignError, OSError) as e:  # the user's doing; anything else is a bug
        print(f"dobjax {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"dobjax {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
