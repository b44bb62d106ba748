"""``dobjax reproduce``: every controller of Section 5 on the paper's scenario, with its gains.

:func:`reproduce` runs the closed loops and checks the step (numbers only); :func:`assess_claims`
turns Section 5's claims into measured statements; :func:`write_outputs` writes
``metrics.json``, ``claims.md`` and the figures. Nothing here bends a controller to make a claim
hold: a claim that fails is reported as failing, with the reason.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import numpy as np

import dobjax
from dobjax import paper
from tuning import config, io, programs, tasks

#: Metrics written per controller, in this order.
METRIC_FIELDS = (
    "rms_error",
    "rms_error_after_1s",
    "mean_error_after_1s",
    "max_abs_error",
    "rms_control",
    "control_variation_per_s",
)


_NOT_IN_TABLE = ("mean_error_after_1s", "max_abs_error")

#: The actuator's metrics, also written per controller (after METRIC_FIELDS; neither in the
#: table nor in the step-change check): the peak |u| of the samples and the share of the horizon
#: at a limit (0 here: the paper's setups have no actuator limit).
ACTUATOR_FIELDS = ("max_abs_control", "saturated_fraction")


class Result(NamedTuple):
    name: str
    description: str
    dt: float
    trajectory: dobjax.Trajectory  # numpy leaves
    metrics: dict[str, Any]  # plain Python numbers and lists
    step_change: float | None  # largest relative change of any metric when dt is quartered


def _to_numpy(tree):
    return jax.tree.map(np.asarray, tree)


def _metrics_dict(m: dobjax.Metrics) -> dict[str, Any]:
    """Plain numbers; a diverged run's metrics are None: they describe no valid trajectory."""
    diverged = bool(m.diverged)
    out = {}
    for f in (*METRIC_FIELDS, *ACTUATOR_FIELDS):
        v = np.asarray(getattr(m, f))
        # None, not NaN: a diverged run, or "after 1 s" on a horizon shorter than 1 s.
        out[f] = None if diverged or not np.all(np.isfinite(v)) else v.tolist()
    out["diverged"] = diverged
    return out


def _relative_change(a: dobjax.Metrics, b: dobjax.Metrics) -> float:
    worst = 0.0
    for f in METRIC_FIELDS:
        x, y = np.asarray(getattr(a, f)), np.asarray(getattr(b, f))
        scale = np.maximum(np.abs(y), 1e-12 * np.max(np.abs(y)) + 1e-300)
        worst = max(worst, float(np.max(np.abs(x - y) / scale)))
    return worst


def run_setup(setup: paper.Setup, scenario, dt: float, horizon: float = paper.HORIZON, plant=None):
    """One jitted rollout and its metrics (on ``plant``, the arm by default)."""

    from tuning.problem import Rollout

    loop = (
        dobjax.ClosedLoop(setup.controller)
        if plant is None
        else dobjax.ClosedLoop(setup.controller, plant)
    )
    rollout = Rollout(loop, horizon, dt)

    @functools.partial(jax.jit, compiler_options=programs.quick_compile_options())
    def run(gains, scenario):
        traj = rollout(gains, scenario)
        return traj, dobjax.compute_metrics(traj, inputs=True)

    return run(setup.gains, scenario)


def reproduce(
    setups: dict[str, paper.Setup] | None = None,
    scenario=None,
    *,
    horizon: float = paper.HORIZON,
    check_step: bool = True,
    progress=None,
    plant=None,
) -> dict[str, Result]:
    """Runs every setup on the scenario (on ``plant``, the arm by default); with
    ``check_step`` also at a quarter of its step."""
    setups = paper.setups() if setups is None else setups
    scenario = paper.scenario() if scenario is None else scenario
    results = {}
    for name, setup in setups.items():
        if progress is not None:
            progress(name)
        traj, m = run_setup(setup, scenario, setup.dt, horizon, plant)
        change = None
        if check_step and not bool(m.diverged):
            _, m_fine = run_setup(setup, scenario, setup.dt / 4, horizon, plant)
            change = _relative_change(m, m_fine)
        results[name] = Result(
            name, setup.description, setup.dt, _to_numpy(traj), _metrics_dict(m), change
        )
    return results


class Claim(NamedTuple):
    claim: str  # the paper's claim, in words
    test: str  # how it is tested here
    numbers: str  # the measured numbers
    holds: bool
    why: str  # the explanation, most of all when it does not hold


def _fmt(v) -> str:
    return "[" + ", ".join(f"{x:.4g}" for x in v) + "]"


