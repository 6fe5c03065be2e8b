"""Soak: m545_sim + deepc_controller + data_collector as processes for a shift's worth of wall
time; RSS per node and tick-time percentiles at the start and at the end.

    .venv/bin/python benchmarks/soak.py --minutes 65 --out /tmp/soak

Memory growth is the slope of a line fitted to each process's RSS samples after the warm-up
(`--warmup` minutes); the tick times (the controller's own ``tick_ms``: from the timer's
callback to the publishing of its status) and the command gaps are compared between the first
and the last `--window` minutes after the warm-up. Prints a markdown table and writes
soak.json into --out.
"""

from __future__ import annotations

import argparse
import json
import os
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
    commit,
    cpu_seconds,
    rss_mb,
    tick_stats,
)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=65.0, help="wall minutes of the run")
    ap.add_argument("--profile", default="m545_2dof", help="controller profile (config/)")
    ap.add_argument("--out", type=Path, default=Path("soak_out"))
    ap.add_argument("--sample", type=float, default=30.0, help="seconds between RSS samples")
    ap.add_argument("--warmup", type=float, default=5.0, help="minutes before the fits")
    ap.add_argument("--window", type=float, default=10.0, help="minutes compared at each end")
    args = ap.parse_args(argv)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    dof = 4 if "4dof" in args.profile else 2
    artifact = build_artifact(dof, out / f"hankel_{dof}dof.npz")
    domain = BENCH_DOMAINS[os.getpid() % len(BENCH_DOMAINS)]
    chain = Chain(out / "run", domain, ROOT / "config" / f"{args.profile}.yaml", artifact, dof)
    mon = Monitor(domain)
    samples = []  # (minutes, {name: (rss, cpu)})
    loads = []  # 1-minute load average at each sample
    try:
        mon.wait_ticking()
        t0 = time.monotonic()
        pids = chain.pids()

        def sample():
            if not chain.alive():
                raise RuntimeError("a process ended: see " + str(out / "run"))
            m = (time.monotonic() - t0) / 60.0
            samples.append((m, {n: (rss_mb(p), cpu_seconds(p)) for n, p in pids.items()}))
            loads.append(os.getloadavg()[0])
            print(
                f"{m:6.1f} min  load {loads[-1]:.1f}  "
                + "  ".join(f"{n} {v[0]:.1f} MB" for n, v in samples[-1][1].items()),
                flush=True,
            )

        sample()
        mon.spin_for(args.minutes * 60.0, every=args.sample, callback=sample)
        sample()
    finally:
        codes = chain.stop()
        mon.close()
    report = summarize(samples, mon, t0, args)
    report.update(commit=commit(), profile=args.profile, exit_codes=codes,
                  load_avg_mean=float(np.mean(loads)), load_avg_max=float(np.max(loads)),
                  command=" ".join(["benchmarks/soak.py", *(argv or sys.argv[1:])]))  # fmt: skip
    (out / "soak.json").write_text(json.dumps(report, indent=1))
    print(table(report))
    return 0


def summarize(samples, mon, t0, args) -> dict:
    mins = np.array([m for m, _ in samples])
    names = list(samples[0][1])
    warm = mins >= args.warmup
    nodes = {}
    for n in names:
        rss = np.array([s[n][0] for _, s in samples])
        cpu = np.array([s[n][1] for _, s in samples])
        slope = np.polyfit(mins[warm], rss[warm], 1)[0] * 60.0 if warm.sum() >= 3 else np.nan
        nodes[n] = {
            "rss_start_mb": float(rss[warm][0]) if warm.any() else float(rss[0]),
            "rss_end_mb": float(rss[-1]),
            "rss_max_mb": float(rss.max()),
            "growth_mb_per_h": float(slope),
            "cpu_share": float((cpu[-1] - cpu[0]) / ((mins[-1] - mins[0]) * 60.0)),
        }
    end = mins[-1]
    first = mon.ticks.since(t0 + args.warmup * 60.0)
    first = _until(first, t0 + (args.warmup + args.window) * 60.0)
    last = mon.ticks.since(t0 + (end - args.window) * 60.0)
    return {
        "minutes": float(end),
        "nodes": nodes,
        "first": tick_stats(first, lead_in_sim=0.0),
        "last": tick_stats(last, lead_in_sim=0.0),
        "window_min": args.window,
        "warmup_min": args.warmup,
    }


def _until(t, t1):
    k = int(np.searchsorted(np.asarray(t.steady), t1))
    return type(t)(**{name: getattr(t, name)[:k] for name in t.__dataclass_fields__})


def table(r: dict) -> str:
    lines = [
        f"soak: profile {r['profile']}, {r['minutes']:.0f} min of wall time, commit "
        f"{r['commit']}, load average (2 cores) mean {r['load_avg_mean']:.1f}, "
        f"max {r['load_avg_max']:.1f}",
        "",
        "| process | RSS after warm-up [MB] | RSS at end [MB] | growth [MB/h] | CPU share |",
        "|---|---|---|---|---|",
    ]
    for n, v in r["nodes"].items():
        lines.append(f"| {n} | {v['rss_start_mb']:.1f} | {v['rss_end_mb']:.1f} | "
                     f"{v['growth_mb_per_h']:+.2f} | {v['cpu_share']:.0%} |")  # fmt: skip
    lines += [
        "",
        f"| controller, {r['window_min']:.0f} min window | rate [Hz] | gap p99 [ms] | "
        "gap max [ms] | tick p50 [ms] | tick p99 [ms] | tick max [ms] | solve p99 [ms] | "
        "ticks without a fresh plan | mean error [m] |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for key in ("first", "last"):
        s = r[key]
        lines.append(
            f"| {key} | {s['rate_hz']:.2f} | {s['gap_p99_ms']:.1f} | {s['gap_max_ms']:.1f} | "
            f"{s['tick_p50_ms']:.2f} | {s['tick_p99_ms']:.2f} | {s['tick_max_ms']:.1f} | "
            f"{s['solve_p99_ms']:.2f} | {s['no_fresh_plan']} | {s['error_mean_m']:.4f} |"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
