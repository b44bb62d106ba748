"""``dobjax tune``: the tuning job, from config to gain-set file.

:func:`tune` builds the config's :class:`~tuning.problem.Problem` (the loop, the training and
held-out batches, the parameterisation, the objective and the goals), starts from the paper's
gains (or a gain-set file), runs the config's plan of stages (:mod:`tuning.stages`: the method of
:mod:`tuning.methods` under the one driver, after the ideal loop with
``training.continuation``, round after round with ``training.worst_case_rounds``), and evaluates
the starting and the tuned gains on the held-out batch, the tuned ones also at a quarter of the
step (:func:`document`). It returns the gain-set document; the caller writes it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, NamedTuple

from tuning import gainset, plants, stages
from tuning import robust as robustlib
from tuning.driver import CheckpointError, InfeasibleStart  # noqa: F401 - the errors of tune
from tuning.problem import Problem, keys  # noqa: F401 - keys: the batches' seeds
from tuning.schema import Config
from tuning.stages import checkpoint_path, progress_steps, stage_path  # noqa: F401


class Job(NamedTuple):
    """A finished job: the gain-set document, the final problem (with any scenarios the robust
    rounds added) and the tuned variables."""

    doc: dict[str, Any]
    problem: Problem
    z: Any


def tune(cfg: Config, *, init_z=None, out: Path, resume: bool = False, progress=None,
         stop_after: int | None = None) -> dict[str, Any]:  # fmt: skip
    """Runs the job of a validated config; see the module docstring.

    ``stop_after`` ends the running stage after that many steps without writing a result (as
    an interruption would, leaving the checkpoints): for testing ``--resume``. Returns ``{}``
    then."""
    job = run(cfg, init_z=init_z, out=out, resume=resume, progress=progress,
              stop_after=stop_after)  # fmt: skip
    return {} if job is None else job.doc


def run(cfg: Config, *, init_z=None, out: Path, resume: bool = False, progress=None,
        stop_after: int | None = None) -> Job | None:  # fmt: skip
    """:func:`tune`, returning the :class:`Job` (None when ``stop_after`` interrupted it)."""
    problem = Problem.of(cfg)
    z0 = problem.start() if init_z is None else init_z
    problem.check_start(z0)
    start_json = None if init_z is None else gainset.variables_to_json(init_z)
    plan = stages.plan(cfg, start_json)
    # the held-out report's batch, programs and start row are made while the stages tune
    with problem.prepare_report(z0) as prepared:
        result = stages.run(problem, plan, z0, out=out, resume=resume, progress=progress,
                            stop_after=stop_after)  # fmt: skip
        if result is None:
            return None
        final, z, state = result
        last = state["tunes"][-1]
        doc = final.document(last, z0, z, prepared=prepared)
    if "continuation" in state:
        doc["history"]["continuation"] = state["continuation"]
    if "certificate" in state:
        _certified(doc, state, final)
    if cfg.training.worst_case_rounds:
        rows = [
            *state["robust_rounds"],
            robustlib.round_row(final, z, len(state["robust_rounds"]), last),
        ]
        doc["history"]["robust_rounds"] = rows
        for r in range(cfg.training.worst_case_rounds):  # the earlier rounds' checkpoints go
            checkpoint_path(stages.round_path(out, r, cfg.training.worst_case_rounds)).unlink(
                missing_ok=True
            )
    return Job(doc, final, z)


def _certified(doc: dict, state: dict, problem: Problem) -> None:
    """The goals' certificate (:class:`tuning.stages.Certify`) into the document: each goal's
    ``certificate``; a chance goal ``met`` by it alone; the run's reason ``goal_unmet`` naming
    what failed (the training batch, or the certificate); the goal stages' records."""
    c = problem.cfg.certificate
    missed = []
    for i, (entry, cert) in enumerate(zip(doc["goals"], state["certificate"], strict=True)):
        if "certificate" in cert:  # a chance goal: met by its certificate
            entry["certificate"] = {k: v for k, v in cert["certificate"].items() if k != "met"}
            entry["met"] = bool(cert["certificate"]["met"])
            if not entry["met"]:
                k, n, p = cert["violated"], c.scenarios, cert["certificate"]["upper"]
                missed.append(
                    f"certificate: goals[{i}] {entry['metric']} quantile (alpha "
                    f"{entry['alpha']:g}): {k} of {n} fresh scenarios (seed {c.seed}) violate "
                    f"it, P(violation) <= {p:.4g} > {1 - entry['alpha']:.4g} at confidence "
                    f"{c.confidence:g}"
                )
        else:  # the other goals: the same count, for information
            fb = cert["failure_bound"]
            entry["certificate"] = {"scenarios": fb["scenarios"], "violations": cert["violated"],
                                    "confidence": fb["confidence"], "upper": fb["upper"],
                                    "seed": c.seed}  # fmt: skip
            for key in ("mean", "mean_ci99", "mean_over_bound"):
                if key in cert:
                    entry["certificate"][key] = cert[key]
    h = doc["history"]
    training_reason = h.get("reason") if str(h.get("reason", "")).startswith("goal_unmet") else None
    if missed:
        h.setdefault("method_reason", h.get("reason"))
        h["reason"] = "goal_unmet: " + "; ".join(
            ([training_reason[len("goal_unmet: "):] + " (training batch)"] if training_reason
             else []) + missed
        )  # fmt: skip
    kept = ("unconstrained_summary", "starts", "goal_rounds", "goal_tunes")
    h["goal_stages"] = {k: state[k] for k in kept if k in state}


