"""Building a Hankel artifact from recorded series: windows, alignment, smoothing, selection,
PE check, fitness and the reference-coverage verdict (thesis §5.2.1; docs/design.md, artifact).

`build(series_list, sources, cfg)` turns what a bag reader returns (one mapping role ->
`core.resample.Series` per recording) into `HankelData` with its metadata; `BuildConfig` holds
every setting in one frozen object. Where the windows come from:

- ``cfg.windows`` given: exactly those (``Window`` or ``"[K@]START:STOP"``; ``":"`` is all of
  every recording);
- otherwise windows are *chosen*, sized so that the data reach ``cfg.hr_y`` (thesis Fig. 5.1:
  2-2.5; a larger artifact makes every solve slower): candidate windows every second through
  every recording, gap-free, scored by fitness (core.fitness) and picked greedily
  (fitness.select_windows). They are scored against ``cfg.reference``, or, without one,
  against the recording's own shovel path: then the windows that best cover and reproduce
  what the whole recording did win. ``cfg.auto_windows`` is the number of windows, or a tuple
  of candidate numbers: each is built and the one whose held-out N-step prediction error
  (fitness.prediction_error on the rest of the recording, on the data the artifact is built
  from) is lowest is kept. Default (None): `DEFAULT_AUTO_WINDOWS`.

With a reference, `coverage_of` says how much of it lies inside the data, in shovel space and
in joint space; the verdict goes into the metadata and, below `COVERAGE_THRESHOLD`, into
`BuildResult.warnings`. Saving (`HankelData.save`) and the report (core.report) stay outside
`build`; `BuildResult.write` does both for callers that want both. Every problem with the input
is a `BuildError` (a ValueError) whose message is one line naming it. No ROS.
"""

from __future__ import annotations

