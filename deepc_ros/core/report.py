"""Markdown report with PNG plots of a Hankel data set (written by ``build_hankel --report``).

Four plots: the windows' time series, the x-z coverage with the reference drawn over it (each
reference point coloured by its coverage), the singular values of the Hankel matrices, and
the fitness scores. Uses matplotlib's object API (``Figure``, Agg canvas): no pyplot, no
display, no global state. No ROS.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from deepc_ros.core.channels import unit_of
from deepc_ros.core.fitness import DEFAULT_COVERAGE_RADIUS, FitnessScores, nearest_distances
from deepc_ros.core.hankel import HankelData
from deepc_ros.core.resample import AlignedWindow

PLOTS = {
    "timeseries": "timeseries.png",
    "coverage": "coverage.png",
    "singular_values": "singular_values.png",
    "fitness": "fitness.png",
}


def _unit(name: str, rate: bool) -> str:
    try:
        return unit_of(name, rate=rate)
    except ValueError:
        return ""


def _label(w: AlignedWindow) -> str:
    return f"{Path(w.source).name} {w.start:g}-{w.stop:g} s"


def plot_timeseries(path: Path, windows: Sequence[AlignedWindow], inputs, outputs) -> Path:
    """One panel per channel (inputs first), every window in its own colour, bag time on x."""
    names = [(n, True) for n in inputs] + [(n, False) for n in outputs]
    fig = Figure(figsize=(10, 1.8 * len(names) + 0.6), layout="constrained")
    axes = fig.subplots(len(names), 1, sharex=False, squeeze=False)[:, 0]
    for ax, (name, is_input) in zip(axes, names, strict=True):
        k = list(inputs).index(name) if is_input else list(outputs).index(name)
        for i, w in enumerate(windows):
            series = w.u[:, k] if is_input else w.y[:, k]
            ax.plot(w.t, series, color=f"C{i % 10}", lw=1.0, label=_label(w))
        kind = "input (command)" if is_input else "output"
        ax.set_ylabel(f"{name} [{_unit(name, is_input)}]")
        ax.set_title(f"{kind} {name}", fontsize=9, loc="left")
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("time from bag start [s]")
    axes[0].legend(fontsize=7, loc="upper right")
    fig.savefig(path, dpi=90)
    return path


def plot_coverage(
    path: Path,
    windows: Sequence[AlignedWindow],
    reference_points=None,
    radius: float = DEFAULT_COVERAGE_RADIUS,
) -> Path:
    """Shovel points of the data (x-z, cabin frame) with the reference coloured by coverage."""
    fig = Figure(figsize=(7, 6), layout="constrained")
    ax = fig.subplots()
    data = [w.xz for w in windows if w.xz is not None]
    for i, w in enumerate(windows):
        if w.xz is not None:
            ax.plot(w.xz[:, 0], w.xz[:, 1], color=f"C{i % 10}", lw=0.8, alpha=0.8, label=_label(w))
    if reference_points is not None:
        ref = np.asarray(reference_points, dtype=float)
        ax.plot(ref[:, 0], ref[:, 1], "k--", lw=1.0, label="reference")
        if data:
            d = nearest_distances(ref, np.vstack(data))
            c = np.exp(-0.5 * (d / radius) ** 2)
            sc = ax.scatter(
                ref[:, 0], ref[:, 1], c=c, cmap="RdYlGn", vmin=0, vmax=1, s=14, zorder=3
            )
            fig.colorbar(sc, ax=ax, label=f"coverage of the reference point (rho = {radius:g} m)")
    if not data:
        ax.text(0.5, 0.5, "no shovel_position recorded", transform=ax.transAxes, ha="center")
    ax.set_xlabel("x (forward) [m]")
    ax.set_ylabel("z (up) [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    ax.set_title("operational coverage (cabin frame)")
    fig.savefig(path, dpi=90)
    return path


def plot_singular_values(path: Path, data: HankelData, pe=None) -> Path:
    """Normalised singular values of H_L(u) = [Up; Uf] and of [Up; Yp; Uf; Yf] (log scale)."""
    fig = Figure(figsize=(7, 4), layout="constrained")
    ax = fig.subplots()
    pe = data.pe() if pe is None else pe
    s_u = np.linalg.svd(data.input_hankel(), compute_uv=False)
    s_all = np.linalg.svd(np.vstack([data.Up, data.Yp, data.Uf, data.Yf]), compute_uv=False)
    for label, s in (("H(u) = [Up; Uf]", s_u), ("[Up; Yp; Uf; Yf] (mixed units)", s_all)):
        if s.size and s[0] > 0:
            ax.semilogy(
                np.arange(1, s.size + 1), np.maximum(s / s[0], 1e-17), ".-", ms=3, label=label
            )
    if s_u.size and s_u[0] > 0 and pe.tol > 0:
        ax.axhline(
            pe.tol / s_u[0], color="r", lw=0.8, ls=":", label="rank tolerance of the PE test"
        )
    ax.axvline(pe.rows + 0.5, color="k", lw=0.6, ls="--", label=f"rows of H(u): {pe.rows}")
    ax.set_xlabel("index")
    ax.set_ylabel("singular value / largest")
    ax.set_title(f"Hankel singular values: rank H(u) {pe.rank}/{pe.rows}", fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.savefig(path, dpi=90)
    return path


def plot_fitness(path: Path, scores: FitnessScores) -> Path:
    """Bar chart of the fitness scores (missing scores drawn empty)."""
    fig = Figure(figsize=(6, 3.2), layout="constrained")
    ax = fig.subplots()
    names = ["coverage", "smoothness", "recognition", "overall"]
    values = [getattr(scores, n) for n in names]
    bars = ax.bar(
        names, [v if v is not None else 0.0 for v in values], color=["C0", "C1", "C2", "C3"]
    )
    for b, v in zip(bars, values, strict=True):
        text = "n/a" if v is None else f"{v:.2f}"
        ax.text(b.get_x() + b.get_width() / 2, (v or 0.0) + 0.02, text, ha="center", fontsize=9)
    ax.set_ylim(0, 1.1)
    ax.set_ylabel("score (1 = best)")
    ax.set_title("data fitness (thesis 5.2.1)")
    ax.grid(alpha=0.3, axis="y")
    fig.savefig(path, dpi=90)
    return path


def _fmt(v, digits=3) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def write_report(
    directory: str | Path,
    data: HankelData,
    windows: Sequence[AlignedWindow],
    scores: FitnessScores,
    reference_points=None,
    radius: float = DEFAULT_COVERAGE_RADIUS,
    artifact: str | Path | None = None,
    coverage=None,
) -> Path:
    """Write ``report.md`` and the four PNGs into `directory`; returns the Markdown path.

    `coverage`: the reference-coverage verdict (core.artifact.CoverageVerdict), if any.
    """
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    plot_timeseries(out / PLOTS["timeseries"], windows, data.input_names, data.output_names)
    plot_coverage(out / PLOTS["coverage"], windows, reference_points, radius)
    pe = data.pe()
    plot_singular_values(out / PLOTS["singular_values"], data, pe)
    plot_fitness(out / PLOTS["fitness"], scores)
    summary = data.meta if "recommended_T" in data.meta else data.summary()  # saved: in meta
    lines = [
        "# Hankel data report",
        "",
        f"Artifact: `{artifact}`" if artifact else "Artifact: (not written)",
        "",
        "## Data",
        "",
        f"- inputs: {', '.join(data.input_names)}; outputs: {', '.join(data.output_names)}",
        f"- T_ini = {data.t_ini}, N = {data.n}, dt = {data.dt:g} s, columns = {data.columns}",
        f"- hr_u = {summary['hr_u']:.2f}, hr_y = {summary['hr_y']:.2f} "
        f"(thesis sweet spot 2-2.5; one window of T = {summary['recommended_T']} samples "
        f"gives hr_y = 2.5)",
        f"- persistency of excitation: {pe.describe()}",
        "",
        "| bag | window [s] | samples |",
        "|---|---|---|",
    ]
    lines += [f"| `{w.source}` | {w.start:g} - {w.stop:g} | {w.samples} |" for w in windows]
    lines += [
        "",
        "## Data fitness",
        "",
        "| score | value | meaning |",
        "|---|---|---|",
        f"| coverage | {_fmt(scores.coverage)} | reference points near recorded shovel "
        f"points (rho = {radius:g} m) |",
        f"| smoothness | {_fmt(scores.smoothness)} | input energy below the cutoff, low jerk |",
        f"| recognition | {_fmt(scores.recognition)} | reference snippets reproduced by single "
        "data snippets |",
        f"| overall | {_fmt(scores.overall)} | mean of the available scores |",
        "",
    ]
    if coverage is not None:
        lines += [f"Coverage verdict: {coverage.describe()}.", ""]
        if not coverage.ok:
            lines += [f"**Warning**: {coverage.warning()}.", ""]
    lines += [
        "Details:",
        "",
        "```json",
        json.dumps(scores.details, indent=2),
        "```",
        "",
        "## Plots",
        "",
    ]
    lines += [f"![{k}]({v})" for k, v in PLOTS.items()]
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path
