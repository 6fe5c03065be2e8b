"""Plots and the summary table of closed-loop runs (RunResult), for the demo and the suite."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from deepc_ros.core.metrics import CRITICAL_BAND

#: The real-time budget drawn on the solve-time histogram [s] (one period).
BUDGET = 0.05


def write_plots(runs, out: Path, sc) -> list[Path]:
    """The five PNGs: trajectory, error, commands, solve times, chassis spectrum."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []

    def save(fig, name):
        path = out / name
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        files.append(path)

    fig, ax = plt.subplots(figsize=(6, 5.5))
    ref = runs[0].ref
    ax.plot(ref[:, 0], ref[:, 1], "k--", lw=1.5, label="reference")
    for r in runs:
        ax.plot(r.xz[:, 0], r.xz[:, 1], lw=1.2, label=r.name)
    ax.set(
        xlabel="x [m] (cabin frame)",
        ylabel="z [m]",
        aspect="equal",
        title=f"{sc.dof}-DOF shovel trajectory, R = {sc.radius:g} m, T = {sc.period:g} s",
    )
    ax.legend()
    save(fig, "trajectory_xz.png")

    fig, ax = plt.subplots(figsize=(8, 3.5))
    for r in runs:
        ax.plot(r.t - r.t[0], np.linalg.norm(r.xz - r.ref, axis=1), lw=1, label=r.name)
    ax.set(xlabel="t [s]", ylabel="|y - r| [m]", title="tracking error (true shovel point)")
    ax.legend()
    save(fig, "tracking_error.png")

    fig, axes = plt.subplots(len(runs), 1, figsize=(8, 2.6 * len(runs)), squeeze=False)
    for ax, r in zip(axes[:, 0], runs, strict=True):
        for j, name in enumerate(r.joints):
            ax.plot(r.t - r.t[0], r.u[:, j], lw=1, label=name)
        ax.set(ylabel="[rad/s, m/s]", title=f"{r.name}: joint velocity commands")
        ax.legend(loc="upper right", ncol=4, fontsize=8)
    axes[-1, 0].set_xlabel("t [s]")
    save(fig, "joint_velocity_commands.png")

    fig, ax = plt.subplots(figsize=(7, 3.5))
    for r in runs:
        if r.solve_times.size:
            ax.hist(r.solve_times * 1e3, bins=40, alpha=0.6, label=r.name)
    ax.axvline(BUDGET * 1e3, color="r", ls="--", label="50 ms budget")
    ax.set(xlabel="solve time [ms]", ylabel="solves", title="solver time per control tick")
    ax.legend()
    save(fig, "solve_time_histogram.png")

    fig, ax = plt.subplots(figsize=(7, 3.5))
    for r in runs:
        a = r.acc - r.acc.mean(axis=0)
        dt = float(np.median(np.diff(r.t)))
        f = np.fft.rfftfreq(a.shape[0], dt)
        amp = np.sqrt(np.sum(np.abs(np.fft.rfft(a, axis=0)) ** 2, axis=1)) * 2 / a.shape[0]
        ax.semilogy(f[1:], amp[1:] + 1e-12, lw=1, label=r.name)
    ax.axvspan(*CRITICAL_BAND, color="orange", alpha=0.25, label="1-2 Hz (leg modes)")
    ax.set(xlabel="f [Hz]", ylabel="|a| [m/s²]", title="chassis acceleration spectrum")
    ax.legend()
    save(fig, "chassis_acceleration_spectrum.png")
    return files


# --- output ------------------------------------------------------------------------------------
COLUMNS = (
    ("c_prec", "c_prec [m]", 1.0, "{:.4f}"),
    ("e_max", "e_max [m]", 1.0, "{:.4f}"),
    ("c_obj", "c_obj", 1.0, "{:.4g}"),
    ("t_solve_avg", "t_solve avg [ms]", 1e3, "{:.1f}"),
    ("t_solve_p99", "p99 [ms]", 1e3, "{:.1f}"),
    ("band_energy_1_2hz", "1-2 Hz energy", 1.0, "{:.3g}"),
    ("fallbacks", "fallbacks", 1.0, "{}"),
)


def summary_table(runs) -> str:
    """Markdown table of the runs' metrics."""
    head = "| controller | " + " | ".join(c[1] for c in COLUMNS) + " |"
    rule = "|---" * (len(COLUMNS) + 1) + "|"
    rows = [head, rule]
    for r in runs:
        cells = []
        for key, _, scale, fmt in COLUMNS:
            v = r.metrics.get(key, float("nan"))
            if isinstance(v, float):
                v = v * scale if math.isfinite(v) else v
            cells.append(fmt.format(v) if not (isinstance(v, float) and math.isnan(v)) else "-")
        rows.append(f"| {r.name} | " + " | ".join(cells) + " |")
    return "\n".join(rows)
