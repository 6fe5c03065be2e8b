"""Speed of the ROS-free closed loop (experiment.closed_loop.run) per controller profile.

Each profile tracks its scenario's circle for --duration simulated seconds on the Hankel
artifact built from the sample bag of its DOF (bags/m545_2dof, bags/m545_4dof), with the
product settings of the profile (time_limit replaced by no deadline, as the loop runs). One
row per profile: the wall time of the whole loop (simulator, controller front end, solves
and the online data update's rebuilds; best and median of --repeat runs) as x real time,
the solve times per tick (rebuild included, as `solve_time` reports them), the rebuilds and
what they cost, and the loop's tracking precision c_prec.

Run:  .venv/bin/python benchmarks/bench_closed_loop.py [--profiles m545_2dof,m545_4dof]
      [--duration 20] [--repeat 3]
Prints one Markdown table (docs/solver.md). The thesis profile (m545_2dof_thesis) runs OSQP
on (6.3) and is slow: add it by name.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

#: The profile -> its DOF (the sample bag and scenario it runs on).
DOF = {"m545_2dof": 2, "m545_4dof": 4, "m545_2dof_noisy": 2, "m545_2dof_thesis": 2}


def run_profile(name: str, duration: float, repeat: int) -> dict:
    from deepc_ros.core import online
    from deepc_ros.experiment import closed_loop
    from deepc_ros.experiment.chain import build, read_bags
    from deepc_ros.experiment.scenario import Scenario
    from deepc_ros.profiles import controller_values

    dof = DOF[name]
    sc = Scenario(dof=dof, duration=duration, noise=0.02 if "noisy" in name else 0.0)
    vals = controller_values(name, **sc.controller_overrides())
    data = build(sc, *read_bags([f"bags/m545_{dof}dof"]), vals)
    rebuilds = []
    solve = online.OnlineDeePC.solve

    def timed(self, *a, **kw):  # the rebuild share of the solve times
        sol = solve(self, *a, **kw)
        if sol.info.get("rebuild_time", 0.0) > 0:
            rebuilds.append(sol.info["rebuild_time"])
        return sol

    walls, res = [], None
    online.OnlineDeePC.solve = timed
    try:
        for _ in range(repeat):
            rebuilds.clear()
            t0 = time.perf_counter()
            res = closed_loop.run(sc, data, vals)
            walls.append(time.perf_counter() - t0)
    finally:
        online.OnlineDeePC.solve = solve
    st = res.solve_times * 1e3
    return dict(
        name=name,
        dof=dof,
        c=data.columns,
        ticks=len(res.t),
        solves=st.size,
        best=min(walls),
        median=float(np.median(walls)),
        x_best=duration / min(walls),
        x_median=duration / float(np.median(walls)),
        st=(np.median(st), np.percentile(st, 99), st.max()) if st.size else (np.nan,) * 3,
        rebuilds=len(rebuilds),
        rebuild_ms=float(np.median(rebuilds)) * 1e3 if rebuilds else float("nan"),
        c_prec=res.metrics.get("c_prec", float("nan")),
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profiles", default="m545_2dof,m545_4dof")
    ap.add_argument("--duration", type=float, default=20.0, help="simulated seconds")
    ap.add_argument("--repeat", type=int, default=3, help="runs per profile (best, median)")
    args = ap.parse_args(argv)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    names = [p.strip() for p in args.profiles.split(",") if p.strip()]
    unknown = [p for p in names if p not in DOF]
    if unknown:
        raise SystemExit(f"bench_closed_loop: unknown profile {unknown[0]!r} ({', '.join(DOF)})")
    print(
        f"{args.duration:g} s simulated per run, {args.repeat} runs per profile; "
        f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS', 'unset')}"
    )
    print(
        "| profile | DOF | columns | ticks / solves | wall s (best / median) "
        "| x real time (best / median) | solve ms median / p99 / max (rebuild incl.) "
        "| rebuilds, ms each (median) | c_prec m |"
    )
    print("|" + "---|" * 9)
    for name in names:
        r = run_profile(name, args.duration, args.repeat)
        print(
            f"| {r['name']} | {r['dof']} | {r['c']} | {r['ticks']} / {r['solves']} | "
            f"{r['best']:.2f} / {r['median']:.2f} | {r['x_best']:.1f} / {r['x_median']:.1f} | "
            f"{r['st'][0]:.2f} / {r['st'][1]:.2f} / {r['st'][2]:.2f} | "
            f"{r['rebuilds']}, {r['rebuild_ms']:.2f} | {r['c_prec']:.6f} |",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
