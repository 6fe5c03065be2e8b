"""Real time through the real processes: m545_sim + deepc_controller + data_collector, wall
time, quiet and with another program taking one core, per controller profile.

    .venv/bin/python benchmarks/bench_realtime.py --seconds 60 --out /tmp/bench_rt

A profile may carry overrides: ``m545_2dof_thesis:refine_eps=0.0,time_limit=0.03``.
Columns: the command rate and inter-command gaps (the controller's own send times), ticks
whose command went out after the next period had begun (tick > 50 ms), ticks without a fresh
plan (fallback or zero once the history is full) and how many solves hit their deadline,
tracking-guard trips, the share of ticks at WARN, the tracking error after the lead-in and
the controller's c_prec (its run log, lead-in included), solve and tick times, and the
controller process's CPU share (its BLAS threads bounded by the library: no
OPENBLAS_NUM_THREADS in its environment). Prints a markdown table; writes bench.json.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from process_chain import (  # noqa: E402
    BENCH_DOMAINS,
    ROOT,
    Chain,
    Monitor,
    build_artifact,
    busy_loop,
    commit,
    cpu_seconds,
    tick_stats,
)

PROFILES = ("m545_2dof", "m545_2dof_thesis", "m545_4dof")


def run_one(spec: str, condition: str, seconds: float, out: Path, k: int,
            collector: bool) -> dict:  # fmt: skip
    profile, _, sets = spec.partition(":")
    overrides = [s for s in sets.split(",") if s]
    dof = 4 if "4dof" in profile else 2
    artifact = build_artifact(dof, out / f"hankel_{dof}dof.npz")
    domain = BENCH_DOMAINS[(os.getpid() + k) % len(BENCH_DOMAINS)]
    busy = busy_loop() if condition == "busy" else None
    args = [a for o in overrides for a in ("-p", o.replace("=", ":="))]
    run_dir = out / f"{k:02d}_{profile}_{condition}"
    chain = Chain(run_dir, domain, ROOT / "config" / f"{profile}.yaml", artifact, dof,
                  collector=collector, controller_args=args)  # fmt: skip
    mon = Monitor(domain)
    loads = []
    try:
        mon.wait_ticking()
        pid = chain.pids()["deepc_controller"]
        t0, c0 = time.monotonic(), cpu_seconds(pid)
        mon.spin_for(seconds, every=5.0, callback=lambda: loads.append(os.getloadavg()[0]))
        cpu = (cpu_seconds(pid) - c0) / (time.monotonic() - t0)
        ticks = mon.ticks.since(t0)
    finally:
        codes = chain.stop()
        mon.close()
        if busy is not None:
            busy.kill()
            busy.wait()
    log = chain.log("deepc_controller")
    m = re.search(r"run: c_prec ([\d.na]+) m, e_max ([\d.na]+) m", log)
    stats = tick_stats(ticks)
    late = int(np.sum(np.asarray(ticks.tick_ms) > 50.0))
    return {
        "profile": spec,
        "condition": condition,
        **stats,
        "late_ticks": late,
        "c_prec_m": float(m.group(1)) if m else float("nan"),
        "e_max_m": float(m.group(2)) if m else float("nan"),
        "cpu_share": cpu,
        "load_avg": float(np.mean(loads)) if loads else float("nan"),
        "exit_codes": codes,
    }


def table(rows) -> str:
    head = (
        "| profile | load | rate [Hz] | gap p99 / max [ms] | late ticks | no fresh plan "
        "(deadline) | guard trips | WARN share | error after lead-in mean / max [m] | "
        "c_prec [m] | solve p50 / p99 [ms] | tick p99 [ms] | budget p50 [ms] | CPU |"
    )
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        lines.append(
            f"| {r['profile']} | {r['condition']} ({r['load_avg']:.1f}) | {r['rate_hz']:.2f} | "
            f"{r['gap_p99_ms']:.0f} / {r['gap_max_ms']:.0f} | {r['late_ticks']} / {r['ticks']} | "
            f"{r['no_fresh_plan']} ({r['time_limit']}) | {r['guard_trips']} | "
            f"{r['warn_share']:.0%} | {r['error_mean_m']:.3f} / {r['error_max_m']:.3f} | "
            f"{r['c_prec_m']:.3f} | {r['solve_p50_ms']:.1f} / {r['solve_p99_ms']:.1f} | "
            f"{r['tick_p99_ms']:.1f} | {r['budget_p50_ms']:.1f} | {r['cpu_share']:.0%} |"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="wall seconds per run")
    ap.add_argument("--profiles", nargs="+", default=list(PROFILES),
                    help="PROFILE[:NAME=VALUE,...] (config/PROFILE.yaml)")  # fmt: skip
    ap.add_argument("--conditions", nargs="+", default=["quiet", "busy"],
                    choices=["quiet", "busy"])  # fmt: skip
    ap.add_argument("--no-collector", action="store_true", help="without data_collector")
    ap.add_argument("--out", type=Path, default=Path("bench_realtime_out"))
    args = ap.parse_args(argv)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for spec in args.profiles:
        for condition in args.conditions:
            rows.append(run_one(spec, condition, args.seconds, out, len(rows),
                                not args.no_collector))  # fmt: skip
            print(table(rows[-1:]).splitlines()[-1], flush=True)
    report = {"commit": commit(), "seconds": args.seconds, "cores": os.cpu_count(),
              "command": " ".join(["benchmarks/bench_realtime.py", *(argv or sys.argv[1:])]),
              "rows": rows}  # fmt: skip
    (out / "bench.json").write_text(json.dumps(report, indent=1))
    print(
        f"\ncommit {report['commit']}, {args.seconds:.0f} s per run, load = 1-min load "
        f"average on {os.cpu_count()} cores\n"
    )
    print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
