"""How the coverage verdict's threshold was chosen: coverage against tracking, data collected
for one circle and a circle shifted away from it tracked.

    python benchmarks/coverage_calibration.py [--count 6] [--shifts 0,0.25,0.5,0.75,1.0]

For each of `count` dev-stream scenarios (benchmarks/suite.py) the excitation data are collected
around its circle; then circles shifted by each distance (in a random direction, still inside
the workspace) are tracked with the recommended profile on those data. Printed: coverage
(shovel and joint space, core.artifact.coverage_of) and c_prec / e_max per shift, and per
coverage band the share that met the 2-DOF targets.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


def one(job):
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    from suite import draw

    from deepc_ros.core.artifact import coverage_for
    from deepc_ros.experiment import closed_loop
    from deepc_ros.experiment.chain import build
    from deepc_ros.experiment.collect import collect
    from deepc_ros.experiment.scenario import ScenarioError, validate
    from deepc_ros.profiles import controller_values

    index, shifts = job
    sc0 = draw("dev", index, 2)
    series, _ = collect(sc0)
    values0 = controller_values(None, **sc0.controller_overrides())
    data = build(sc0, [series], ["sim"], values0)
    rng = np.random.default_rng([7, index])
    out = []
    for d in shifts:
        for _ in range(50):
            a = rng.uniform(0, 2 * math.pi)
            c = np.asarray(sc0.center) + d * np.array([math.cos(a), math.sin(a)])
            sc = replace(sc0, center=(float(c[0]), float(c[1])))
            try:
                validate(sc)
                break
            except ScenarioError:
                continue
        else:
            continue
        verdict = coverage_for(data, sc.reference(), frozen=sc.frozen(tracking=True))
        values = controller_values(None, **sc.controller_overrides())
        m = closed_loop.run(sc, data, values).metrics
        out.append((index, d, verdict.shovel, verdict.joint, m["c_prec"], m["e_max"]))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--count", type=int, default=6)
    p.add_argument("--shifts", default="0,0.25,0.5,0.75,1.0")
    p.add_argument("--jobs", type=int, default=2)
    args = p.parse_args(argv)
    shifts = [float(s) for s in args.shifts.split(",")]
    with ProcessPoolExecutor(args.jobs) as pool:
        rows = [r for part in pool.map(one, [(i, shifts) for i in range(args.count)])
                for r in part]  # fmt: skip
    print("| scenario | shift [m] | coverage shovel | coverage joint | c_prec [m] | e_max [m] |")
    print("|---|---|---|---|---|---|")
    for i, d, cs, cj, c, e in rows:
        print(f"| {i} | {d:.2f} | {cs:.2f} | {cj:.2f} | {c:.4f} | {e:.3f} |")
    print("\n| coverage (both spaces) | runs | met 0.05 / 0.15 m | diverged (e_max > 0.5 m) |")
    print("|---|---|---|---|")
    for lo, hi in ((0.0, 0.5), (0.5, 0.7), (0.7, 0.8), (0.8, 0.9), (0.9, 1.01)):
        sel = [r for r in rows if lo <= min(r[2], r[3] if r[3] is not None else 1) < hi]
        met = sum(1 for r in sel if r[4] <= 0.05 and r[5] <= 0.15)
        div = sum(1 for r in sel if r[5] > 0.5)
        print(f"| {lo:.1f}-{min(hi, 1.0):.1f} | {len(sel)} | {met} | {div} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
