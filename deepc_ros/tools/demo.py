"""`deepc_demo`: the whole chain on the simulator in one process (docs/design.md section 8).

    deepc_demo [--dof {2,4}] [--center X Z] [--radius R] [--period S] [--duration S]
               [--noise ETA] [--seed N] [--out DIR] [--problem {thesis,quadratic}]
               [--profile NAME|FILE] [--param NAME=VALUE ...] [--collect-duration S]
               [--compare]

excitation + collection -> DIR/collect/ -> DIR/hankel.npz -> closed-loop DeePC on the circle
-> DIR/closed_loop/ (joint_states, shovel_position, imu, joint_velocity_commands,
reference_point) -> DIR/metrics.json and PNG plots. `--compare` adds the ARX-MPC and PID
baselines (DIR/closed_loop_arx/, DIR/closed_loop_pid/). The controller is the one of a profile
(config/, read by ROS's parser), run by the same per-tick code as the node, on the simulator
without ROS and without a wall-clock deadline, so the result does not depend on the machine's
load. The work is done by deepc_ros.experiment; this module is the command line.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
from pathlib import Path

from deepc_ros.core.kinematics import RECOMMENDED_CIRCLE
from deepc_ros.core.params import ControllerSettings
from deepc_ros.experiment.chain import run_scenario
from deepc_ros.experiment.plots import summary_table, write_plots
from deepc_ros.experiment.scenario import Scenario, ScenarioError, validate
from deepc_ros.profiles import (
    PROFILES,
    ProfileError,
    controller_values,
    parse_assignments,
    profile_for,
)
from deepc_ros.tools.cli import OneLineParser

PROG = "deepc_demo"


def make_parser() -> argparse.ArgumentParser:
    """The command line of docs/design.md section 8 plus the profile and comparison options."""
    p = OneLineParser(
        prog=PROG,
        description=__doc__.split("\n")[0].split(": ", 1)[1],
        epilog="Profiles: " + "; ".join(f"{k}: {v}" for k, v in PROFILES.items()),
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
    p.add_argument("--seed", type=int, default=0, help="data collection and noise seed")
    p.add_argument("--out", default="demo_out", help="output directory (replaced)")
    p.add_argument(
        "--collect-duration",
        type=float,
        default=60.0,
        help="length of the excitation data collection [s]",
    )
    p.add_argument("--compare", action="store_true", help="also run ARX-MPC and PID")
    p.add_argument(
        "--problem",
        choices=("quadratic", "thesis"),
        default=None,
        help="quadratic: the product problem (every penalty squared, solved exactly "
        "in ~1 ms); thesis: the regularized problem (6.3). Default: the "
        "profile's",
    )
    p.add_argument(
        "--profile",
        default=None,
        metavar="NAME|FILE",
        help="controller profile (config/NAME.yaml or a params file). Default: "
        "m545_2dof / m545_4dof, or m545_2dof_thesis with --problem thesis",
    )
    p.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="override one controller parameter (YAML value), e.g. lambda_g=10.0",
    )
    return p  # fmt: skip


#: Marks an output directory as deepc_demo's from its first moment (see --out).
MARK = ".deepc_demo"


def _progress_factory():
    """progress(label, total) -> callback(t) driving one tqdm bar per stage."""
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


def scenario_and_values(args) -> tuple[Scenario, dict, str]:
    """The scenario, every controller parameter, and the profile used (ScenarioError)."""
    profile = args.profile or profile_for(args.dof, args.problem, args.noise)
    overrides = parse_assignments(args.param)
    if args.problem:
        overrides.setdefault("problem", args.problem)
    sc = Scenario(
        dof=args.dof, center=tuple(args.center), radius=args.radius, period=args.period,
        duration=args.duration, noise=args.noise, seed=args.seed,
        collect_duration=args.collect_duration, profile=profile, controller=overrides,
    )  # fmt: skip
    validate(sc)
    values = controller_values(profile, **sc.controller_overrides())
    ControllerSettings.from_values(values)  # a bad --param: one line before anything runs
    return sc, values, profile


def main(argv=None) -> int:
    """Entry point: run the chain, write DIR, print the table; 1 with one line on failure."""
    args = make_parser().parse_args(argv)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    out = Path(args.out)
    progress = None
    try:
        sc, values, profile = scenario_and_values(args)
        if out.exists():
            ours = (out / "metrics.json").exists() or (out / MARK).exists()
            if not ours and any(out.iterdir()):
                raise ScenarioError(f"--out {out} exists and is not a deepc_demo output")
            shutil.rmtree(out)
        out.mkdir(parents=True)
        (out / MARK).touch()  # an interrupted run's directory is still ours to replace
        progress = _progress_factory()
        data, runs = run_scenario(sc, values, out, progress=progress, compare=args.compare)
    except (ScenarioError, ProfileError, OSError, ValueError) as exc:
        print(f"{PROG}: {' '.join(str(exc).split())}", file=sys.stderr)
        return 1
    finally:
        for bar in getattr(progress, "bars", []):
            bar.close()
    result = {
        "scenario": {
            "dof": sc.dof, "center": list(sc.center), "radius": sc.radius,
            "period": sc.period, "duration": sc.duration, "noise": sc.noise, "seed": sc.seed,
            "collect_duration": sc.collect_duration, "profile": profile,
            "problem": values["problem"],
        },
        "controller": {k: v for k, v in values.items() if not k.startswith("topics.")},
        "hankel": {"columns": data.columns, "hr_y": data.hr_y, "t_ini": data.t_ini,
                   "n": data.n},
        **runs[0].metrics,
    }  # fmt: skip
    if len(runs) > 1:
        result["baselines"] = {r.name: r.metrics for r in runs[1:]}
    (out / "metrics.json").write_text(json.dumps(result, indent=2, default=_json) + "\n")
    files = write_plots(runs, out, sc)
    print(f"\n{sc.dof}-DOF circle centre ({sc.center[0]:g}, {sc.center[1]:g}) m, radius "
          f"{sc.radius:g} m, period {sc.period:g} s, {sc.duration:g} s, noise {sc.noise:g}, "
          f"profile {profile} (problem {values['problem']}); Hankel {data.columns} columns "
          f"(hr_y {data.hr_y:.2f})")  # fmt: skip
    print(summary_table(runs))
    bags = ", ".join(str(r.bag) for r in runs)
    pngs = ", ".join(f.name for f in files)
    print(f"\nwrote {out / 'metrics.json'}, {out / 'hankel.npz'}, bags {bags}, plots {pngs}")
    return 0


def _json(v):
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    try:
        return float(v)
    except (TypeError, ValueError):
        return str(v)


if __name__ == "__main__":
    sys.exit(main())