def stages_of(cfg: Config) -> int:
    """The tunes a job runs (the progress of a whole job is this times :func:`progress_steps`):
    two with ``training.continuation``, one per robust round and the first
    (``training.worst_case_rounds``), else one."""
    return sum(isinstance(s, stages.Tune) for s in stages.plan(cfg))


def report(doc: dict[str, Any]) -> str:
    """A short markdown table: held-out metrics of the starting and the tuned gains."""
    h = doc["heldout"]

    def fmt(v):
        return "n/a" if v is None else ", ".join(f"{x:.4g}" for x in v)

    spec = plants.get(doc.get("plant", "arm"))
    axes, controls = ", ".join(spec.axis_labels), ", ".join(spec.input_labels)
    rates = ", ".join(spec.rate_labels)
    rows = [
        f"| gains | mean RMS error ({axes}) | RMS control ({controls}) | variation ({rates}) "
        f"| peak control ({controls}) | saturated fraction | diverged |",
        "|---|---|---|---|---|---|---|",
    ]
    for label, key in (
        ("start", "start"),
        ("tuned", "tuned"),
        ("tuned, dt/4", "tuned_quarter_step"),
    ):
        m = h[key]
        rows.append(
            f"| {label} | {fmt(m['rms_error'])} | {fmt(m['rms_control'])} "
            f"| {fmt(m['control_variation_per_s'])} | {fmt(m.get('max_abs_control'))} "
            f"| {fmt(m.get('saturated_fraction'))} | {m['diverged']}/{m['n']} |"
        )
    if doc.get("goals"):
        rows += ["", "| goal | bound | training | held-out | met |", "|---|---|---|---|---|"]
        for g in doc["goals"]:
            label = g["metric"] + " " + g["stat"]
            rows.append(
                f"| {label} | {fmt(g['bound'])} | {fmt(g['training'])} | {fmt(g['heldout'])} "
                f"| {'yes' if g['met'] else 'no'} |"
            )
    reason = doc.get("history", {}).get("reason")
    if isinstance(reason, str) and reason.startswith("goal_unmet"):
        rows += ["", f"the tuner could not meet every goal: {reason}"]
    change = h["rms_error_change_at_quarter_step"]
    rows.append("")
    rows.append(
        "held-out RMS error change at a quarter of the step: "
        + ("n/a" if change is None else f"{100 * change:.3g}%")
    )
    return "\n".join(rows)
