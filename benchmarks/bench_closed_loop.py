"""Speed of the ROS-free closed loop (experiment.closed_loop.run) per controller profile.

Each profile tracks its scenario's circle for --duration simulated seconds on the Hankel
artifact built from the sample bag of its DOF (bags/m545_2dof, bags/m545_4dof), with the
product settings of the profile (time_limit replaced by no deadline, as the loop runs). One
row per profile: the wall time of the whole loop (simulator, controller front end, solves
and the online data update's rebuilds; best and median of --repeat runs) as x real time,
the same on the process's CPU time (what the loop costs without the time other processes
take from it on a shared machine),
the solve times per tick (rebuild included, as `solve_time` reports them), the rebuilds and
what they cost, and the loop's tracking precision c_prec.

Run:  .venv/bin/python benchmarks/bench_closed_loop.py [--profiles m545_2dof,m545_4dof]
      [--duration 20] [--repeat 3] [--save DIR] [--refine-steps K] [--accuracy K]
      .venv/bin/python benchmarks/bench_closed_loop.py --compare DIR_A DIR_B
Prints one Markdown table (docs/solver.md). The thesis profile (m545_2dof_thesis) runs OSQP
on (6.3) and is slow: add it by name. --save keeps each profile's commands and c_prec
(DIR/<profile>.npz), --compare prints how two saved sets differ (another commit, or a run with
--refine-steps K: K refinement steps before the quadratic solver's KKT check, a more
converged reference than the default). --accuracy K adds, for every K-th solve of the
last run, the plan's distance to the optimum computed in extended precision on the same
active set (bench_solver.plan_error_of; it slows that run down).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_solver import plan_error_of  # noqa: E402

#: The profile -> its DOF (the sample bag and scenario it runs on).
DOF = {"m545_2dof": 2, "m545_4dof": 4, "m545_2dof_noisy": 2, "m545_2dof_thesis": 2}


def run_profile(name: str, duration: float, repeat: int, save=None, accuracy=0) -> dict:
    from deepc_ros.core import online
    from deepc_ros.experiment import closed_loop
    from deepc_ros.experiment.chain import build, read_bags
    from deepc_ros.experiment.scenario import Scenario
    from deepc_ros.profiles import controller_values

    dof = DOF[name]
    sc = Scenario(dof=dof, duration=duration, noise=0.02 if "noisy" in name else 0.0)
    vals = controller_values(name, **sc.controller_overrides())
    data = build(sc, *read_bags([f"bags/m545_{dof}dof"]), vals)
    rebuilds, errors, calls = [], [], [0]
    solve = online.OnlineDeePC.solve

    def timed(self, *a, **kw):  # the rebuild share of the solve times (and plan errors)
        sol = solve(self, *a, **kw)
        if sol.info.get("rebuild_time", 0.0) > 0:
            rebuilds.append(sol.info["rebuild_time"])
        calls[0] += 1
        if errors is not None and calls[0] % accuracy == 0:
            errors.append(plan_error_of(self._ctrl, (a[0], a[1], a[2], kw.get("u_ref")), sol))
        return sol

    walls, cpus, res = [], [], None
    online.OnlineDeePC.solve = timed
    try:
        for k in range(repeat):
            rebuilds.clear()
            errors = [] if accuracy and k == repeat - 1 else None
            t0, c0 = time.perf_counter(), time.process_time()
            res = closed_loop.run(sc, data, vals)
            walls.append(time.perf_counter() - t0)
            cpus.append(time.process_time() - c0)
    finally:
        online.OnlineDeePC.solve = solve
    st = res.solve_times * 1e3
    if save is not None:
        os.makedirs(save, exist_ok=True)
        np.savez(os.path.join(save, name), u=res.u, xz=res.xz, c_prec=res.metrics["c_prec"])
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
        x_cpu=duration / min(cpus),
        st=(np.median(st), np.percentile(st, 99), st.max()) if st.size else (np.nan,) * 3,
        rebuilds=len(rebuilds),
        rebuild_ms=float(np.median(rebuilds)) * 1e3 if rebuilds else float("nan"),
        c_prec=res.metrics.get("c_prec", float("nan")),
        err=float(np.nanmax(errors)) if errors and np.isfinite(errors).any() else float("nan"),
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profiles", default="m545_2dof,m545_4dof")
    ap.add_argument("--duration", type=float, default=20.0, help="simulated seconds")
    ap.add_argument("--repeat", type=int, default=3, help="runs per profile (best, median)")
    ap.add_argument("--save", metavar="DIR", help="keep each profile's commands and c_prec")
    ap.add_argument("--compare", nargs=2, metavar="DIR", help="compare two --save sets")
    ap.add_argument("--refine-steps", type=int, default=0, help="quadratic solver (0: its own)")
    ap.add_argument("--accuracy", type=int, default=0, help="plan error on every K-th solve")
    args = ap.parse_args(argv)
    if args.compare:
        return compare(*args.compare)
    if args.refine_steps:
        from deepc_ros.core import qp_quadratic

        qp_quadratic.REFINE_STEPS = args.refine_steps
        qp_quadratic.REFINE_MAX = max(qp_quadratic.REFINE_MAX, args.refine_steps)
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
        "| x real time (best / median) | x real time on CPU time (best) "
        "| solve ms median / p99 / max (rebuild incl.) "
        "| rebuilds, ms each (median) | c_prec m | plan error (max) |"
    )
    print("|" + "---|" * 11)
    for name in names:
        r = run_profile(name, args.duration, args.repeat, args.save, args.accuracy)
        print(
            f"| {r['name']} | {r['dof']} | {r['c']} | {r['ticks']} / {r['solves']} | "
            f"{r['best']:.2f} / {r['median']:.2f} | {r['x_best']:.1f} / {r['x_median']:.1f} | "
            f"{r['x_cpu']:.1f} | "
            f"{r['st'][0]:.2f} / {r['st'][1]:.2f} / {r['st'][2]:.2f} | "
            f"{r['rebuilds']}, {r['rebuild_ms']:.2f} | {r['c_prec']:.6f} | {r['err']:.1e} |",
            flush=True,
        )
    return 0


def compare(a: str, b: str) -> int:
    """How the closed loops saved in two directories differ, per profile found in both."""
    print(f"{a} vs {b}")
    print("| profile | max abs command difference | max abs shovel point difference m "
          "| c_prec m (first / second) | c_prec difference m |")  # fmt: skip
    print("|" + "---|" * 5)
    for name in sorted(set(os.listdir(a)) & set(os.listdir(b))):
        x, y = np.load(os.path.join(a, name)), np.load(os.path.join(b, name))
        print(
            f"| {name[:-4]} | {np.abs(x['u'] - y['u']).max():.1e} | "
            f"{np.abs(x['xz'] - y['xz']).max():.1e} | {float(x['c_prec']):.9f} / "
            f"{float(y['c_prec']):.9f} | {float(y['c_prec']) - float(x['c_prec']):.1e} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
