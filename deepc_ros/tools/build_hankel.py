"""`build_hankel`: the offline Hankel builder (DESIGN.md sections 3, 6, 9; thesis §5.2.1).

Reads rosbag2 bags, puts the selected windows on the control grid (commands held, measurements
interpolated), builds one mosaic Hankel data set, checks persistency of excitation of
H_{T_ini+N}(u), scores the data's fitness for a reference and writes the artifact (.npz) and,
on request, a Markdown report with plots.

From Python (the demo and the tuner call it without a subprocess)::

    from deepc_ros.tools.build_hankel import build_artifact
    data = build_artifact(["bags/run1"], "hankel.npz", windows=["10:40"], reference=circle)

The numerics live in ``deepc_ros.core`` (resample, hankel, fitness, report); this module only
reads, orchestrates and reports errors as one line.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import math
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import yaml

from deepc_ros.core import fitness as fit
from deepc_ros.core.channels import POINT_NAMES
from deepc_ros.core.hankel import (
    RECOMMENDED_HR_Y,
    ArtifactError,
    HankelData,
    persistency_of_excitation,
)
from deepc_ros.core.reference import CircleReference, TimedPath
from deepc_ros.core.resample import (
    COMMANDS,
    JOINT_STATES,
    SHOVEL,
    AlignedWindow,
    ResampleError,
    Window,
    align_window,
    channel_source,
    control_grid,
    data_span,
    interpolate,
    parse_window,
    sample_channels,
    smooth_zero_phase,
)

#: Defaults (documented in --help): 1 s of past and of horizon at 20 Hz, longer than the valve
#: dead time of up to 0.7 s (thesis §5.2.1: T_ini and N at least as long as the delay).
DEFAULT_DT = 0.05
DEFAULT_T_INI = 20
DEFAULT_N = 20
DEFAULT_INPUTS = ("boom", "dipper")
DEFAULT_OUTPUTS = ("x", "z")
#: Default topic of each series role (DESIGN.md section 5).
DEFAULT_TOPICS = {
    JOINT_STATES: "joint_states",
    SHOVEL: "shovel_position",
    COMMANDS: "joint_velocity_commands",
}
DEFAULT_REF_PERIOD = 10.0


class BuildError(ValueError):
    """A user's mistake or unusable data: the message is the one line the CLI prints."""


# --- reference -------------------------------------------------------------------------------
def load_path_file(path: str | Path) -> TimedPath:
    """A reference path from YAML (a nav_msgs/Path as ``ros2 topic echo`` prints it) or CSV.

    CSV: columns ``t,x,z`` (or ``x,z`` without times), with or without a header row naming
    them (``t``/``time``, ``x``, ``z``; other columns ignored). YAML: ``poses`` with
    ``pose.position.{x,z}`` and ``header.stamp.{sec,nanosec}``; stamps are made relative to the
    first pose. Poses without times are taken as ``k * 0.05 s`` apart.
    """
    path = Path(path)
    if not path.is_file():
        raise BuildError(f"reference path file not found: {path}")
    try:
        if path.suffix.lower() in (".yaml", ".yml"):
            times, pts = _path_from_yaml(path)
        else:
            times, pts = _path_from_csv(path)
        if times is None:
            times = DEFAULT_DT * np.arange(len(pts))
        times = np.asarray(times, dtype=float)
        times = times - times[0] if times.size else times
        if times.size > 1 and not times[-1] > 0:
            raise ValueError("its stamps span no time")
        return TimedPath(times, np.asarray(pts, dtype=float).reshape(-1, 2))
    except (ValueError, KeyError, TypeError, IndexError, OSError, yaml.YAMLError) as exc:
        raise BuildError(f"cannot read reference path {path}: {_one_line(exc)}") from None


def _path_from_yaml(path: Path):
    # `ros2 topic echo` ends every message with '---': take the first document.
    doc = next((d for d in yaml.safe_load_all(path.read_text()) if d is not None), None)
    if isinstance(doc, dict) and "poses" not in doc and len(doc) == 1:
        doc = next(iter(doc.values()))  # e.g. {reference: {...}}
    poses = doc["poses"] if isinstance(doc, dict) else doc
    if not poses:
        raise ValueError("it has no poses")
    pts, times = [], []
    for p in poses:
        pos = p["pose"]["position"]
        pts.append((float(pos["x"]), float(pos["z"])))
        stamp = (p.get("header") or {}).get("stamp")
        if stamp is not None:
            times.append(float(stamp.get("sec", 0)) + 1e-9 * float(stamp.get("nanosec", 0)))
    has_times = len(times) == len(pts) and (len(pts) == 1 or max(times) > min(times))
    return (times if has_times else None), pts


