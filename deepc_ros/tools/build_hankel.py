"""`build_hankel`: the offline Hankel builder, a thin command line over core.artifact.

Reads rosbag2 bags (deepc_ros.bagio.read), builds the artifact as a `BuildConfig` says
(deepc_ros.core.artifact: windows, alignment, smoothing, selection, PE, fitness, coverage),
writes the .npz and, on request, a Markdown report with plots, and prints one summary line
(warnings and errors: one line each on stderr). docs/design.md sections 5, 7 and 8.

Without --window the windows are chosen so that the data reach --hr-y (2.5): by fitness for
the reference when one is given, otherwise for the recording's own path, one or two windows
by held-out prediction error; the summary says which. ``--window :`` takes all of every bag
(and warns when the artifact is then too large for the controller's period).

From Python, build without this module::

    from deepc_ros.bagio.read import read_bags
    from deepc_ros.core.artifact import BuildConfig, build
    data = build(read_bags(["bags/run1"]), ["bags/run1"], BuildConfig(windows=("10:40",)))
    data.save("hankel.npz")
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from deepc_ros.bagio import BagError
from deepc_ros.bagio.read import read_bags
from deepc_ros.core.artifact import (
    BuildConfig,
    BuildError,
    build_result,
    describe_selection,
    load_path_file,
    one_line,
)
from deepc_ros.core.hankel import ArtifactError
from deepc_ros.core.reference import CircleReference
from deepc_ros.core.resample import (
    COMMANDS,
    DEFAULT_TOPICS,
    JOINT_STATES,
    SHOVEL,
    Window,
    parse_window,
)
from deepc_ros.tools.cli import OneLineParser

#: Default period of a circle reference given by centre and radius [s].
DEFAULT_REF_PERIOD = 10.0


# --- command line ----------------------------------------------------------------------------
def _names(text: str) -> tuple[str, ...]:
    names = tuple(s.strip() for s in text.split(",") if s.strip())
    if not names:
        raise argparse.ArgumentTypeError("give comma-separated channel names")
    return names


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not an integer") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
    return v


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not a number") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"must be > 0, got {v}")
    return v


def _window(text: str) -> Window:
    try:
        return parse_window(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def make_parser() -> argparse.ArgumentParser:
    """The command-line interface (docs/design.md section 8)."""
    p = OneLineParser(
        prog="build_hankel",
        description=(
            "Build a DeePC Hankel artifact (.npz) from rosbag2 bags: select windows, resample "
            "to the control grid (commands held, measurements interpolated), check persistency "
            "of excitation and score the data fitness for a reference (thesis 5.2.1)."
        ),
        epilog=(
            "Example: build_hankel bags/collect --window 5:35 --out hankel.npz "
            "--ref-center 4.0 -1.0 --ref-radius 0.5 --report report/"
        ),
    )
    p.add_argument("bags", nargs="+", metavar="BAG", help="rosbag2 bag directories (or files)")
    p.add_argument("--out", required=True, metavar="FILE.npz", help="artifact to write")
    p.add_argument(
        "--window",
        action="append",
        type=_window,
        metavar="[K@]START:STOP",
        help="time window in seconds from the bag start, in every bag or only in bag K "
        "(0-based position in the BAG list); START or STOP may be empty (data start/end); "
        "repeat for several windows (one mosaic Hankel). Bag start = its first message. "
        "':' is all of every bag. Default: windows chosen to reach --hr-y (by fitness for the "
        "reference, or for the recording's own path without one)",
    )
    p.add_argument(
        "--smooth-outputs",
        type=_positive_float,
        metavar="HZ",
        help="zero-phase low-pass (Butterworth, 2nd order) of the recorded outputs at this "
        "cutoff before windowing: for noisy sensors; changes the data (recorded in the "
        "artifact). 0.7 Hz kept noisy 30 s runs bounded where raw data drift (README)",
    )
    p.add_argument(
        "--auto-windows",
        type=_positive_int,
        metavar="K",
        help="instead of --window: choose the K non-overlapping windows that maximise the "
        "fitness for the reference, sized so the data reach --hr-y (default without "
        "--window: 1 or 2, whichever predicts the rest of the recording better)",
    )
    p.add_argument(
        "--t-ini",
        type=_positive_int,
        default=BuildConfig.t_ini,
        metavar="N",
        help="past samples T_ini (what the recommended controller profile runs; the horizon "
        "N = 1 s covers the valves' dead time of up to 0.7 s)",
    )
    p.add_argument(
        "--n",
        type=_positive_int,
        default=BuildConfig.n,
        metavar="N",
        help="prediction horizon N in samples",
    )
    p.add_argument(
        "--dt",
        type=_positive_float,
        default=BuildConfig.dt,
        metavar="S",
        help="control period in seconds",
    )
    p.add_argument(
        "--inputs",
        type=_names,
        default=",".join(BuildConfig.inputs),
        metavar="NAMES",
        help="input channels: joint velocity commands, e.g. boom,dipper",
    )
    p.add_argument(
        "--outputs",
        type=_names,
        default=",".join(BuildConfig.outputs),
        metavar="NAMES",
        help="output channels: x,z (shovel point) and/or joint angles",
    )
    p.add_argument("--report", metavar="DIR", help="write report.md and PNG plots into DIR")
    p.add_argument(
        "--allow-not-pe",
        action="store_true",
        help="write the artifact even if the inputs are not persistently exciting",
    )
    p.add_argument(
        "--hr-y",
        type=_positive_float,
        default=BuildConfig.hr_y,
        metavar="R",
        help="output Hankel ratio that chosen windows aim for (thesis Fig. 5.1: 2-2.5; more "
        "columns make every solve of the controller slower)",
    )
    ref = p.add_argument_group("reference (for the coverage and recognition scores)")
    ref.add_argument(
        "--ref-center",
        type=float,
        nargs=2,
        metavar=("X", "Z"),
        help="circle centre in the cabin frame, m",
    )
    ref.add_argument("--ref-radius", type=_positive_float, metavar="R", help="circle radius, m")
    ref.add_argument(
        "--ref-period",
        type=_positive_float,
        default=DEFAULT_REF_PERIOD,
        metavar="S",
        help="circle period, s",
    )
    ref.add_argument("--ref-clockwise", action="store_true", help="circle runs clockwise")
    ref.add_argument(
        "--ref-path",
        metavar="FILE",
        help="path reference: nav_msgs/Path YAML, or CSV with columns t,x,z",
    )
    ref.add_argument(
        "--coverage-radius",
        type=_positive_float,
        default=BuildConfig.coverage_radius,
        metavar="M",
        help="coverage radius rho of the coverage score, m",
    )
    ref.add_argument(
        "--cutoff",
        type=_positive_float,
        default=BuildConfig.cutoff_hz,
        metavar="HZ",
        help="smoothness cutoff frequency, Hz",
    )
    top = p.add_argument_group("topics")
    top.add_argument(
        "--joint-states-topic",
        default=DEFAULT_TOPICS[JOINT_STATES],
        metavar="NAME",
        help="sensor_msgs/JointState joint angles",
    )
    top.add_argument(
        "--shovel-topic",
        default=DEFAULT_TOPICS[SHOVEL],
        metavar="NAME",
        help="geometry_msgs/PointStamped shovel contact point",
    )
    top.add_argument(
        "--commands-topic",
        default=DEFAULT_TOPICS[COMMANDS],
        metavar="NAME",
        help="joint velocity commands",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def _reference_from_args(args):
    if args.ref_path and (args.ref_center or args.ref_radius):
        raise BuildError("give either a circle (--ref-center/--ref-radius) or --ref-path")
    if args.ref_path:
        return load_path_file(args.ref_path)
    if args.ref_center is None and args.ref_radius is None:
        return None
    if args.ref_center is None or args.ref_radius is None:
        raise BuildError("a circle reference needs both --ref-center X Z and --ref-radius R")
    try:
        return CircleReference(
            args.ref_center,
            args.ref_radius,
            args.ref_period,
            direction=-1 if args.ref_clockwise else 1,
        )
    except ValueError as exc:
        raise BuildError(str(exc)) from None


def config_from_args(args) -> BuildConfig:
    """The BuildConfig of parsed command-line arguments (BuildError on a bad combination)."""
    return BuildConfig(
        t_ini=args.t_ini,
        n=args.n,
        dt=args.dt,
        inputs=args.inputs,
        outputs=args.outputs,
        windows=args.window,
        auto_windows=args.auto_windows,
        hr_y=args.hr_y,
        reference=_reference_from_args(args),
        coverage_radius=args.coverage_radius,
        cutoff_hz=args.cutoff,
        smooth_outputs_hz=args.smooth_outputs,
        allow_not_pe=args.allow_not_pe,
        topics={
            JOINT_STATES: args.joint_states_topic,
            SHOVEL: args.shovel_topic,
            COMMANDS: args.commands_topic,
        },
    )


def main(argv=None) -> int:
    """Entry point: 0 on success, 1 with one line on stderr on bad input (2 for usage)."""
    args = make_parser().parse_args(argv)
    try:
        cfg = config_from_args(args)
        result = build_result(
            read_bags(args.bags, cfg.topics), args.bags, cfg, progress=not args.no_progress
        )
        result.write(args.out, args.report)
    except (BuildError, BagError, ArtifactError, ValueError, OSError) as exc:
        print(f"build_hankel: error: {one_line(exc)}", file=sys.stderr)
        return 1
    s, f = result.data.meta, result.data.meta["fitness"]  # save() put the summary in the meta
    scores = ", ".join(
        f"{k} {f[k]:.2f}"
        for k in ("coverage", "smoothness", "recognition", "overall")
        if f[k] is not None
    )
    warn = "" if s["is_pe"] else " (NOT persistently exciting: --allow-not-pe)"
    print(
        f"wrote {args.out}: {len(s['window_lengths'])} window(s), {s['columns']} columns, "
        f"hr_u {s['hr_u']:.2f}, hr_y {s['hr_y']:.2f} (T for hr_y 2.5: {s['recommended_T']}), "
        f"PE rank {s['pe_rank']}/{s['pe_rows']}{warn}; fitness: {scores}; "
        f"windows: {describe_selection(s)}"
    )
    if result.coverage is not None:
        print(result.coverage.describe())
    if args.report:
        print(f"report: {Path(args.report) / 'report.md'}")
    for text in result.warnings:
        print(f"build_hankel: warning: {text}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
