"""The scenario suite: random references nobody tuned for, the whole chain per scenario.

    python benchmarks/suite.py --stream dev --dof 2 --count 20 [--profile NAME] [--compare]
                               [--noise ETA] [--jobs 2] [--out DIR]

Each scenario is drawn from a documented distribution (below), independently of every other
by its stream and index, and runs collect -> build -> closed loop (deepc_ros.experiment) with
a fresh collection seed. Printed: one row per scenario and the pass rates; written to DIR:
suite.json (every metric), suite.md (the table) and suite.png (c_prec and e_max per scenario,
pass/miss). Streams: 'dev' is where methods are developed; 'holdout' is only looked at for
the final report. Both are deterministic in (stream, index).

Distribution (all uniform):
- circles, 2-DOF: centre x 4.7-6.1 m, z -0.1-1.1 m; radius 0.3-0.7 m; period 15-25 s;
  direction +-1; lead-in joining phase 0-2 pi; tracking two periods. Draws the arm cannot
  reach (boom/dipper range with the frozen telescope 0.8 m and shovel 0) are redrawn.
- circles, 4-DOF: the same ranges (the workspace check uses the frozen pose).
- timed paths (every fifth scenario, 'path'): a digging stroke of 3-4 waypoints 0.3-0.8 m
  apart inside the circle ranges' box, at 0.05-0.1 m/s, ends held for 3 s.
- collection seed 0-99999; noise eta as given (0 by default), in collection and tracking, or
  the encoder sensor model (sim.m545.ENCODER_NOISE / ENCODER_STEP) with --encoders.
Pass: 2-DOF c_prec <= 0.05 m and e_max <= 0.15 m; 4-DOF c_prec <= 0.10 m; a scenario with
e_max > 0.5 m counts as diverged.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

STREAMS = {"dev": 1, "holdout": 2}
PASS = {2: (0.05, 0.15), 4: (0.10, math.inf)}
DIVERGED = 0.5
#: Every this-many-th scenario is a timed path instead of a circle.
PATH_EVERY = 5


def draw(stream: str, index: int, dof: int, noise: float = 0.0, encoders: bool = False):
    """Scenario `index` of `stream` (deepc_ros.experiment.scenario.Scenario)."""
    from deepc_ros.experiment.scenario import Scenario, ScenarioError, validate

    rng = np.random.default_rng([STREAMS[stream], dof, index])
    for _ in range(1000):
        seed = int(rng.integers(0, 100_000))
        if index % PATH_EVERY == PATH_EVERY - 1:
            sc = _path(rng, dof, seed, noise)
        else:
            period = float(rng.uniform(15.0, 25.0))
            sc = Scenario(
                dof=dof,
                center=(float(rng.uniform(4.7, 6.1)), float(rng.uniform(-0.1, 1.1))),
                radius=float(rng.uniform(0.3, 0.7)),
                period=period,
                direction=int(rng.choice([1, -1])),
                phase=float(rng.uniform(0.0, 2 * math.pi)),
                duration=2.0 * period,
                seed=seed,
                noise=noise,
            )
        try:
            sc = replace(sc, encoders=encoders)
            validate(sc)
            return sc
        except ScenarioError:
            continue
    raise RuntimeError("no reachable scenario in 1000 draws")


def _path(rng, dof, seed, noise):
    from deepc_ros.experiment.scenario import Scenario

    k = int(rng.integers(3, 5))
    pts = [np.array([rng.uniform(4.9, 5.9), rng.uniform(0.1, 0.9)])]
    for _ in range(k - 1):
        step = rng.uniform(0.3, 0.8)
        angle = rng.uniform(0.0, 2 * math.pi)
        pts.append(pts[-1] + step * np.array([math.cos(angle), math.sin(angle)]))
    speed = float(rng.uniform(0.05, 0.1))
    t = [3.0]
    for a, b in zip(pts, pts[1:], strict=False):
        t.append(t[-1] + float(np.linalg.norm(b - a)) / speed)
    path = tuple((float(ti), float(p[0]), float(p[1])) for ti, p in zip(t, pts, strict=True))
    return Scenario(dof=dof, path=path, duration=t[-1] + 3.0, seed=seed, noise=noise,
                    center=tuple(pts[0]), radius=0.5)  # fmt: skip


def run_one(job: dict) -> dict:
    """Collect, build and track one scenario (in a worker process); the record."""
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    from deepc_ros.experiment.chain import run_scenario
    from deepc_ros.experiment.scenario import Scenario, ScenarioError

    sc = Scenario(**job["scenario"])
    t0 = time.perf_counter()
    rec = {"index": job["index"], "kind": "path" if sc.path else "circle",
           "scenario": job["scenario"]}  # fmt: skip
    try:
        data, runs = run_scenario(sc, job["values"], compare=job["compare"])
        rec["columns"], rec["hr_y"] = data.columns, data.hr_y
        rec["coverage"] = data.meta.get("coverage")
        rec["runs"] = {r.name: _slim(r.metrics) for r in runs}
    except ScenarioError as exc:
        rec["error"] = str(exc)
    rec["wall_s"] = time.perf_counter() - t0
    return rec


def _slim(m: dict) -> dict:
    keys = ("c_prec", "e_max", "c_obj", "t_solve_avg", "t_solve_p99", "band_energy_1_2hz",
            "fallbacks", "zero_after_fallback", "tracking_error_stops", "statuses",
            "budget_overruns", "c_prec_measured")  # fmt: skip
    return {k: m[k] for k in keys if k in m}


def verdict(rec: dict, dof: int) -> str:
    """'pass', 'miss', 'diverged' or 'error' of the DeePC run."""
    if "error" in rec:
        return "error"
    m = rec["runs"]["DeePC"]
    c_lim, e_lim = PASS[dof]
    if m["e_max"] > DIVERGED or not math.isfinite(m["c_prec"]):
        return "diverged"
    return "pass" if m["c_prec"] <= c_lim and m["e_max"] <= e_lim else "miss"


def table(records, dof) -> str:
    head = "| # | kind | centre / start | R [m] | T [s] | seed | c_prec [m] | e_max [m] | " \
           "1-2 Hz energy | verdict |"  # fmt: skip
    rows = [head, "|" + "---|" * 10]
    for r in records:
        s = r["scenario"]
        c = s["center"] if not s.get("path") else s["path"][0][1:]
        m = r.get("runs", {}).get("DeePC", {})
        extra = ""
        if "runs" in r and len(r["runs"]) > 1:
            extra = " (" + ", ".join(f"{k} {v['c_prec']:.3f}" for k, v in r["runs"].items()
                                    if k != "DeePC") + ")"  # fmt: skip
        radius = "-" if s.get("path") else f"{s['radius']:.2f}"
        rows.append(
            f"| {r['index']} | {r['kind']} | ({c[0]:.2f}, {c[1]:.2f}) | "
            f"{radius} | {s['period']:.1f} | {s['seed']} | "
            f"{m.get('c_prec', math.nan):.4f}{extra} | {m.get('e_max', math.nan):.4f} | "
            f"{m.get('band_energy_1_2hz', math.nan):.3g} | {verdict(r, dof)} |"
        )
    return "\n".join(rows)


def _commit() -> str:
    """The checkout's commit (+dirty with uncommitted changes), for the results pages."""
    import subprocess

    root = Path(__file__).resolve().parents[1]
    try:
        sha = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, text=True,
                             capture_output=True, check=True).stdout.strip()  # fmt: skip
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               text=True, capture_output=True).stdout.strip()  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return sha + ("+dirty" if dirty else "")


