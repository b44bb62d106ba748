"""Figures in the spirit of the paper's Figs. 3-6 (PNG, matplotlib's Agg backend)."""

from __future__ import annotations

import io as _io
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from tuning import io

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
    axs[0].legend(fontsize=7, loc="upper right")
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
    axs[0].legend(fontsize=7, loc="upper right")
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
    axs[0].legend(fontsize=7, loc="upper right")
    axs[0].set_title(title)
    return _save(fig, path)


def reproduction_figures(out_dir: Path, results) -> list[Path]:
    all_names = [n for n in ("computed_torque", "adaptive", "sliding_mode", "dob") if n in results]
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
