"""How robust is the main job? deepc_demo's chain over several collection seeds, one table.

Each seed is a fresh excitation collection (the simulator's noise generator and the
excitation draw both follow the seed), the pipeline's window choice and a closed loop under
the demo's 45 ms solver deadline, exactly as ``deepc_demo --seed S`` runs it. With
``--exact`` the same artifact is also tracked with the exact dense solver and a generous
budget (2 s; the lockstep simulator waits), which separates what the data allow from what
the solver delivers inside the deadline. A single seed says little: on the default circle
c_prec ranged from 0.02 m to 0.45 m over seeds 0-3 (README, "Measured results").

Run:  .venv/bin/python benchmarks/sweep_seeds.py [--dof 2] [--seeds 0,1,2,3]
      [--duration 40] [--center X Z] [--radius R] [--period S] [--exact] [--out DIR]
The table goes to stdout, the nodes' log to stderr (2>/dev/null for the table alone).
Timing-dependent: run it on an otherwise idle machine, one sweep at a time. About 1 min per
seed and solver (2-DOF), 1.5 min (4-DOF).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

from deepc_ros.core.hankel import HankelData  # noqa: E402
from deepc_ros.tools import pipeline as pl  # noqa: E402

DEADLINE = 0.045  # deepc_demo's --time-limit default
EXACT_BUDGET = 2.0


def _row(label, m):
    st = m.get("statuses", {})
    return (
        f"| {label} | {m['c_prec']:.3f} | {m['e_max']:.3f} | {m['fallbacks']} | "
        f"{st.get('time_limit', 0)} | {st.get('failed', 0)} | "
        f"{1e3 * m['t_solve_avg']:.1f} / {1e3 * m['t_solve_p99']:.1f} |"
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dof", type=int, choices=(2, 4), default=2)
    ap.add_argument("--seeds", default="0,1,2,3", help="comma-separated collection seeds")
    ap.add_argument("--duration", type=float, default=40.0, help="closed-loop tracking [s]")
    ap.add_argument("--center", type=float, nargs=2, default=pl.RECOMMENDED_CIRCLE[0])
    ap.add_argument("--radius", type=float, default=0.5)
    ap.add_argument("--period", type=float, default=20.0)
    ap.add_argument("--exact", action="store_true", help="also track with the exact solver")
    ap.add_argument("--out", default=None, help="keep the runs here (default: a temp dir)")
    args = ap.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    root = Path(args.out or tempfile.mkdtemp(prefix="sweep_seeds_"))
    print(
        f"## {args.dof}-DOF, circle ({args.center[0]:g}, {args.center[1]:g}) m, R "
        f"{args.radius:g} m, T {args.period:g} s, {args.duration:g} s tracking; runs in {root}"
    )
    print(
        "| seed / solver | c_prec m | e_max m | fallbacks | time_limit | failed "
        "| t_solve avg / p99 ms |"
    )
    print("|---|---|---|---|---|---|---|")
    for seed in seeds:
        sc = pl.Scenario(
            dof=args.dof,
            center=tuple(args.center),
            radius=args.radius,
            period=args.period,
            duration=args.duration,
            seed=seed,
            controller={"time_limit": DEADLINE},
        )
        out = root / f"seed{seed}"
        t0 = time.time()
        try:
            data, (run,) = pl.run_scenario(sc, out)
        except pl.PipelineError as exc:
            print(f"| {seed} | failed: {exc} |||||| ")
            continue
        windows = len(HankelData.load(out / "hankel.npz").meta.get("windows", []))
        print(
            _row(
                f"{seed}: OSQP, {1e3 * DEADLINE:.0f} ms ({windows} win, {data.columns} col)",
                run.metrics,
            ),  # fmt: skip
            flush=True,
        )
        if args.exact:
            exact = replace(sc, controller={"time_limit": EXACT_BUDGET, "solver": "dense"})
            res = pl.closed_loop(exact, out / "hankel.npz")
            print(_row(f"{seed}: dense exact, {EXACT_BUDGET:g} s", res.metrics), flush=True)
        print(f"<!-- seed {seed}: {time.time() - t0:.0f} s wall -->", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
