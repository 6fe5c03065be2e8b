"""``python -m deepc_ros.bagio {recover,info} BAG ...``: repair or summarise bags."""

from __future__ import annotations

import argparse
import sys

from deepc_ros.bagio.common import BagError
from deepc_ros.bagio.read import bag_infos
from deepc_ros.bagio.repair import recover_bag


def main(argv=None) -> int:
    """`recover` makes bags left by a killed recording readable; `info` summarises bags."""
    parser = argparse.ArgumentParser(prog="python -m deepc_ros.bagio", description=main.__doc__)
    sub = parser.add_subparsers(dest="cmd", required=True)
    sub.add_parser("recover", help="repair bags a killed recording left").add_argument(
        "bags", nargs="+"
    )
    sub.add_parser("info", help="start, duration and topics of bags").add_argument(
        "bags", nargs="+"
    )
    args = parser.parse_args(argv)
    try:
        if args.cmd == "recover":
            for bag in args.bags:
                fixed = recover_bag(bag)
                print(f"{bag}: " + (f"recovered {len(fixed)} bag(s)" if fixed else "complete"))
        else:
            for info in bag_infos(args.bags):
                print(f"{info.path}: {info.duration:.2f} s from t={info.offset:.2f} s")
                for topic, (msgtype, count) in sorted(info.topics.items()):
                    print(f"  {topic:32s} {msgtype:36s} {count:7d}")
    except BagError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