def _path_from_csv(path: Path):
    rows = [r for r in csv.reader(path.read_text().splitlines()) if r and r[0].strip()]
    if not rows:
        raise ValueError("it is empty")
    header = None
    try:
        float(rows[0][0])
    except ValueError:
        header, rows = [h.strip().lower() for h in rows[0]], rows[1:]
    data = np.array([[float(v) for v in r] for r in rows], dtype=float)
    if data.ndim != 2 or data.shape[0] == 0:
        raise ValueError("it has no numeric rows")
    if header is not None:
        col = {h: i for i, h in enumerate(header)}
        tcol = col.get("t", col.get("time"))
        if "x" not in col or "z" not in col:
            raise ValueError("its header must name columns x and z")
        pts = data[:, [col["x"], col["z"]]]
        return (data[:, tcol] if tcol is not None else None), pts
    if data.shape[1] == 3:
        return data[:, 0], data[:, 1:]
    if data.shape[1] == 2:
        return None, data
    raise ValueError(f"expected columns t,x,z or x,z, got {data.shape[1]} columns")


def describe_reference(reference) -> dict | None:
    """JSON-ready description of a reference (artifact metadata)."""
    if reference is None:
        return None
    if isinstance(reference, CircleReference):
        return {
            "type": "circle",
            "center": reference.center.tolist(),
            "radius": reference.radius,
            "period": reference.period,
            "direction": reference.direction,
        }
    if isinstance(reference, TimedPath):
        return {
            "type": "path",
            "poses": int(reference.times.size),
            "duration": float(reference.times[-1] - reference.times[0]),
        }
    return {"type": type(reference).__name__}


# --- building --------------------------------------------------------------------------------
def roles_needed(inputs, outputs) -> dict[str, list[str]]:
    """The bag series (roles) the channels are read from, with the channel names of each."""
    need: dict[str, list[str]] = {}
    for kind, names in (("input", inputs), ("output", outputs)):
        for name in names:
            role, _ = channel_source(name, kind)
            need.setdefault(role, []).append(name)
    return need


def smooth_output_series(series_list, sources, need, cutoff_hz):
    """Copies of the bags' series with their output channels smoothed (`_smooth_outputs`);
    `need` is `roles_needed(inputs, outputs)`. What --smooth-outputs builds from, in one place
    (the pipeline scores held-out prediction on the same smoothed data)."""
    return [
        _smooth_outputs(series, source, need, cutoff_hz)
        for series, source in zip(series_list, sources, strict=True)
    ]


def _smooth_outputs(series, source, need, cutoff_hz):
    """A copy of one bag's series with its output channels smoothed (smooth_zero_phase)."""
    out = dict(series)
    for role, channels in need.items():
        if role == COMMANDS:
            continue
        s = series[role]
        t = np.asarray(s.t, dtype=float)
        values = np.array(s.values, dtype=float)
        order = np.argsort(t, kind="stable")
        for name in channels:
            if name not in s.names:
                continue  # reported by the sampling with the channels the topic has
            col = list(s.names).index(name)
            rows = order[np.isfinite(values[order, col])]
            try:
                values[rows, col] = smooth_zero_phase(t[rows], values[rows, col], cutoff_hz)
            except ResampleError as exc:
                raise BuildError(f"{source}: --smooth-outputs: {exc}") from None
        out[role] = dataclasses.replace(s, values=values)
    return out


def _check_topics(series, source, need, topics):
    for role, channels in need.items():
        if series.get(role) is None:
            raise BuildError(
                f"{source}: missing topic '{topics.get(role, role)}' ({role}), "
                f"needed for {', '.join(channels)}"
            )