def assess_claims(results: dict[str, Result]) -> list[Claim]:
    """Section 5's claims as measured statements on ``results`` (needs the default setups)."""
    m = {k: r.metrics for k, r in results.items()}
    ct, ad, smc, dob, unc = (
        m["computed_torque"],
        m["adaptive"],
        m["sliding_mode"],
        m["dob"],
        m["dob_uncorrected"],
    )
    after = "rms_error_after_1s"
    claims = []
    if any(x[after] is None and not x["diverged"] for x in (ct, ad, smc, dob, unc)):
        return claims  # a horizon of 1 s or less has no "after 1 s" part to judge

    th = np.asarray(results["adaptive"].trajectory.estimate)[-1]
    true = np.array(
        [
            [paper.TRUE_PARAMS.alpha_s, paper.TRUE_PARAMS.alpha_f, paper.TRUE_PARAMS.alpha_m],
            [paper.TRUE_PARAMS.k_s, paper.TRUE_PARAMS.k_f, paper.TRUE_PARAMS.k_m],
        ]
    )
    fails = ad["diverged"] or all(a > c for a, c in zip(ad[after], ct[after], strict=True))
    claims.append(
        Claim(
            claim="Adaptive control fails to drive the system to the desired trajectory under "
            "external disturbances, because the parameter estimation does not work properly.",
            test="'fails' = diverged, or RMS error after 1 s worse than plain computed torque "
            "on both axes; the estimates are compared with the true parameters.",
            numbers=f"adaptive RMS error after 1 s {_fmt(ad[after])} vs computed torque "
            f"{_fmt(ct[after])} and DOB {_fmt(dob[after])}; final estimates [s, f, m] per axis "
            f"{_fmt(th[0])}, {_fmt(th[1])} vs true {_fmt(true[0])}, {_fmt(true[1])}.",
            holds=bool(fails),
            why="The estimates do not converge to the true parameters (that part holds), but "
            "the tracking does not fail: the adaptive controller has the smallest tracking error "
            "of all here, at the price of the roughest control. Its adaptation is fast "
            "(closed-loop Jacobian eigenvalues up to about 1e3 1/s along this run) and the "
            "drifting estimates absorb the disturbances. The paper's P = 0.1 is read as 0.1 I "
            "(docs/conventions.md#adaptive)."
            if not fails
            else "The adaptive loop does not track under the disturbances.",
        )
    )

    smc_ok = (not smc["diverged"]) and all(
        s < 2.0 * d for s, d in zip(smc[after], dob[after], strict=True)
    )
    chatter = (not smc["diverged"]) and all(
        s > 2.0 * d
        for s, d in zip(smc["control_variation_per_s"], dob["control_variation_per_s"], strict=True)
    )
    t_div = float(results["sliding_mode"].trajectory.diverged_at)
    claims.append(
        Claim(
            claim="Sliding-mode control tracks adequately (except the arm extension rate), but its "
            "control chatters excessively.",
            test="'adequate' = not diverged and RMS error after 1 s within twice the DOB's on both "
            "axes; 'chatters' = control variation per second more than twice the DOB's.",
            numbers=(
                f"SMC diverged at t = {t_div:.3f} s (arm length beyond the 100 m bound)."
                if smc["diverged"]
                else f"SMC RMS error after 1 s {_fmt(smc[after])} vs DOB {_fmt(dob[after])}; "
                f"control variation {_fmt(smc['control_variation_per_s'])} vs DOB "
                f"{_fmt(dob['control_variation_per_s'])} per s."
            ),
            holds=bool(smc_ok and chatter),
            why="With the nominal-model inverse the true input gain is 0.35 of the nominal one, "
            "so the switching gain kappa = 25 acts as about 8.75 outside the boundary layer. That "
            "does not cover the uncertainty (the disturbances alone reach 60 and 40), and in the "
            "length axis the uncancelled part of the centrifugal term, 0.65 phi'^2 l, grows "
            "with l: the error leaves the layer and l grows exponentially. With a continuous "
            "boundary-layer law there is no chattering in continuous time."
            if smc["diverged"]
            else "",
        )
    )

    better = smc["diverged"] or all(d < s for d, s in zip(dob[after], smc[after], strict=True))
    smoother = smc["diverged"] or all(
        d < s
        for d, s in zip(dob["control_variation_per_s"], smc["control_variation_per_s"], strict=True)
    )
    vs_ct = all(d < c for d, c in zip(dob[after], ct[after], strict=True))
    claims.append(
        Claim(
            claim="The DOB tracks better than sliding-mode control, with a smoother control "
            "(superior tracking overall).",
            test="DOB RMS error after 1 s below SMC's on both axes and control variation below "
            "SMC's; also compared with the computed-torque baseline it enhances.",
            numbers=f"DOB RMS error after 1 s {_fmt(dob[after])}, control variation "
            f"{_fmt(dob['control_variation_per_s'])} per s; SMC "
            + ("diverged" if smc["diverged"] else _fmt(smc[after]))
            + f"; computed torque {_fmt(ct[after])}; adaptive {_fmt(ad[after])}.",
            holds=bool(better and smoother),
            why=("It holds against SMC only because SMC diverges. " if smc["diverged"] else "")
            + (
                "Against computed torque the DOB is better on both axes. "
                if vs_ct
                else "Against computed torque the DOB improves l but not phi: with observer poles "
                "(-6, -8) and Q = 20 I the estimate has a bandwidth near 1 Hz, so the 1 Hz part "
                "of the disturbance is estimated with a large phase lag and the 10 Hz part "
                "not at all. "
            )
            + "It is not superior to the adaptive controller in tracking here.",
        )
    )

    ratio = unc[after][1] / dob[after][1]
    steady = abs(unc["mean_error_after_1s"][1]) > abs(dob["mean_error_after_1s"][1])
    holds = ratio > 1.2 and steady
    claims.append(
        Claim(
            claim="Without the correction a steady-state error remains in the length tracking; the "
            "correction eliminates it.",
            test="length-axis mean error over t >= 1 s (the steady part) and RMS error after 1 s, "
            "DOB without vs with correction.",
            numbers=f"l mean error after 1 s: without {unc['mean_error_after_1s'][1]:.4g} m, with "
            f"{dob['mean_error_after_1s'][1]:.4g} m; l RMS error after 1 s: without "
            f"{unc[after][1]:.4g} m, with {dob[after][1]:.4g} m ({ratio:.2f}x).",
            holds=bool(holds),
            why="The uncorrected estimate follows -B^T P e alone, whose slowest mode has a time "
            "constant of about 230 s for the paper's P (eigenvalue -0.0043), so within 5 s it "
            "estimates almost nothing and the controller behaves like plain computed torque; the "
            "correction -K_o e supplies the estimate at once.",
        )
    )
    return claims


