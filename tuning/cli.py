"""The ``dobjax`` command line: a thin layer over :mod:`tuning` and :mod:`dobjax`.

Every failure the user can cause (bad arguments, files, infeasible gains) ends in one line on
stderr naming the problem and exit code 2, without a traceback or a half-written file.
"""

from __future__ import annotations

import argparse
import sys
import time


class UsageError(Exception):
    """A problem with what the user asked for; reported in one line, exit code 2."""


def _enable_x64():
    import jax

    jax.config.update("jax_enable_x64", True)


def cmd_reproduce(args) -> int:
    from tuning import io, reproduce

    out = io.prepare_out_dir(args.out)
    t0 = time.perf_counter()
    if not args.horizon > 0:
        raise UsageError(f"--horizon must be positive, got {args.horizon}")
    results = reproduce.reproduce(
        horizon=args.horizon,
        check_step=not args.no_step_check,
        progress=lambda name: print(f"  simulating {name} ...", file=sys.stderr, flush=True),
    )
    claims = reproduce.assess_claims(results)
    written = reproduce.write_outputs(out, results, claims)
    print(reproduce.metrics_table(results))
    print()
    for c in claims:
        print(f"- [{'holds' if c.holds else 'does not hold'}] {c.claim}")
    print()
    print(f"wrote {len(written)} files to {out} in {time.perf_counter() - t0:.1f} s")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="dobjax", description="Disturbance-observer-based tracking control in JAX."
    )
    sub = p.add_subparsers(dest="command", required=True)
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
    r.set_defaults(func=cmd_reproduce)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    _enable_x64()
    from dobjax.design import DesignError

    try:
        return args.func(args)
    except (UsageError, ValueError, DesignError, OSError) as e:
        print(f"dobjax {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"dobjax {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