def _align(series, source, bag, start, stop, dt, inputs, outputs, label) -> AlignedWindow:
    try:
        t, u, y = align_window(series, start, stop, dt, inputs, outputs)
    except ResampleError as exc:
        raise BuildError(f"{source}: window {label}: {exc}") from None
    xz = None
    if all(c in outputs for c in POINT_NAMES):
        xz = y[:, [list(outputs).index(c) for c in POINT_NAMES]]
    elif series.get(SHOVEL) is not None:
        try:
            xz = sample_channels(series, POINT_NAMES, "output", t, dt)
        except ResampleError:
            xz = None  # fitness without coverage/recognition; the Hankel data do not need it
    return AlignedWindow(source, bag, float(start), float(stop), t, u, y, xz)


def _explicit_windows(series_list, sources, windows, dt, inputs, outputs, roles):
    parsed = [w if isinstance(w, Window) else parse_window(str(w)) for w in windows or [":"]]
    aligned = []
    for w in parsed:
        if w.bag is not None and w.bag >= len(series_list):
            raise BuildError(
                f"window {w.label()}: there is no bag {w.bag} (bags 0..{len(series_list) - 1})"
            )
        bags = range(len(series_list)) if w.bag is None else [w.bag]
        for b in bags:
            series, source = series_list[b], sources[b]
            try:
                lo, hi = data_span(series, roles)
            except ResampleError as exc:
                raise BuildError(f"{source}: {exc}") from None
            start = w.start if w.start is not None else lo
            stop = w.stop if w.stop is not None else hi
            if stop <= start:
                raise BuildError(
                    f"{source}: window {w.label()} is beyond the data ({lo:.2f}-{hi:.2f} s)"
                )
            label = f"{start:g}:{stop:g}" if None in (w.start, w.stop) else w.label()
            aligned.append(_align(series, source, b, start, stop, dt, inputs, outputs, label))
    return aligned


def _bag_column_errors(series, lo, hi, dt, snippets):
    """Recognition errors (S, c) of every column of a whole bag on the grid from `lo`.

    Candidate windows start on this grid, so each one's errors are a slice of it: the columns
    are scored once, not once per overlapping candidate. Across a gap the values are
    meaningless, but a candidate containing a gap is rejected anyway.
    """
    s = series[SHOVEL]
    idx = [list(s.names).index(c) for c in POINT_NAMES]
    v = np.asarray(s.values, dtype=float)[:, idx]
    keep = np.all(np.isfinite(v), axis=1)
    grid = control_grid(lo, hi + 1e-9, dt)
    xz = interpolate(np.asarray(s.t, dtype=float)[keep], v[keep], grid)
    return fit.column_errors(snippets, xz, dtype=np.float32)


def _auto_windows(
    series_list,
    sources,
    k,
    *,
    dt,
    L,
    inputs,
    outputs,
    roles,
    ref,
    hr_y,
    radius,
    cutoff_hz,
    progress,
):
    """The k non-overlapping candidate windows that maximise the fitness (select_windows).

    Candidates are windows of the length that gives hr_y with k windows, every second (or a
    quarter window, if shorter) through every bag; windows with a gap are not candidates.
    """
    if ref is None:
        raise BuildError(
            "--auto-windows needs a reference (--ref-center/--ref-radius or --ref-path)"
        )
    for series, source in zip(series_list, sources, strict=True):
        if series.get(SHOVEL) is None:
            raise BuildError(f"{source}: --auto-windows needs the shovel_position topic")
    columns = math.ceil(hr_y * len(outputs) * L)
    samples = math.ceil(columns / k) + L - 1
    length = samples * dt
    step = max(1, round(min(1.0, length / 4) / dt))  # candidate stride in samples
    ref_points, snippets = ref
    cands = []
    for b, (series, source) in enumerate(zip(series_list, sources, strict=True)):
        try:
            lo, hi = data_span(series, roles)
        except ResampleError as exc:
            raise BuildError(f"{source}: {exc}") from None
        n_start = int(math.floor((hi - lo - length) / dt + 1e-9)) + 1
        cands += [(b, lo, j) for j in range(0, max(n_start, 0), step)]
    errors: dict[int, np.ndarray] = {}
    feats = []
    for b, lo, j in _progress(cands, progress, "scoring candidate windows"):
        series = series_list[b]
        start = lo + j * dt
        try:
            w = _align(series, sources[b], b, start, start + length, dt, inputs, outputs, "")
        except BuildError:
            continue  # a gap inside: not a candidate
        if w.xz is None:
            continue  # a gap in the shovel position only: no coverage to score
        if b not in errors:
            errors[b] = _bag_column_errors(series, lo, data_span(series, roles)[1], dt, snippets)
        e = errors[b][:, j : j + samples - L + 1]
        rec = e.min(axis=1) if e.shape[1] == samples - L + 1 else None
        feats.append((w, fit.window_features(w.u, dt, w.xz, ref_points, snippets, cutoff_hz, rec)))
    if not feats:
        raise BuildError(
            f"no gap-free window of {length:g} s ({samples} samples, for hr_y = {hr_y:g} in "
            f"{k} windows) fits in the bags: ask for fewer --auto-windows or record longer"
        )
    spans = [(w.bag, w.start, w.stop) for w, _ in feats]
    chosen = fit.select_windows([f for _, f in feats], spans, k, radius)
    if len(chosen) < k:
        raise BuildError(
            f"only {len(chosen)} non-overlapping windows of {length:g} s fit in the bags, "
            f"{k} asked: ask for fewer --auto-windows or record longer"
        )
    return [feats[i][0] for i in chosen], len(feats)