def claims_markdown(claims: list[Claim]) -> str:
    lines = ["# Section 5's claims, tested", ""]
    lines.append("Produced by `dobjax reproduce`; numbers from the paper's scenario and gains.")
    lines.append("")
    if not claims:
        lines.append("Not assessed: the claims are judged after the first second, and this")
        lines.append("horizon is not longer than 1 s.")
        lines.append("")
    for i, c in enumerate(claims, 1):
        lines += [
            f"## {i}. {c.claim}",
            "",
            f"- **Holds:** {'yes' if c.holds else 'no'}",
            f"- **Test:** {c.test}",
            f"- **Measured:** {c.numbers}",
        ]
        if c.why:
            lines.append(f"- **Why:** {c.why}")
        lines.append("")
    return "\n".join(lines)


def metrics_document(results: dict[str, Result], derived: dict[str, Any]) -> dict[str, Any]:
    return {
        "controllers": {
            name: {
                **r.metrics,
                "description": r.description,
                "dt": r.dt,
                "step_change_when_quartered": r.step_change,
                "diverged_at": None
                if not r.metrics["diverged"]
                else float(r.trajectory.diverged_at),
            }
            for name, r in results.items()
        },
        "derived": derived,
        "scenario": {
            "horizon_s": float(next(iter(results.values())).trajectory.t[-1]),
            "g": paper.TRUE_PARAMS.g,
        },
    }


def metrics_table(results: dict[str, Result]) -> str:
    """A markdown table of the main metrics, one row per controller."""
    head = (
        "| controller | RMS error phi [rad] | RMS error l [m] | RMS after 1 s phi | l "
        "| RMS u1 [N m] | RMS u2 [N] | variation u1 [N m/s] | u2 [N/s] | diverged |"
    )
    rows = [head, "|" + "---|" * 10]
    for name, r in results.items():
        m = r.metrics
        if m["diverged"]:
            at = float(r.trajectory.diverged_at)
            rows.append(f"| {name} | diverged at t = {at:.3f} s |" + " |" * 7 + " yes |")
            continue

        def cell(key, i, m=m):
            return "n/a" if m[key] is None else f"{m[key][i]:.4g}"

        cells = [cell(k, i) for k in METRIC_FIELDS if k not in _NOT_IN_TABLE for i in (0, 1)]
        rows.append(f"| {name} | " + " | ".join(cells) + " | no |")
    return "\n".join(rows)


def derived_gains() -> dict[str, Any]:
    g = paper.dob_gains()
    return {"P": np.asarray(g.P[0]).tolist(), "K_o": np.asarray(g.K_o[0]).tolist()}


