"""`deepc_demo`: the whole chain on the simulator in one process (DESIGN.md section 9).

    deepc_demo [--dof {2,4}] [--center X Z] [--radius R] [--period S] [--duration S]
               [--noise ETA] [--seed N] [--out DIR] [--collect-duration S] [--compare]
               [--time-limit S] [--solver {osqp,dense}] [--problem {thesis,quadratic}]
               [--online-window N]

excitation + collection -> DIR/collect/ -> DIR/hankel.npz -> closed-loop DeePC on the circle
-> DIR/closed_loop/ (joint_states, shovel_position, imu, joint_velocity_commands,
reference_point) -> DIR/metrics.json and PNG plots. `--compare` adds the ARX-MPC and PID
baselines (DIR/closed_loop_arx/, DIR/closed_loop_pid/) to the metrics, plots and table.
The orchestration lives in deepc_ros.tools.pipeline.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
from pathlib import Path

import numpy as np

from deepc_ros.core.deepc import SOLVERS
from deepc_ros.core.kinematics import RECOMMENDED_CIRCLE
from deepc_ros.core.metrics import CRITICAL_BAND
from deepc_ros.tools.pipeline import (
    ONLINE_COLUMNS,
    ONLINE_EVERY,
    PROBLEMS,
    SOLVER,
    PipelineError,
    Scenario,
    caveat,
    run_scenario,
    validate,
)

PROG = "deepc_demo"
BUDGET = 0.05  # s, one control period


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2
        print(f"{PROG}: {message}", file=sys.stderr)
        sys.exit(2)


def make_parser() -> argparse.ArgumentParser:
    """The command line of section 9 plus --collect-duration and --compare."""
    p = _Parser(
        prog=PROG,
        description=__doc__.split("\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--dof", type=int, choices=(2, 4), default=2)
    p.add_argument(
        "--center",
        nargs=2,
        type=float,
        metavar=("X", "Z"),
        default=list(RECOMMENDED_CIRCLE[0]),
        help="circle centre, cabin frame [m]",
    )
    p.add_argument("--radius", type=float, default=0.5, help="circle radius [m]")
    p.add_argument("--period", type=float, default=20.0, help="seconds per lap")
    p.add_argument("--duration", type=float, default=40.0, help="closed-loop tracking [s]")
    p.add_argument("--noise", type=float, default=0.0, help="measurement noise eta (5.9)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="demo_out", help="output directory (replaced)")
    p.add_argument(
        "--collect-duration",
        type=float,
        default=60.0,
        help="length of the excitation data collection [s]",
    )
    p.add_argument("--compare", action="store_true", help="also run ARX-MPC and PID")
    p.add_argument(
        "--time-limit",
        type=float,
        default=0.045,
        help="solver deadline per tick [s] (of the 50 ms period); in lockstep a larger value "
        "makes the run independent of the machine's load",
    )
    p.add_argument(
        "--solver",
        choices=SOLVERS,
        default=None,
        help=f"DeePC QP method: osqp (straightforward form at eps 1e-4, refined towards 1e-5 "
        f"in the time left; fits the 45 ms deadline) or dense (exact; 40-60 ms average on the "
        f"demo's problem (6.3), so with --time-limit 2 in lockstep; about 1 ms on the "
        f"quadratic problem). Default: {SOLVER} for (6.3), dense for --problem quadratic",
    )
    p.add_argument(
        "--problem",
        choices=PROBLEMS,
        default="thesis",
        help="thesis: the regularized problem (6.3); quadratic: every penalty squared (sigma, "
        "g, input steps, accelerations: a changed problem, README), solved exactly in ~1 ms",
    )
    p.add_argument(
        "--online-window",
        type=int,
        default=None,
        metavar="N",
        help="online data update: the Hankel columns of the last N closed-loop samples join "
        f"the artifact's, rebuilt every {ONLINE_EVERY} ticks (0 = off). Default: "
        + ", ".join(
            f"{f'T_ini + N - 1 + {v} ({v} columns)' if v else 0} with --problem {k}"
            for k, v in ONLINE_COLUMNS.items()
        ),
    )
    return p  # fmt: skip


def _progress_factory(enabled: bool):
    """progress(label, total) -> callback(t) driving one tqdm bar per stage."""
    if not enabled:
        return None
    from tqdm import tqdm

    bars = []

    def stage(label, total):
        for b in bars:
            b.close()
        bar = tqdm(total=round(total), desc=f"{label:>8}", unit="sim s", leave=True)
        bars.append(bar)

        def step(t):
            bar.update(max(0, min(round(t), bar.total) - bar.n))

        return step

    stage.bars = bars
    return stage


# --- plots -------------------------------------------------------------------------------------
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


def main(argv=None) -> int:
    """Entry point: run the chain, write DIR, print the table; 1 with one line on failure."""
    args = make_parser().parse_args(argv)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    sc = Scenario(
        dof=args.dof,
        center=tuple(args.center),
        radius=args.radius,
        period=args.period,
        duration=args.duration,
        noise=args.noise,
        seed=args.seed,
        collect_duration=args.collect_duration,
        controller={"time_limit": args.time_limit}
        | ({"solver": args.solver} if args.solver else {}),
        problem=args.problem,
        online_window=args.online_window,
    )
    out = Path(args.out)
    progress = _progress_factory(True)
    try:
        validate(sc)
        if warning := caveat(sc):
            print(f"{PROG}: warning: {warning}", file=sys.stderr)
        if out.exists():
            if not (out / "metrics.json").exists() and any(out.iterdir()):
                raise PipelineError(f"--out {out} exists and is not a deepc_demo output")
            shutil.rmtree(out)
        out.mkdir(parents=True)
        if progress is None:
            print(f"{PROG}: collecting {sc.collect_duration:g} s of excitation data ...")
        data, runs = run_scenario(sc, out, progress=progress, compare=args.compare)
    except (PipelineError, OSError) as exc:
        print(f"{PROG}: {exc}", file=sys.stderr)
        return 1
    finally:
        for bar in getattr(progress, "bars", []):
            bar.close()
    result = {
        "scenario": {
            "dof": sc.dof, "center": list(sc.center), "radius": sc.radius,
            "period": sc.period, "duration": sc.duration, "noise": sc.noise, "seed": sc.seed,
            "collect_duration": sc.collect_duration, "problem": sc.problem,
            "online_window": sc.controller_params()["online.window"],
        },
        "controller": sc.controller_params(),
        "hankel": {"columns": data.columns, "hr_y": data.hr_y, "t_ini": data.t_ini,
                   "n": data.n},
        **runs[0].metrics,
    }  # fmt: skip
    if len(runs) > 1:
        result["baselines"] = {r.name: r.metrics for r in runs[1:]}
    (out / "metrics.json").write_text(json.dumps(result, indent=2, default=float) + "\n")
    files = write_plots(runs, out, sc)
    print(f"\n{sc.dof}-DOF circle centre ({sc.center[0]:g}, {sc.center[1]:g}) m, radius "
          f"{sc.radius:g} m, period {sc.period:g} s, {sc.duration:g} s, noise {sc.noise:g}, "
          f"problem {sc.problem}; Hankel {data.columns} columns "
          f"(hr_y {data.hr_y:.2f})")  # fmt: skip
    print(summary_table(runs))
    bags = ", ".join(str(r.bag) for r in runs)
    pngs = ", ".join(f.name for f in files)
    print(f"\nwrote {out / 'metrics.json'}, {out / 'hankel.npz'}, bags {bags}, plots {pngs}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