def summary(records, dof) -> dict:
    v = [verdict(r, dof) for r in records]
    n = len(v)
    out = {
        "scenarios": n,
        "pass": v.count("pass"),
        "diverged": v.count("diverged"),
        "errors": v.count("error"),
        "pass_rate": v.count("pass") / n if n else math.nan,
    }
    ok = [r for r in records if "runs" in r]
    if ok:
        out["c_prec_mean"] = float(np.mean([r["runs"]["DeePC"]["c_prec"] for r in ok]))
        out["energy_mean"] = float(np.mean([r["runs"]["DeePC"]["band_energy_1_2hz"]
                                            for r in ok]))  # fmt: skip
    both = [r for r in ok if len(r["runs"]) > 1]
    if both:
        ahead = [all(r["runs"]["DeePC"]["c_prec"] < m["c_prec"] for k, m in r["runs"].items()
                     if k != "DeePC") for r in both]  # fmt: skip
        out["ahead_of_baselines"] = float(np.mean(ahead))
    return out


def plot(records, dof, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 1, figsize=(9, 5.5), sharex=True)
    idx = [r["index"] for r in records]
    colours = {"pass": "C2", "miss": "C1", "diverged": "C3", "error": "k"}
    for ax, key, lim in ((axes[0], "c_prec", PASS[dof][0]), (axes[1], "e_max", PASS[dof][1])):
        vals = [r.get("runs", {}).get("DeePC", {}).get(key, math.nan) for r in records]
        ax.scatter(idx, vals, c=[colours[verdict(r, dof)] for r in records], zorder=3)
        if math.isfinite(lim):
            ax.axhline(lim, color="C2", ls="--", lw=1, label="target")
        ax.set(ylabel=f"{key} [m]", yscale="log")
        ax.grid(alpha=0.3)
    axes[0].set_title(title)
    axes[1].set_xlabel("scenario")
    for name, c in colours.items():
        axes[0].scatter([], [], c=c, label=name)
    axes[0].legend(fontsize=8, ncol=5)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--stream", choices=STREAMS, default="dev")
    p.add_argument("--dof", type=int, choices=(2, 4), default=2)
    p.add_argument("--count", type=int, default=20)
    p.add_argument("--first", type=int, default=0, help="index of the first scenario")
    p.add_argument("--noise", type=float, default=0.0, help="eta of the noise model (5.9)")
    p.add_argument(
        "--encoders",
        action="store_true",
        help="the machine's sensors: joint encoder noise and quantization",
    )
    p.add_argument("--profile", default=None, help="controller profile (default per DOF)")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE")
    p.add_argument(
        "--windows",
        default=None,
        metavar="K[,K...]",
        help="candidate Hankel window counts of the build (default: the chain's)",
    )
    p.add_argument("--hr-y", type=float, default=None, help="output Hankel ratio of the build")
    p.add_argument("--collect-duration", type=float, default=None,
                   help="seconds of excitation data (default: the scenario's)")  # fmt: skip
    p.add_argument(
        "--smooth-outputs",
        type=float,
        default=None,
        metavar="HZ",
        help="zero-phase low-pass of the recorded outputs before the build",
    )
    p.add_argument("--compare", action="store_true", help="also run ARX-MPC and PID")
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--out", default=None, help="directory for suite.json/.md/.png")
    args = p.parse_args(argv)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    from deepc_ros.profiles import controller_values, parse_assignments, profile_for

    profile = args.profile or profile_for(args.dof, noise=args.noise)
    overrides = parse_assignments(args.param)
    jobs = []
    for i in range(args.first, args.first + args.count):
        sc = draw(args.stream, i, args.dof, args.noise, args.encoders)
        values = controller_values(profile, **sc.controller_overrides(), **overrides)
        sc = replace(sc, profile=profile)
        if args.windows:
            wins = tuple(int(k) for k in args.windows.split(","))
            sc = replace(sc, build={**sc.build, "auto_windows": wins})
        if args.hr_y:
            sc = replace(sc, build={**sc.build, "hr_y": args.hr_y})
        if args.collect_duration:
            sc = replace(sc, collect_duration=args.collect_duration)
        if args.smooth_outputs:
            sc = replace(sc, build={**sc.build, "smooth_outputs_hz": args.smooth_outputs})
        jobs.append({"index": i, "scenario": asdict(sc), "values": values,
                     "compare": args.compare})  # fmt: skip
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        records = list(pool.map(run_one, jobs))
    wall = time.perf_counter() - t0
    s = summary(records, args.dof)
    title = (f"{args.dof}-DOF, stream {args.stream}, profile {profile}"
             + (f" {' '.join(args.param)}" if args.param else "")
             + (f", noise {args.noise:g}" if args.noise else "")
             + (", encoder sensors" if args.encoders else ""))  # fmt: skip
    print(title)
    print(table(records, args.dof))
    mean = s.get("c_prec_mean", math.nan)
    ahead = s.get("ahead_of_baselines")
    line = (
        f"pass {s['pass']}/{s['scenarios']} ({100 * s['pass_rate']:.0f} %), diverged "
        f"{s['diverged']}, errors {s['errors']}, mean c_prec {mean:.4f} m"
    )
    if ahead is not None:
        line += f", ahead of both baselines {100 * ahead:.0f} %"
    print(f"\n{line}; wall {wall:.0f} s with {args.jobs} jobs")
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        doc = {"title": title, "commit": _commit(), "argv": sys.argv[1:], "summary": s,
               "wall_s": wall, "records": records}  # fmt: skip
        (out / "suite.json").write_text(json.dumps(doc, indent=1, default=str) + "\n")
        command = " ".join(["benchmarks/suite.py", *(argv if argv is not None else sys.argv[1:])])
        (out / "suite.md").write_text(
            f"{title}\n\ncommit {doc['commit']}: `{command}`\n\n"
            f"{table(records, args.dof)}\n\n{line}\n"
        )
        plot(records, args.dof, out / "suite.png", title)
    return 0


if __name__ == "__main__":
    sys.exit(main())