def write_outputs(out_dir, results: dict[str, Result], claims: list[Claim]) -> list[str]:
    """Writes metrics.json, claims.md and the figures into ``out_dir``; returns the paths."""
    from tuning import plots

    doc = metrics_document(results, derived_gains())
    text = io.dumps_strict(doc, indent=2) + "\n"  # before any file: it cannot fail after
    before = set(out_dir.iterdir())
    try:
        written = [
            io.write_text_atomic(out_dir / "metrics.json", text),
            io.write_text_atomic(out_dir / "claims.md", claims_markdown(claims)),
        ]
        written += plots.reproduction_figures(out_dir, results)
    except BaseException:  # an error leaves none of this run's files
        for p in set(out_dir.iterdir()) - before:
            if p.is_file() and (p.name in ("metrics.json", "claims.md") or _is_figure(p.name)):
                p.unlink(missing_ok=True)
        raise
    return [str(p) for p in written]


def _is_figure(name: str) -> bool:
    return name.startswith("fig_") and name.endswith(".png")


def gain_file_scenario(doc: dict, path: str, horizon: float, error) -> Any:
    """The paper's scenario with the task of a gain file's recorded config (``dobjax reproduce
    --gains``), or None where it records none (or the default sinusoid). The task must fit the
    arm and the horizon cover it; one-line errors of class ``error``."""
    recorded = doc.get("config") if isinstance(doc, dict) else None
    if not isinstance(recorded, dict) or "task" not in recorded:
        return None
    try:
        cfg = config.load(None, recorded)
    except config.ConfigError as e:
        raise error(f"gain file '{path}': its recorded config: {e}") from None
    base = paper.scenario()
    scenario = task_scenario(base, cfg, horizon, error, f"the task of gain file '{path}'")
    return None if scenario is base else scenario


def task_scenario(base, cfg, horizon: float, error, what: str):
    """``base`` with the task of a validated config (unchanged where it has none); a task the
    horizon does not cover, or whose reference leaves the plant's valid region
    (:func:`tuning.tasks.check_config`), is a one-line ``error`` naming ``what``."""
    ref, terms = cfg.parsed["task.reference"], cfg.parsed["task.disturbance"]
    if ref is None and not terms:
        return base
    end = tasks.end_time(ref, terms)
    if end > horizon + 1e-12:
        raise error(f"--horizon {horizon:g} does not cover {what}, which runs to t = {end:g} s")
    try:
        tasks.check_config(cfg, error)
    except error as e:
        raise error(f"{what}: {e}") from None
    return tasks.apply(base, ref, terms)


# -- another plant: the paper's designs on a plant of the config (docs/plants.md) -------------


def plant_setups(plant, dt: float) -> dict[str, paper.Setup]:
    """Every controller that has a start on ``plant`` (a config's ``"plant"``: a name or
    ``{"urdf": path}``), with that start: the paper's per-axis design (docs/plants.md,
    docs/urdf.md#start-gains) on the plant's nominal model, at the step ``dt``."""
    from tuning import registry

    out = {}
    for name in registry.NAMES:
        if registry.available(name, plant):
            entry = registry.get(name)
            out[name] = paper.Setup(
                registry.controller(name, plant=plant), registry.paper_gains(name, plant),
                f"{entry.display} with the paper's per-axis design", dt,
            )  # fmt: skip
    return out


def plant_metrics_table(results: dict[str, Result], labels: list[str]) -> str:
    """A markdown table of the main metrics on a plant with ``labels`` for its axes."""
    n = len(labels)
    cols = [f"RMS error {a}" for a in labels] + [f"RMS u{i + 1}" for i in range(n)]
    rows = ["| controller | " + " | ".join(cols) + " | diverged |", "|" + "---|" * (len(cols) + 2)]
    for name, r in results.items():
        m = r.metrics
        if m["diverged"]:
            at = float(r.trajectory.diverged_at)
            rows.append(
                f"| {name} | diverged at t = {at:.3f} s |" + " |" * (len(cols) - 1) + " yes |"
            )
            continue
        cells = [f"{v:.4g}" for k in ("rms_error", "rms_control") for v in m[k]]
        rows.append(f"| {name} | " + " | ".join(cells) + " | no |")
    return "\n".join(rows)


def write_plant_outputs(out_dir, results: dict[str, Result], plant) -> list[str]:
    """Writes metrics.json of a run on another plant into ``out_dir`` (no claims, which are
    Section 5's, and no figures, which are the arm's); returns the path."""
    doc = {
        "plant": plant,
        "controllers": {
            name: {
                **r.metrics, "description": r.description, "dt": r.dt,
                "step_change_when_quartered": r.step_change,
                "diverged_at": float(r.trajectory.diverged_at) if r.metrics["diverged"] else None,
            }
            for name, r in results.items()
        },
        "scenario": {"horizon_s": float(next(iter(results.values())).trajectory.t[-1])},
    }  # fmt: skip
    text = io.dumps_strict(doc, indent=2) + "\n"
    return [str(io.write_text_atomic(out_dir / "metrics.json", text))]
