"""Memory the bag recorder keeps per flush, and what a shift costs: the data_collector's RSS
growth in the soak, explained.

    python benchmarks/bench_bag_memory.py [--minutes 30] [--split 0]

Writes 4 topics at 20 Hz through deepc_ros.bagio.record.BagRecorder (the data_collector's
writer) with one flush per 0.5 s of bag time (its default flush_period), measured with
tracemalloc, and prints the kept bytes per flush, the growth per hour, the largest sources,
and with --split S the same with a new bag part every S seconds.
"""

from __future__ import annotations

import argparse
import tempfile
import tracemalloc
from pathlib import Path

from rosbags.typesys import Stores, get_typestore

from deepc_ros.bagio.record import BagRecorder

TOPICS = [f"/topic_{i}" for i in range(4)]
TICKS_PER_FLUSH = 10  # 20 Hz, flush_period 0.5 s


def _message() -> bytes:
    ts = get_typestore(Stores.ROS2_JAZZY)
    t = ts.types
    msg = t["geometry_msgs/msg/PointStamped"](
        t["std_msgs/msg/Header"](t["builtin_interfaces/msg/Time"](0, 0), "base"),
        t["geometry_msgs/msg/Point"](1.0, 2.0, 3.0),
    )
    return ts.serialize_cdr(msg, "geometry_msgs/msg/PointStamped")


def measure(minutes: float, split: float) -> dict:
    data = _message()
    rec = BagRecorder(Path(tempfile.mkdtemp()) / "bag", fsync=False, split_duration=split)
    rec.open()
    for name in TOPICS:
        rec.add_topic(name, "geometry_msgs/msg/PointStamped")
    tick = 0

    def run(flushes: int) -> None:
        nonlocal tick
        for _ in range(flushes):
            for _ in range(TICKS_PER_FLUSH):
                for name in TOPICS:
                    rec.write(name, tick * 50_000_000, data)
                tick += 1
            rec.flush()

    tracemalloc.start()
    run(120)  # one minute of warm-up
    before, m0 = tracemalloc.take_snapshot(), tracemalloc.get_traced_memory()[0]
    flushes = int(minutes * 120)
    run(flushes)
    after, m1 = tracemalloc.take_snapshot(), tracemalloc.get_traced_memory()[0]
    tracemalloc.stop()
    rec.close()
    per = (m1 - m0) / flushes
    top = [str(s) for s in after.compare_to(before, "lineno")[:3]]
    return {"per_flush_b": per, "mb_per_h": per * 7200 / 1e6, "top": top}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--minutes", type=float, default=30.0, help="bag time recorded [min]")
    p.add_argument("--split", type=float, default=0.0, help="split_duration [s] (0: one bag)")
    args = p.parse_args()
    print("| split_duration [s] | bag minutes | kept per flush [B] | growth [MB/h] |")
    print("|---|---|---|---|")
    results = [(s, measure(args.minutes, s)) for s in sorted({0.0, args.split})]
    for split, r in results:
        print(f"| {split:g} | {args.minutes:g} | {r['per_flush_b']:.0f} | {r['mb_per_h']:.2f} |")
    for split, r in results:
        print(f"\nlargest growth, split_duration {split:g}:")
        print("\n".join(r["top"]))


if __name__ == "__main__":
    main()
