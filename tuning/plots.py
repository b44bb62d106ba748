"""Figures in the spirit of the paper's Figs. 3-6 (PNG, matplotlib's Agg backend)."""

from __future__ import annotations

import io as _io
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from tuning import io, registry

AXES = ("phi [rad]", "l [m]")
STYLE = {
    "computed_torque": dict(color="0.5", lw=1.0),
    "adaptive": dict(color="tab:green", lw=1.0),
    "sliding_mode": dict(color="tab:red", lw=1.0),
    "dob": dict(color="tab:blue", lw=1.2),
    "dob_uncorrected": dict(color="tab:orange", lw=1.0),
}


def _save(fig, path: Path) -> Path:
    buf = _io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    return io.write_bytes_atomic(path, buf.getvalue())


def _legend(ax, **kw) -> None:
    """A legend if anything was drawn with a label (else matplotlib warns: every scenario
    diverged, say)."""
    if ax.get_legend_handles_labels()[0]:
        ax.legend(**kw)


def _valid(r):
    """Samples up to divergence (the frozen tail after it is not shown)."""
    t = r.trajectory.t
    keep = t <= float(r.trajectory.diverged_at)
    return keep


def _label(r):
    return r.name + (
        f" (diverged at {float(r.trajectory.diverged_at):.2f} s)" if r.metrics["diverged"] else ""
    )


def tracking_figure(results, names, path, title):
    fig, axs = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    ref_done = False
    for name in names:
        r = results[name]
        k = _valid(r)
        tr = r.trajectory
        for i, col in enumerate((0, 2)):
            if not ref_done:
                axs[i].plot(tr.t, tr.reference.q[:, i], "k--", lw=1.0, label="reference")
            y = tr.x[k, col]
            axs[i].plot(tr.t[k], y, label=_label(r), **STYLE.get(name, {}))
        ref_done = True
    for i in range(2):
        axs[i].set_ylabel(AXES[i])
        axs[i].grid(alpha=0.3)
    axs[1].set_ylim(0.0, 2.0)
    axs[0].set_ylim(0.0, 2 * np.pi)
    axs[1].set_xlabel("t [s]")
    _legend(axs[0], fontsize=7, loc="upper right")
    axs[0].set_title(title)
    return _save(fig, path)


def error_figure(results, names, path, title, ylim=None):
    fig, axs = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for name in names:
        r = results[name]
        k = _valid(r)
        tr = r.trajectory
        for i, col in enumerate((0, 2)):
            e = tr.x[k, col] - tr.reference.q[k, i]
            axs[i].plot(tr.t[k], e, label=_label(r), **STYLE.get(name, {}))
    for i in range(2):
        axs[i].set_ylabel("error " + AXES[i])
        axs[i].grid(alpha=0.3)
        if ylim is not None:
            axs[i].set_ylim(-ylim[i], ylim[i])
    axs[1].set_xlabel("t [s]")
    _legend(axs[0], fontsize=7, loc="upper right")
    axs[0].set_title(title)
    return _save(fig, path)


def control_figure(results, names, path, title):
    fig, axs = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for name in names:
        r = results[name]
        k = _valid(r)
        tr = r.trajectory
        for i in range(2):
            axs[i].plot(tr.t[k], tr.u[k, i], label=_label(r), **STYLE.get(name, {}))
    for i, lab in enumerate(("u1", "u2")):
        axs[i].set_ylabel(lab)
        axs[i].grid(alpha=0.3)
        axs[i].set_ylim(-1500, 1500)
    axs[1].set_xlabel("t [s]")
    _legend(axs[0], fontsize=7, loc="upper right")
    axs[0].set_title(title)
    return _save(fig, path)


def reproduction_figures(out_dir: Path, results) -> list[Path]:
    all_names = [n for n in results if n in registry.CONTROLLERS]  # in the order of the runs
    return [
        tracking_figure(
            results,
            all_names,
            out_dir / "fig_tracking.png",
            "Tracking of phi and l (cf. Figs. 3-4)",
        ),
        error_figure(
            results,
            all_names,
            out_dir / "fig_errors.png",
            "Tracking errors (cf. Fig. 5)",
            ylim=(1.0, 1.0),
        ),
        control_figure(
            results, all_names, out_dir / "fig_control.png", "Control signals (cf. Figs. 4-5)"
        ),
        error_figure(
            results,
            ["dob", "dob_uncorrected"],
            out_dir / "fig_dob_correction.png",
            "DOB with and without the estimation correction (cf. Fig. 6)",
        ),
    ]


# ----------------------------------------------------------------------------- dobjax evaluate