def _progress(items, enabled, desc):
    if not enabled:
        return items
    from tqdm import tqdm

    return tqdm(items, desc=desc, unit="win", leave=False, disable=None)


def build_from_series(
    series_list: Sequence[Mapping[str, object]],
    sources: Sequence[str],
    out: str | Path | None = None,
    *,
    windows: Sequence[str | Window] | None = None,
    auto_windows: int | None = None,
    t_ini: int = DEFAULT_T_INI,
    n: int = DEFAULT_N,
    dt: float = DEFAULT_DT,
    inputs: Sequence[str] = DEFAULT_INPUTS,
    outputs: Sequence[str] = DEFAULT_OUTPUTS,
    reference=None,
    coverage_radius: float = fit.DEFAULT_COVERAGE_RADIUS,
    cutoff_hz: float = fit.DEFAULT_CUTOFF_HZ,
    hr_y: float = RECOMMENDED_HR_Y,
    allow_not_pe: bool = False,
    report_dir: str | Path | None = None,
    topics: Mapping[str, str] | None = None,
    progress: bool = False,
    smooth_outputs_hz: float | None = None,
) -> HankelData:
    """Hankel data from already-read series (one mapping role -> Series per bag).

    Same as :func:`build_artifact` without the bag reading; BuildError on unusable input.
    `smooth_outputs_hz`: zero-phase low-pass of the recorded output channels before any
    window is taken (core.resample.smooth_zero_phase; None: the data as recorded). It changes
    the data, which the artifact's meta records; meant for noisy sensors (README, noise).
    """
    inputs, outputs = tuple(inputs), tuple(outputs)
    topics = {**DEFAULT_TOPICS, **(topics or {})}
    if len(series_list) != len(sources) or not series_list:
        raise BuildError("give at least one bag (and one source name per bag)")
    if t_ini < 1 or n < 1:
        raise BuildError(f"--t-ini and --n must be >= 1, got {t_ini} and {n}")
    if not (math.isfinite(dt) and dt > 0):
        raise BuildError(f"--dt must be a positive number of seconds, got {dt}")
    if not inputs or not outputs:
        raise BuildError("give at least one input and one output channel")
    for names, what in ((inputs, "inputs"), (outputs, "outputs")):
        if len(set(names)) != len(names):
            raise BuildError(f"--{what} lists a channel twice: {','.join(names)}")
    try:
        need = roles_needed(inputs, outputs)
    except ValueError as exc:
        raise BuildError(str(exc)) from None
    if auto_windows is not None and windows:
        raise BuildError("use either --window or --auto-windows, not both")
    if auto_windows is not None and auto_windows < 1:
        raise BuildError(f"--auto-windows must be >= 1, got {auto_windows}")
    for series, source in zip(series_list, sources, strict=True):
        _check_topics(series, source, need, topics)
    if smooth_outputs_hz is not None:
        series_list = smooth_output_series(series_list, sources, need, smooth_outputs_hz)
    L = int(t_ini) + int(n)
    ref = fit.reference_samples(reference, dt, L) if reference is not None else None
    roles = list(need)

    if auto_windows is not None:
        aligned, n_candidates = _auto_windows(
            series_list,
            sources,
            auto_windows,
            dt=dt,
            L=L,
            inputs=inputs,
            outputs=outputs,
            roles=roles,
            ref=ref,
            hr_y=hr_y,
            radius=coverage_radius,
            cutoff_hz=cutoff_hz,
            progress=progress,
        )
        selection = {
            "mode": "auto",
            "k": auto_windows,
            "hr_y_target": hr_y,
            "candidates": n_candidates,
        }
    else:
        try:
            aligned = _explicit_windows(series_list, sources, windows, dt, inputs, outputs, roles)
        except ValueError as exc:  # a malformed window spec
            raise BuildError(str(exc)) from None
        selection = {"mode": "manual"}
    for w in aligned:
        if w.samples < L:
            raise BuildError(
                f"{w.source}: window {w.start:g}:{w.stop:g} s has {w.samples} samples at "
                f"dt = {dt:g} s, too few for T_ini + N = {L}: lengthen it or lower --t-ini/--n"
            )

    pe = persistency_of_excitation([w.u for w in aligned], L)
    if not pe.is_pe and not allow_not_pe:
        raise BuildError(f"{pe.describe()}; excite more or pass --allow-not-pe")

    ref_points, snippets = ref if ref is not None else (None, None)
    feats = [
        fit.window_features(w.u, dt, w.xz, ref_points, snippets, cutoff_hz=cutoff_hz)
        for w in aligned
    ]
    scores = fit.combine(feats, coverage_radius, inputs)
    meta = {
        "tool": "build_hankel",
        # row k pairs the measurement of tick k with the command answering it (control_loop)
        "pairing": "same",
        "sources": [str(s) for s in sources],
        "windows": [w.describe() for w in aligned],
        "window_selection": selection,
        "smooth_outputs_hz": None if smooth_outputs_hz is None else float(smooth_outputs_hz),
        "topics": {role: topics[role] for role in roles},
        "pe": {
            "order": pe.order,
            "rank": pe.rank,
            "rows": pe.rows,
            "columns": pe.columns,
            "is_pe": pe.is_pe,
            "allowed_not_pe": bool(allow_not_pe and not pe.is_pe),
        },
        "recommended_columns": math.ceil(RECOMMENDED_HR_Y * len(outputs) * L),
        "fitness": scores.as_dict(),
        "fitness_parameters": {"coverage_radius": coverage_radius, "cutoff_hz": cutoff_hz},
        "reference": describe_reference(reference),
    }
    data = HankelData.from_trajectories(
        [w.u for w in aligned],
        [w.y for w in aligned],
        t_ini,
        n,
        dt=dt,
        input_names=inputs,
        output_names=outputs,
        meta=meta,
    )
    if out is not None:
        try:
            data.save(out)
        except (OSError, ValueError) as exc:
            raise BuildError(f"cannot write the artifact {out}: {exc}") from None
    if report_dir is not None:
        from deepc_ros.core.report import write_report

        write_report(report_dir, data, aligned, scores, ref_points, coverage_radius, out)
    return data