import csv
import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from deepc_ros.core import fitness as fit
from deepc_ros.core.channels import ACTIVE_JOINTS, JOINT_NAMES, POINT_NAMES, joint_indices
from deepc_ros.core.hankel import RECOMMENDED_HR_Y, HankelData, persistency_of_excitation
from deepc_ros.core.kinematics import (
    NOMINAL_SHOVEL,
    NOMINAL_TELESCOPE,
    forward_kinematics,
    inverse_kinematics_2dof,
    jacobian,
)
from deepc_ros.core.reference import CircleReference, TimedPath
from deepc_ros.core.resample import (
    COMMANDS,
    DEFAULT_TOPICS,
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

#: Candidate window counts when windows are chosen and no count is given. Neither one nor two
#: pieces suits all data (a mosaic of two covers more of a circle but can predict worse), so
#: both are built and the held-out prediction error decides (see the pipeline's measurements).
DEFAULT_AUTO_WINDOWS = (1, 2)
#: Above this output Hankel ratio a warning says the controller will miss its period: the
#: dense solves grow with the column count (an all-of-a-60-s-bag artifact, hr_y 14.5, timed out
#: on every tick at 20 Hz).
REALTIME_HR_Y = 4.0
#: Share of the reference that must lie inside the data's coverage (shovel and joint space)
#: for the verdict to be ok (below: a warning). Calibrated on circles shifted away from their
#: data (benchmarks/coverage_calibration.py, docs/results): every run at >= 0.9 met the 2-DOF
#: targets, below it some did not.
COVERAGE_THRESHOLD = 0.9
#: Below this share (in shovel space) the data cannot serve the reference: the demo and the
#: suite stop with one line (the lowest coverage at which a calibration run still met the
#: targets was 0.24).
COVERAGE_STOP = 0.2


class BuildError(ValueError):
    """A user's mistake or unusable data: the message is the one line a CLI prints."""


@dataclass(frozen=True)
class BuildConfig:
    """Every setting of a build (the defaults size an artifact for the real-time controller).

    t_ini, n, dt: past and horizon samples and the control period (T_ini 10 and N 20 are
    what the recommended controller profile runs; N = 1 s covers the valves' 0.7 s dead
    time). inputs, outputs: channel names (joints; ``x``/``z`` and/or joint angles).
    windows: explicit windows (None or empty: chosen, see the module docstring);
    auto_windows: the number of chosen windows, or a tuple of candidate numbers (None:
    DEFAULT_AUTO_WINDOWS); hr_y: the output Hankel ratio chosen windows aim for.
    reference: CircleReference, TimedPath or None (fitness, choice, coverage verdict);
    coverage_radius [m], cutoff_hz: fitness parameters (core.fitness). smooth_outputs_hz:
    zero-phase low-pass of the recorded outputs before windowing (noisy sensors; None: as
    recorded). allow_not_pe: keep inputs that are not persistently exciting. topics: role ->
    topic name, for messages and metadata.
    """

    t_ini: int = 10
    n: int = 20
    dt: float = 0.05
    inputs: tuple[str, ...] = ACTIVE_JOINTS[2]
    outputs: tuple[str, ...] = POINT_NAMES
    windows: tuple[Window, ...] | None = None
    auto_windows: int | tuple[int, ...] | None = None
    hr_y: float = RECOMMENDED_HR_Y
    reference: CircleReference | TimedPath | None = None
    coverage_radius: float = fit.DEFAULT_COVERAGE_RADIUS
    cutoff_hz: float = fit.DEFAULT_CUTOFF_HZ
    smooth_outputs_hz: float | None = None
    allow_not_pe: bool = False
    topics: Mapping[str, str] = field(default_factory=lambda: dict(DEFAULT_TOPICS))

    def __post_init__(self):
        set_ = object.__setattr__
        set_(self, "inputs", tuple(self.inputs))
        set_(self, "outputs", tuple(self.outputs))
        set_(self, "topics", {**DEFAULT_TOPICS, **dict(self.topics or {})})
        if self.t_ini < 1 or self.n < 1:
            raise BuildError(f"--t-ini and --n must be >= 1, got {self.t_ini} and {self.n}")
        set_(self, "t_ini", int(self.t_ini))
        set_(self, "n", int(self.n))
        if not (math.isfinite(self.dt) and self.dt > 0):
            raise BuildError(f"--dt must be a positive number of seconds, got {self.dt}")
        if not self.inputs or not self.outputs:
            raise BuildError("give at least one input and one output channel")
        for names, what in ((self.inputs, "inputs"), (self.outputs, "outputs")):
            if len(set(names)) != len(names):
                raise BuildError(f"--{what} lists a channel twice: {','.join(names)}")
        try:
            roles_needed(self.inputs, self.outputs)
            windows = tuple(
                w if isinstance(w, Window) else parse_window(str(w)) for w in self.windows or ()
            )
        except ValueError as exc:  # an unknown channel, a malformed window
            raise BuildError(str(exc)) from None
        set_(self, "windows", windows or None)
        counts = self.auto_windows
        if counts is not None:
            if self.windows is not None:
                raise BuildError("use either --window or --auto-windows, not both")
            counts = (counts,) if isinstance(counts, int | np.integer) else tuple(counts)
            if not counts or any(int(k) < 1 for k in counts):
                raise BuildError(f"--auto-windows must be >= 1, got {self.auto_windows}")
            counts = tuple(int(k) for k in counts)
            set_(self, "auto_windows", counts[0] if len(counts) == 1 else counts)
        if not (math.isfinite(self.hr_y) and self.hr_y > 0):
            raise BuildError(f"--hr-y must be > 0, got {self.hr_y}")

    @property
    def L(self) -> int:
        """Hankel depth T_ini + N."""
        return self.t_ini + self.n

    def window_counts(self) -> tuple[int, ...]:
        """Candidate numbers of chosen windows (empty with explicit windows)."""
        if self.windows is not None:
            return ()
        k = self.auto_windows
        if k is None:
            return DEFAULT_AUTO_WINDOWS
        return (k,) if isinstance(k, int) else tuple(int(c) for c in k)


# --- reference -------------------------------------------------------------------------------
def load_path_file(path: str | Path, dt: float = BuildConfig.dt) -> TimedPath:
    """A reference path from YAML (a nav_msgs/Path as ``ros2 topic echo`` prints it) or CSV.

    CSV: columns ``t,x,z`` (or ``x,z`` without times), with or without a header row naming
    them (``t``/``time``, ``x``, ``z``; other columns ignored). YAML: ``poses`` with
    ``pose.position.{x,z}`` and ``header.stamp.{sec,nanosec}``; stamps are made relative to the
    first pose. Poses without times are taken as `dt` apart.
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
            times = dt * np.arange(len(pts))
        times = np.asarray(times, dtype=float)
        times = times - times[0] if times.size else times
        if times.size > 1 and not times[-1] > 0:
            raise ValueError("its stamps span no time")
        return TimedPath(times, np.asarray(pts, dtype=float).reshape(-1, 2))
    except (ValueError, KeyError, TypeError, IndexError, OSError, yaml.YAMLError) as exc:
        raise BuildError(f"cannot read reference path {path}: {one_line(exc)}") from None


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


# --- series -> windows -------------------------------------------------------------------------
def roles_needed(inputs, outputs) -> dict[str, list[str]]:
    """The recorded series (roles) the channels are read from, with the channel names of each."""
    need: dict[str, list[str]] = {}
    for kind, names in (("input", inputs), ("output", outputs)):
        for name in names:
            role, _ = channel_source(name, kind)
            need.setdefault(role, []).append(name)
    return need


def smooth_output_series(series_list, sources, need, cutoff_hz):
    """Copies of the recordings' series with their output channels smoothed (zero phase);
    `need` is `roles_needed(inputs, outputs)`. What ``smooth_outputs_hz`` builds from."""
    return [
        _smooth_outputs(series, source, need, cutoff_hz)
        for series, source in zip(series_list, sources, strict=True)
    ]


def _smooth_outputs(series, source, need, cutoff_hz):
    """A copy of one recording's series with its output channels smoothed (smooth_zero_phase)."""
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


def _align(series, source, bag, start, stop, cfg: BuildConfig, label) -> AlignedWindow:
    try:
        t, u, y = align_window(series, start, stop, cfg.dt, cfg.inputs, cfg.outputs)
    except ResampleError as exc:
        raise BuildError(f"{source}: window {label}: {exc}") from None
    xz = None
    if all(c in cfg.outputs for c in POINT_NAMES):
        xz = y[:, [list(cfg.outputs).index(c) for c in POINT_NAMES]]
    elif series.get(SHOVEL) is not None:
        try:
            xz = sample_channels(series, POINT_NAMES, "output", t, cfg.dt)
        except ResampleError:
            xz = None  # fitness without coverage/recognition; the Hankel data do not need it
    return AlignedWindow(source, bag, float(start), float(stop), t, u, y, xz)


def _span(series, source, roles):
    try:
        return data_span(series, roles)
    except ResampleError as exc:
        raise BuildError(f"{source}: {exc}") from None


def _explicit_windows(series_list, sources, cfg: BuildConfig, roles):
    aligned = []
    for w in cfg.windows:
        if w.bag is not None and w.bag >= len(series_list):
            raise BuildError(
                f"window {w.label()}: there is no bag {w.bag} (bags 0..{len(series_list) - 1})"
            )
        bags = range(len(series_list)) if w.bag is None else [w.bag]
        for b in bags:
            series, source = series_list[b], sources[b]
            lo, hi = _span(series, source, roles)
            start = w.start if w.start is not None else lo
            stop = w.stop if w.stop is not None else hi
            if stop <= start:
                raise BuildError(
                    f"{source}: window {w.label()} is beyond the data ({lo:.2f}-{hi:.2f} s)"
                )
            label = f"{start:g}:{stop:g}" if None in (w.start, w.stop) else w.label()
            aligned.append(_align(series, source, b, start, stop, cfg, label))
    return aligned


def _shovel_grid(series, lo, hi, dt):
    """The shovel points (x, z) of a recording on the grid from `lo` to `hi` (interpolated)."""
    s = series[SHOVEL]
    idx = [list(s.names).index(c) for c in POINT_NAMES]
    v = np.asarray(s.values, dtype=float)[:, idx]
    keep = np.all(np.isfinite(v), axis=1)
    grid = control_grid(lo, hi + 1e-9, dt)
    return interpolate(np.asarray(s.t, dtype=float)[keep], v[keep], grid)


def _recording_target(series_list, sources, cfg: BuildConfig, roles):
    """The recordings' own shovel path as a fitness target (points, snippets): what windows
    are scored against when no reference is given."""
    points, snippets = [], []
    per_bag = max(1, fit.MAX_SNIPPETS // len(series_list))
    for series, source in zip(series_list, sources, strict=True):
        lo, hi = _span(series, source, roles)
        p, s = fit.reference_samples(_shovel_grid(series, lo, hi, cfg.dt), cfg.dt, cfg.L, per_bag)
        points.append(p)
        snippets.append(s)
    return np.vstack(points), np.concatenate(snippets)


def _auto_windows(series_list, sources, k, cfg: BuildConfig, roles, target, progress):
    """The k non-overlapping candidate windows that maximise the fitness for `target`
    (reference points and snippets; fitness.select_windows).

    Candidates are windows of the length that gives hr_y with k windows, every second (or a
    quarter window, if shorter) through every recording; windows with a gap are not
    candidates. Returns (windows, number of candidates).
    """
    L, dt = cfg.L, cfg.dt
    columns = math.ceil(cfg.hr_y * len(cfg.outputs) * L)
    samples = math.ceil(columns / k) + L - 1
    length = samples * dt
    step = max(1, round(min(1.0, length / 4) / dt))  # candidate stride in samples
    ref_points, snippets = target
    cands = []
    for b, (series, source) in enumerate(zip(series_list, sources, strict=True)):
        lo, hi = _span(series, source, roles)
        n_start = int(math.floor((hi - lo - length) / dt + 1e-9)) + 1
        cands += [(b, lo, j) for j in range(0, max(n_start, 0), step)]
    errors: dict[int, np.ndarray] = {}
    feats = []
    for b, lo, j in _progress(cands, progress, "scoring candidate windows"):
        series = series_list[b]
        start = lo + j * dt
        try:
            w = _align(series, sources[b], b, start, start + length, cfg, "")
        except BuildError:
            continue  # a gap inside: not a candidate
        if w.xz is None:
            continue  # a gap in the shovel position only: no coverage to score
        if b not in errors:
            hi = data_span(series, roles)[1]
            xz = _shovel_grid(series, lo, hi, dt)
            # candidates start on this grid, so each one's errors are a slice of it
            errors[b] = fit.column_errors(snippets, xz, dtype=np.float32)
        e = errors[b][:, j : j + samples - L + 1]
        rec = e.min(axis=1) if e.shape[1] == samples - L + 1 else None
        feats.append(
            (w, fit.window_features(w.u, dt, w.xz, ref_points, snippets, cfg.cutoff_hz, rec))
        )
    if not feats:
        raise BuildError(
            f"no gap-free window of {length:g} s ({samples} samples, for hr_y = {cfg.hr_y:g} "
            f"in {k} windows) fits in the bags: ask for fewer --auto-windows or record longer"
        )
    spans = [(w.bag, w.start, w.stop) for w, _ in feats]
    chosen = fit.select_windows([f for _, f in feats], spans, k, cfg.coverage_radius)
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


def _joint_positions(series, w: AlignedWindow, dt: float) -> np.ndarray | None:
    """All four joint positions (T, 4) on a window's grid, or None if not all are recorded."""
    if series.get(JOINT_STATES) is None:
        return None
    try:
        return sample_channels(series, JOINT_NAMES, "output", w.t, dt)
    except ResampleError:
        return None


# --- held-out prediction -----------------------------------------------------------------------
def held_out_error(data: HankelData, series_list, sources) -> float:
    """Mean held-out N-step prediction error [output units] of `data` over the recordings.

    Every recording is put on the control grid whole; the artifact's own windows are
    excluded (fitness.prediction_error). nan if no recording can be gridded whole.
    """
    inputs, outputs = data.input_names, data.output_names
    errors = []
    for series, source in zip(series_list, sources, strict=True):
        try:
            lo, hi = data_span(series, list(roles_needed(inputs, outputs)))
            t, u, y = align_window(series, lo, hi, data.dt, inputs, outputs)
        except ResampleError:
            continue  # a gap: this recording cannot be scored as one piece
        spans = [(w["start"], w["stop"]) for w in data.meta.get("windows", [])
                 if w.get("bag") == source]  # fmt: skip
        e = fit.prediction_error(data, t, u, y, exclude=spans)
        if math.isfinite(e):
            errors.append(e)
    return float(np.mean(errors)) if errors else math.nan


# --- coverage verdict ------------------------------------------------------------------------
@dataclass(frozen=True)
class CoverageVerdict:
    """How much of a reference lies inside the data's coverage (see `coverage_of`).

    shovel: share of the reference points with a recorded shovel point within `radius`;
    joint: share whose joint-space posture has a recorded posture within `radius` in the
    joint-space distance of `coverage_of` (None without recorded joint positions); both: share
    covered in both spaces; ok: both >= threshold. uncovered: the longest run of consecutive
    reference points not covered in both, as its start [s from the reference's first point],
    duration [s] and end points (None when all is covered). unreachable: reference points the
    arm cannot reach with the frozen joints. recording: the same shares for the whole
    recording the artifact's windows were taken from (set by `build`), which tells a
    collection that misses the reference from a window choice that leaves it out.
    """

    shovel: float
    joint: float | None
    both: float
    threshold: float
    radius: float
    joints: tuple[str, ...]
    frozen: tuple[float, float]
    points: int
    unreachable: int
    uncovered: dict | None
    recording: dict | None = None

    @property
    def ok(self) -> bool:
        """Whether the covered share reaches the threshold."""
        return self.both >= self.threshold

    def shares(self) -> dict:
        """The three shares (what `recording` holds for the whole recording)."""
        return {"shovel": self.shovel, "joint": self.joint, "both": self.both}

    def as_dict(self) -> dict:
        """JSON-ready (artifact metadata)."""
        out = dataclasses.asdict(self)
        out["frozen"] = list(self.frozen)
        out["joints"] = list(self.joints)
        out["ok"] = self.ok
        return out

    def _shares(self) -> str:
        joint = "n/a (no joint positions)" if self.joint is None else f"{self.joint:.0%}"
        return f"shovel space {self.shovel:.0%} (rho {self.radius:g} m), joint space {joint}"

    def describe(self) -> str:
        """One line: the shares and the verdict."""
        verdict = "ok" if self.ok else "NOT covered"
        rec = ""
        if self.recording is not None and f"{self.recording['both']:.0%}" != f"{self.both:.0%}":
            rec = f"; the whole recording: {self.recording['both']:.0%}"
        return (
            f"reference coverage {self.both:.0%}: {self._shares()}{rec}; {verdict} "
            f"(threshold {self.threshold:.0%})"
        )

    def warning(self) -> str | None:
        """One line for users when the verdict is not ok (None when it is)."""
        if self.ok:
            return None
        text = (
            f"only {self.both:.0%} of the reference lies inside the data's coverage "
            f"({self._shares()}; threshold {self.threshold:.0%})"
        )
        if self.unreachable:
            text += f"; {self.unreachable} of {self.points} reference points are out of reach"
        u = self.uncovered
        if u is not None:
            (x0, z0), (x1, z1) = u["from"], u["to"]
            text += (
                f"; longest uncovered stretch {u['duration_s']:.1f} s of the reference, from "
                f"({x0:.2f}, {z0:.2f}) to ({x1:.2f}, {z1:.2f}) m"
            )
        rec = self.recording
        if rec is not None and rec["both"] >= min(self.threshold, self.both + 0.1):
            return text + (
                f"; the whole recording covers {rec['both']:.0%}: more windows "
                "(--auto-windows) or a larger --hr-y keep more of it"
            )
        return text + ": record data there or move the reference"


def _longest_run(mask: np.ndarray, closed: bool) -> tuple[int, int] | None:
    """(start, length) of the longest run of True in `mask` (wrapping around if `closed`)."""
    if not mask.any():
        return None
    if mask.all():
        return 0, int(mask.size)
    shift = int(np.argmin(mask)) if closed else 0  # start on a False: no run wraps then
    edges = np.diff(np.r_[0, np.roll(mask, -shift).astype(int), 0])
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    i = int(np.argmax(ends - starts))
    return (int(starts[i]) + shift) % mask.size, int(ends[i] - starts[i])


#: Joints the reference's posture follows from (2-DOF inverse kinematics); the others are
#: held at their frozen values.
IK_JOINTS = ("boom", "dipper")


def _near_postures(postures, q, joints, radius) -> np.ndarray:
    """For each reference posture (K, 4): is a recorded posture of `q` (M, 4) within `radius`?

    The distance is the shovel motion the joint difference would cause at the reference
    posture (its Jacobian J): |J_A dq_A| over boom and dipper together, plus |J_i| |dq_i| for
    every other moving joint i on its own (no cancellation: a posture that reaches the point
    by another telescope or shovel setting is another posture). Frozen joints do not count.
    """
    idx = joint_indices(joints)
    a = [j for j in idx if JOINT_NAMES[j] in IK_JOINTS]
    b = [j for j in idx if JOINT_NAMES[j] not in IK_JOINTS]
    out = np.zeros(len(postures), dtype=bool)
    if not len(q):
        return out
    for k, (p, jac) in enumerate(zip(postures, jacobian(postures), strict=True)):
        dq = q - p
        d2 = np.sum((dq[:, a] @ jac[:, a].T) ** 2, axis=1)
        for j in b:
            d2 += (dq[:, j] * np.linalg.norm(jac[:, j])) ** 2
        out[k] = d2.min() <= radius * radius
    return out


def coverage_of(
    reference,
    joint_positions=None,
    shovel_points=None,
    *,
    joints: Sequence[str] = ACTIVE_JOINTS[2],
    frozen: tuple[float, float] | None = None,
    dt: float = BuildConfig.dt,
    radius: float = fit.DEFAULT_COVERAGE_RADIUS,
    threshold: float = COVERAGE_THRESHOLD,
) -> CoverageVerdict:
    """How much of `reference` lies inside the coverage of recorded data.

    `reference`: a circle (one period), a timed path, or (K, 2) points in time order,
    sampled every `dt`. `joint_positions` (M, 4): the data's joint positions; `shovel_points`
    (M', 2): its shovel points (default: forward kinematics of the joint positions).

    Shovel space: a reference point is covered when a recorded shovel point lies within
    `radius` (rho of the fitness coverage). Joint space: each reference point becomes a
    posture by the 2-DOF inverse kinematics with telescope and shovel at `frozen` (default:
    the medians the data recorded -- their frozen values in 2-DOF; without joint positions
    the simulator's defaults); it is covered when a recorded posture is within `radius` in a
    joint-space distance measured in metres of shovel motion at the reference posture (see
    `_near_postures`; the same rho, so no second radius to choose), over the moving `joints`
    (the artifact's inputs). 2-DOF (boom, dipper): with data and tracking at the same frozen
    joints the two spaces agree to first order; with the shovel or telescope frozen
    elsewhere for tracking (pass `frozen`) the same points need other boom and dipper
    angles, which only joint space sees. 4-DOF: four joints for two coordinates, so the
    reference has no unique joint path; it is taken at the frozen (held) telescope and
    shovel -- the posture the controller's hold of those joints keeps -- and a point counts
    as covered only where the data visited that posture, not merely the point.
    """
    closed = isinstance(reference, CircleReference)
    if isinstance(reference, np.ndarray | list | tuple):
        ref = np.asarray(reference, dtype=float).reshape(-1, 2)
    else:
        ref = fit.reference_samples(reference, dt, 1)[0]
    q = None if joint_positions is None else np.asarray(joint_positions, dtype=float)
    if q is not None:
        q = q.reshape(-1, len(JOINT_NAMES))
    if shovel_points is None:
        if q is None:
            raise ValueError("coverage needs the data's shovel points or joint positions")
        shovel_points = forward_kinematics(q)
    in_shovel = fit.nearest_distances(ref, shovel_points) <= radius
    if frozen is None:
        frozen = (NOMINAL_TELESCOPE, NOMINAL_SHOVEL) if q is None else np.median(q[:, 2:], 0)
    frozen = (float(frozen[0]), float(frozen[1]))
    postures = np.full((ref.shape[0], 4), np.nan)
    for i, (x, z) in enumerate(ref):
        sol = inverse_kinematics_2dof(x, z, *frozen)
        if sol is not None:
            postures[i] = (sol[0], sol[1], *frozen)
    reachable = np.all(np.isfinite(postures), axis=1)
    in_joint = None
    covered = in_shovel & reachable
    if q is not None:
        in_joint = np.zeros(ref.shape[0], dtype=bool)
        in_joint[reachable] = _near_postures(postures[reachable], q, joints, radius)
        covered = in_shovel & in_joint
    run = _longest_run(~covered, closed)
    uncovered = None
    if run is not None:
        start, length = run
        uncovered = {
            "start_s": start * dt,
            "duration_s": length * dt,
            "from": ref[start].tolist(),
            "to": ref[(start + length - 1) % ref.shape[0]].tolist(),
        }
    return CoverageVerdict(
        shovel=float(np.mean(in_shovel)),
        joint=None if in_joint is None else float(np.mean(in_joint)),
        both=float(np.mean(covered)),
        threshold=float(threshold),
        radius=float(radius),
        joints=tuple(joints),
        frozen=frozen,
        points=int(ref.shape[0]),
        unreachable=int(np.sum(~reachable)),
        uncovered=uncovered,
    )


def coverage_for(data: HankelData, reference, **kwargs) -> CoverageVerdict | None:
    """`coverage_of` a reference by an artifact's recorded data (None if it recorded none:
    artifacts built before the recorded arrays existed). Keyword arguments as coverage_of;
    `joints` defaults to the artifact's inputs, `dt` to its period."""
    q = data.recorded.get("joint_positions")
    xz = data.recorded.get("shovel_xz")
    if q is None and xz is None:
        return None
    kwargs.setdefault("joints", tuple(n for n in data.input_names if n in JOINT_NAMES))
    kwargs.setdefault("dt", data.dt)
    return coverage_of(reference, q, xz, **kwargs)


def _recorded_points(series_list):
    """All recorded joint positions (M, 4) (None unless every recording has all four) and
    shovel points (M', 2) (None unless every recording has them) of whole recordings."""
    qs, xzs = [], []
    for series in series_list:
        for role, out, names in ((JOINT_STATES, qs, JOINT_NAMES), (SHOVEL, xzs, POINT_NAMES)):
            s = series.get(role)
            if s is not None and all(n in s.names for n in names):
                v = np.asarray(s.values, dtype=float)[:, [list(s.names).index(n) for n in names]]
                out.append(v[np.all(np.isfinite(v), axis=1)])
    n = len(series_list)
    return (np.vstack(qs) if len(qs) == n else None), (np.vstack(xzs) if len(xzs) == n else None)


# --- the build ---------------------------------------------------------------------------------
@dataclass
class BuildResult:
    """What a build produced: the artifact and what the report and the verdict need."""

    data: HankelData
    windows: list[AlignedWindow]
    scores: fit.FitnessScores
    reference_points: np.ndarray | None
    coverage: CoverageVerdict | None
    warnings: list[str]
    coverage_radius: float = fit.DEFAULT_COVERAGE_RADIUS

    def write(self, out: str | Path | None, report_dir: str | Path | None = None) -> None:
        """Save the artifact to `out` (None: don't) and, with `report_dir`, the report there."""
        if out is not None:
            try:
                self.data.save(out)
            except (OSError, ValueError) as exc:
                raise BuildError(f"cannot write the artifact {out}: {exc}") from None
        if report_dir is not None:
            from deepc_ros.core.report import write_report

            write_report(
                report_dir,
                self.data,
                self.windows,
                self.scores,
                self.reference_points,
                self.coverage_radius,
                out,
                coverage=self.coverage,
            )


def build(series_list, sources, cfg: BuildConfig, *, progress: bool = False) -> HankelData:
    """Hankel data from recorded series (one mapping role -> Series per recording, `sources`
    naming them) as `cfg` says; BuildError (one line) on unusable input."""
    return build_result(series_list, sources, cfg, progress=progress).data


def build_result(series_list, sources, cfg: BuildConfig, *, progress: bool = False):
    """`build`, returning the BuildResult (windows, scores, coverage verdict, warnings)."""
    sources = [str(s) for s in sources]
    if len(series_list) != len(sources) or not series_list:
        raise BuildError("give at least one bag (and one source name per bag)")
    need = roles_needed(cfg.inputs, cfg.outputs)
    for series, source in zip(series_list, sources, strict=True):
        _check_topics(series, source, need, cfg.topics)
    if cfg.smooth_outputs_hz is not None:
        series_list = smooth_output_series(series_list, sources, need, cfg.smooth_outputs_hz)
    roles = list(need)
    ref = None
    if cfg.reference is not None:
        ref = fit.reference_samples(cfg.reference, cfg.dt, cfg.L)
    if cfg.windows is not None:
        aligned = _explicit_windows(series_list, sources, cfg, roles)
        return _assemble(aligned, series_list, sources, cfg, need, ref, {"mode": "manual"})

    counts = cfg.window_counts()
    if ref is None and cfg.auto_windows is not None:
        raise BuildError(
            "--auto-windows needs a reference (--ref-center/--ref-radius or --ref-path); "
            "without one, leave out --window and --auto-windows to choose windows that cover "
            "the recording's own path"
        )
    for series, source in zip(series_list, sources, strict=True):
        if series.get(SHOVEL) is None:
            raise BuildError(
                f"{source}: choosing windows needs the shovel_position topic: give --window"
            )
    target = ref if ref is not None else _recording_target(series_list, sources, cfg, roles)
    results, errors, first_error = [], [], None
    for k in counts:
        try:
            aligned, n_candidates = _auto_windows(
                series_list, sources, k, cfg, roles, target, progress
            )
            selection = {
                "mode": "auto",
                "k": k,
                "hr_y_target": cfg.hr_y,
                "candidates": n_candidates,
                "target": "reference" if ref is not None else "recording",
            }
            res = _assemble(aligned, series_list, sources, cfg, need, ref, selection)
        except BuildError as exc:
            if len(counts) == 1:
                raise
            first_error = first_error or exc
            errors.append({"k": k, "error": str(exc)})
            continue
        e = held_out_error(res.data, series_list, sources) if len(counts) > 1 else math.nan
        errors.append({"k": k, "held_out_error": e if math.isfinite(e) else None})
        results.append((e, res))
    if not results:
        raise first_error
    best = min(results, key=lambda r: (not math.isfinite(r[0]), r[0]))[1]
    if len(counts) > 1:
        best.data.meta["window_selection"] = {
            **best.data.meta["window_selection"],
            "counts": errors,
        }
    return best


def _assemble(aligned, series_list, sources, cfg: BuildConfig, need, ref, selection):
    """PE check, fitness, coverage verdict and metadata of the chosen windows -> BuildResult."""
    L = cfg.L
    for w in aligned:
        if w.samples < L:
            raise BuildError(
                f"{w.source}: window {w.start:g}:{w.stop:g} s has {w.samples} samples at "
                f"dt = {cfg.dt:g} s, too few for T_ini + N = {L}: lengthen it or lower "
                "--t-ini/--n"
            )
    pe = persistency_of_excitation([w.u for w in aligned], L)
    if not pe.is_pe and not cfg.allow_not_pe:
        raise BuildError(f"{pe.describe()}; excite more or pass --allow-not-pe")
    ref_points, snippets = ref if ref is not None else (None, None)
    feats = [
        fit.window_features(w.u, cfg.dt, w.xz, ref_points, snippets, cutoff_hz=cfg.cutoff_hz)
        for w in aligned
    ]
    scores = fit.combine(feats, cfg.coverage_radius, cfg.inputs)
    recorded = {}
    q = [_joint_positions(series_list[w.bag], w, cfg.dt) for w in aligned]
    if all(v is not None for v in q):
        recorded["joint_positions"] = np.vstack(q)
    if all(w.xz is not None for w in aligned):
        recorded["shovel_xz"] = np.vstack([w.xz for w in aligned])
    meta = {
        "tool": "build_hankel",
        # row k pairs the measurement of tick k with the command answering it (control_loop)
        "pairing": "same",
        "sources": list(sources),
        "windows": [w.describe() for w in aligned],
        "window_selection": selection,
        "smooth_outputs_hz": None
        if cfg.smooth_outputs_hz is None
        else float(cfg.smooth_outputs_hz),
        "topics": {role: cfg.topics[role] for role in need},
        "pe": {
            "order": pe.order,
            "rank": pe.rank,
            "rows": pe.rows,
            "columns": pe.columns,
            "is_pe": pe.is_pe,
            "allowed_not_pe": bool(cfg.allow_not_pe and not pe.is_pe),
        },
        "recommended_columns": math.ceil(RECOMMENDED_HR_Y * len(cfg.outputs) * L),
        "fitness": scores.as_dict(),
        "fitness_parameters": {"coverage_radius": cfg.coverage_radius, "cutoff_hz": cfg.cutoff_hz},
        "reference": describe_reference(cfg.reference),
    }
    data = HankelData.from_trajectories(
        [w.u for w in aligned],
        [w.y for w in aligned],
        cfg.t_ini,
        cfg.n,
        dt=cfg.dt,
        input_names=cfg.inputs,
        output_names=cfg.outputs,
        meta=meta,
    )
    data.recorded = recorded
    warnings = []
    if data.hr_y > REALTIME_HR_Y:
        warnings.append(
            f"hr_y {data.hr_y:.1f} ({data.columns} columns) is above {REALTIME_HR_Y:g}: the "
            "controller's solves grow with the columns and are likely to miss its "
            f"{1 / cfg.dt:g} Hz period; leave out --window to choose windows for hr_y "
            f"{cfg.hr_y:g}, or shorten them"
        )
    coverage = None
    if cfg.reference is not None and recorded:
        coverage = coverage_for(data, cfg.reference, radius=cfg.coverage_radius)
        q_all, xz_all = _recorded_points(series_list)
        if q_all is not None or xz_all is not None:
            whole = coverage_of(
                cfg.reference,
                q_all,
                xz_all,
                joints=coverage.joints,
                frozen=coverage.frozen,
                dt=cfg.dt,
                radius=cfg.coverage_radius,
            )
            coverage = dataclasses.replace(coverage, recording=whole.shares())
        data.meta["coverage"] = coverage.as_dict()
        if not coverage.ok:
            warnings.append(coverage.warning())
    data.meta["warnings"] = warnings
    return BuildResult(data, aligned, scores, ref_points, coverage, warnings, cfg.coverage_radius)


def describe_selection(meta: Mapping) -> str:
    """What chose the artifact's windows and why, in one phrase (for the summary line)."""
    sel = meta.get("window_selection") or {}
    windows = meta.get("windows") or []
    if sel.get("mode") != "auto":
        return f"{len(windows)} as given (--window)"
    target = (
        "the reference"
        if sel.get("target") == "reference"
        else "the recording's own path (no reference: the windows that best cover and "
        "reproduce what the whole recording did)"
    )
    text = f"{sel['k']} chosen by fitness for {target}, sized for hr_y {sel['hr_y_target']:g}"
    counts = sel.get("counts")
    if counts:
        scored = ", ".join(
            f"{c['k']}: {c['held_out_error']:.3g}"
            if c.get("held_out_error") is not None
            else f"{c['k']}: {'failed' if 'error' in c else 'n/a'}"
            for c in counts
        )
        options = " or ".join(str(c["k"]) for c in counts)
        text += (
            f"; of {options} windows, {sel['k']} predicted the rest of the recording best "
            f"(held-out N-step error {scored})"
        )
    return text


def one_line(exc: BaseException) -> str:
    """An exception's message on one line (for CLIs)."""
    return " ".join(str(exc).split()) or type(exc).__name__


__all__ = [
    "COVERAGE_THRESHOLD",
    "DEFAULT_AUTO_WINDOWS",
    "REALTIME_HR_Y",
    "BuildConfig",
    "BuildError",
    "BuildResult",
    "CoverageVerdict",
    "build",
    "build_result",
    "coverage_for",
    "coverage_of",
    "describe_reference",
    "describe_selection",
    "held_out_error",
    "load_path_file",
    "roles_needed",
    "smooth_output_series",
]