_EVAL_COLORS = ("0.35", "tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple")


def _color(i: int) -> str:
    return _EVAL_COLORS[i % len(_EVAL_COLORS)]


def rms_distribution_figure(path: Path, sets, axes=AXES) -> Path:
    """Histograms (log-spaced bins) of the per-axis RMS error of each gain set.

    ``sets``: ``(label, rms_error (m, n) of the non-diverged scenarios, number diverged)``;
    ``axes``: a label per axis (the arm's by default).
    """
    fig, axs = plt.subplots(1, len(axes), figsize=(5 * len(axes), 3.8), squeeze=False)
    axs = axs[0]
    for a in range(len(axes)):
        vals = [v[:, a] for _, v, _ in sets if len(v)]
        vals = [v[v > 0] for v in vals]
        allv = np.concatenate(vals) if vals else np.array([1.0])
        if allv.size == 0:
            allv = np.array([1.0])
        lo, hi = np.log10(allv.min()), np.log10(allv.max())
        if hi - lo < 1e-6:
            lo, hi = lo - 0.5, hi + 0.5
        bins = np.logspace(lo, hi, 60)
        for i, (label, v, nd) in enumerate(sets):
            n = len(v) + nd
            lab = f"{label} ({nd}/{n} diverged)" if nd else label
            if len(v):
                axs[a].hist(v[:, a], bins=bins, histtype="step", lw=1.4, color=_color(i), label=lab)
                axs[a].axvline(np.median(v[:, a]), color=_color(i), lw=0.8, ls="--")
        if not any(len(v) for _, v, _ in sets):
            axs[a].text(0.5, 0.5, "every scenario diverged", ha="center", va="center",
                        transform=axs[a].transAxes)  # fmt: skip
        axs[a].set_xscale("log")
        axs[a].set_xlabel(f"RMS error {axes[a]}")
        axs[a].set_ylabel("scenarios")
        axs[a].grid(alpha=0.3)
    _legend(axs[0], fontsize=7)
    fig.suptitle(
        "Distribution of the RMS tracking error per gain set (dashed: median)", fontsize=10
    )
    return _save(fig, path)


def influence_figure(path: Path, sets, max_points: int = 2000) -> Path:
    """Weighted RMS error against each gain set's most influential parameter.

    ``sets``: ``(label, parameter name, x, weighted RMS error, Spearman rho)``.
    """
    fig, axs = plt.subplots(1, len(sets), figsize=(4.2 * len(sets), 3.6), squeeze=False)
    for i, (label, name, x, y, rho) in enumerate(sets):
        ax = axs[0, i]
        step = max(1, len(x) // max_points)
        ax.scatter(x[::step], y[::step], s=3, alpha=0.5, color=_color(i))
        ax.set_yscale("log")
        ax.set_xlabel(name)
        ax.set_title(f"{label}: Spearman {rho:+.2f}", fontsize=9)
        ax.grid(alpha=0.3)
    axs[0, 0].set_ylabel("weighted RMS error")
    fig.suptitle("Error against the most influential parameter", fontsize=10)
    return _save(fig, path)


def worst_figure(path: Path, worst, axes=AXES) -> Path:
    """Tracking errors and controls of each gain set's worst scenario (up to a divergence).

    ``worst``: ``(label, scenario index, Trajectory)`` with host arrays; ``axes``: a label per
    axis (the arm's by default).
    """
    n = len(axes)
    fig, axs = plt.subplots(2, n, figsize=(5.5 * n, 6), sharex=True, squeeze=False)
    for i, (label, index, tr) in enumerate(worst):
        keep = tr.t <= float(tr.diverged_at)
        lab = f"{label}: scenario {index}"
        if bool(tr.diverged):
            lab += f" (diverged at {float(tr.diverged_at):.3g} s)"
        for a in range(n):
            e = tr.x[keep, 2 * a] - tr.reference.q[keep, a]
            axs[0, a].plot(tr.t[keep], e, color=_color(i), lw=1.0, label=lab)
            axs[1, a].plot(tr.t[keep], tr.u[keep, a], color=_color(i), lw=0.8)
    for a in range(n):
        axs[0, a].set_ylabel(f"error {axes[a]}")
        axs[1, a].set_ylabel(f"u{a + 1}")
        axs[1, a].set_xlabel("t [s]")
        for r in range(2):
            axs[r, a].grid(alpha=0.3)
    _legend(axs[0, 0], fontsize=7)
    fig.suptitle("Worst scenario of each gain set", fontsize=10)
    return _save(fig, path)