def read_bags(
    bags: Sequence[str | Path], topics: Mapping[str, str] | None = None, progress: bool = False
) -> list[dict]:
    """Series of every bag (deepc_ros.bagio.read_series); BuildError naming an unreadable bag."""
    from deepc_ros.bagio import BagError
    from deepc_ros.bagio.read import read_series

    topics = {**DEFAULT_TOPICS, **(topics or {})}
    out = []
    for bag in _progress(list(bags), progress and len(bags) > 1, "reading bags"):
        try:
            out.append(read_series([bag], topics=topics))
        except (BagError, OSError) as exc:
            raise BuildError(f"cannot read bag {bag}: {exc}") from None
    return out


def build_artifact(
    bags: Sequence[str | Path],
    out: str | Path | None,
    *,
    topics: Mapping[str, str] | None = None,
    progress: bool = False,
    **kwargs,
) -> HankelData:
    """Read `bags`, build the Hankel data and write the artifact `out` (None: don't write).

    Keyword arguments as :func:`build_from_series`: windows (``"START:STOP"`` strings or
    Window), auto_windows, t_ini, n, dt, inputs, outputs, reference (CircleReference,
    TimedPath or None), coverage_radius, cutoff_hz, hr_y, allow_not_pe, report_dir,
    smooth_outputs_hz.
    Raises BuildError (a ValueError) with a one-line message on bad input.
    """
    bags = [str(b) for b in bags]
    series = read_bags(bags, topics, progress)
    return build_from_series(series, bags, out, topics=topics, progress=progress, **kwargs)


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


class _Formatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows a default only where there is one."""

    def _get_help_string(self, action):
        if action.default in (None, False) or action.default is argparse.SUPPRESS:
            return action.help
        return super()._get_help_string(action)


class _OneLineParser(argparse.ArgumentParser):
    """argparse whose usage errors are one line on stderr (exit 2)."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}\n")


def make_parser() -> argparse.ArgumentParser:
    """The command-line interface (DESIGN.md section 9)."""
    p = _OneLineParser(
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
        formatter_class=_Formatter,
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
        "Default: all of every bag",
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
        "fitness for the reference, sized so the data reach --hr-y",
    )
    p.add_argument(
        "--t-ini",
        type=_positive_int,
        default=DEFAULT_T_INI,
        metavar="N",
        help="past samples T_ini (20 = 1 s at 20 Hz, longer than the valves' 0.7 s dead time)",
    )
    p.add_argument(
        "--n",
        type=_positive_int,
        default=DEFAULT_N,
        metavar="N",
        help="prediction horizon N in samples",
    )
    p.add_argument(
        "--dt",
        type=_positive_float,
        default=DEFAULT_DT,
        metavar="S",
        help="control period in seconds",
    )
    p.add_argument(
        "--inputs",
        type=_names,
        default=",".join(DEFAULT_INPUTS),
        metavar="NAMES",
        help="input channels: joint velocity commands, e.g. boom,dipper",
    )
    p.add_argument(
        "--outputs",
        type=_names,
        default=",".join(DEFAULT_OUTPUTS),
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
        default=RECOMMENDED_HR_Y,
        metavar="R",
        help="output Hankel ratio that --auto-windows aims for (thesis Fig. 5.1)",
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
        default=fit.DEFAULT_COVERAGE_RADIUS,
        metavar="M",
        help="coverage radius rho of the coverage score, m",
    )
    ref.add_argument(
        "--cutoff",
        type=_positive_float,
        default=fit.DEFAULT_CUTOFF_HZ,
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


def main(argv=None) -> int:
    """Entry point: 0 on success, 1 with one line on stderr on bad input (2 for usage)."""
    args = make_parser().parse_args(argv)
    topics = {
        JOINT_STATES: args.joint_states_topic,
        SHOVEL: args.shovel_topic,
        COMMANDS: args.commands_topic,
    }
    try:
        reference = _reference_from_args(args)
        data = build_artifact(
            args.bags,
            args.out,
            topics=topics,
            progress=not args.no_progress,
            windows=args.window,
            auto_windows=args.auto_windows,
            t_ini=args.t_ini,
            n=args.n,
            dt=args.dt,
            inputs=args.inputs,
            outputs=args.outputs,
            reference=reference,
            coverage_radius=args.coverage_radius,
            cutoff_hz=args.cutoff,
            hr_y=args.hr_y,
            allow_not_pe=args.allow_not_pe,
            smooth_outputs_hz=args.smooth_outputs,
            report_dir=args.report,
        )
    except (BuildError, ArtifactError, ValueError, OSError) as exc:
        print(f"build_hankel: error: {_one_line(exc)}", file=sys.stderr)
        return 1
    s, f = data.meta, data.meta["fitness"]  # save() put the summary into the metadata
    scores = ", ".join(
        f"{k} {f[k]:.2f}"
        for k in ("coverage", "smoothness", "recognition", "overall")
        if f[k] is not None
    )
    warn = "" if s["is_pe"] else " (NOT persistently exciting: --allow-not-pe)"
    print(
        f"wrote {args.out}: {len(s['window_lengths'])} window(s), {s['columns']} columns, "
        f"hr_u {s['hr_u']:.2f}, hr_y {s['hr_y']:.2f} (T for hr_y 2.5: {s['recommended_T']}), "
        f"PE rank {s['pe_rank']}/{s['pe_rows']}{warn}; fitness: {scores}"
    )
    if args.report:
        print(f"report: {Path(args.report) / 'report.md'}")
    return 0


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


if __name__ == "__main__":
    sys.exit(main())
