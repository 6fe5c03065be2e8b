"""Recorded series on the control grid: time windows, zero-order hold, interpolation, gap checks.

DeePC's data are samples on the controller's grid (one row per period dt). Recordings are not:
messages arrive with jitter, at other rates, and sometimes not at all. This module puts a
recording on the grid the way the controller would have seen it:

- commands (inputs) are held (zero-order hold: the valves see the latest command until the
  next) and the hold is read at the middle of each period, so u_k is the command in effect for
  most of [t_k, t_k + dt): the one sent in answer to measurement k, the causal pairing DeePC
  uses online (it measures y_k, then sends u_k), even when the recorder stamps that command a
  few ms after t_k (real time) or exactly at t_k (simulated time);
- measurements (outputs) are linearly interpolated at the ticks;
- a gap longer than one period inside a window is an error that names its time, because
  neither hold nor interpolation can invent the missing motion. A single lost message (two
  consecutive samples 2 dt apart) is bridged; two or more lost in a row are a gap: the test is
  an interval longer than ``max_gap`` (default 2.5 dt, i.e. half a period of jitter tolerance).
  A window may also start or end at most one period beyond the first or last sample.

A series is anything with ``t`` (k,) seconds, ``names`` (tuple) and ``values`` (k, len(names)),
such as `Series`, what ``deepc_ros.bagio.read.read_series`` returns per role; ROS-free code
(a simulated collection, a test) builds the same without a bag. Pure numpy.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np

from deepc_ros.core.channels import JOINT_NAMES, POINT_NAMES

#: Series role (bag topic) each kind of channel comes from.
COMMANDS, JOINT_STATES, SHOVEL = "commands", "joint_states", "shovel_position"
#: Roles recorded beside them (chassis IMU, the controller's reference in use).
IMU, REFERENCE_POINT = "imu", "reference_point"
#: Default topic of each role (docs/design.md, the ROS interface).
DEFAULT_TOPICS: dict[str, str] = {
    JOINT_STATES: "joint_states",
    SHOVEL: "shovel_position",
    COMMANDS: "joint_velocity_commands",
    IMU: "imu",
    REFERENCE_POINT: "reference_point",
}
#: A gap is an interval between consecutive samples longer than this many periods: one lost
#: message (2 periods) is bridged, two lost in a row (3 periods) are not; 0.5 for jitter.
GAP_PERIODS = 2.5


class ResampleError(ValueError):
    """Recorded data that cannot be put on the control grid (missing, gap, out of range)."""


@dataclass(frozen=True)
class Series:
    """One role (topic) of one or more recordings as arrays.

    t (k,) seconds on the common axis (for bags: receive time, 0 = start of the first bag);
    values (k, len(names)); bag_index (k,) which of `bags` each row came from; bag_start
    (len(bags),) where each bag starts on the t axis. A ROS-free recording is one bag named
    by `bags` (default one unnamed bag starting at 0); `topic` defaults to the role's
    DEFAULT_TOPICS name.
    """

    role: str
    names: tuple[str, ...]
    t: np.ndarray
    values: np.ndarray
    topic: str = ""
    msgtype: str = ""
    bags: tuple[str, ...] = ("",)
    bag_index: np.ndarray | None = None
    bag_start: np.ndarray | None = None

    def __post_init__(self):
        t = np.asarray(self.t, dtype=float).reshape(-1)
        values = np.asarray(self.values, dtype=float).reshape(t.size, len(self.names))
        set_ = object.__setattr__
        set_(self, "names", tuple(self.names))
        set_(self, "t", t)
        set_(self, "values", values)
        set_(self, "topic", self.topic or DEFAULT_TOPICS.get(self.role, self.role))
        set_(self, "bags", tuple(self.bags))
        if self.bag_index is None:
            set_(self, "bag_index", np.zeros(t.size, dtype=int))
        if self.bag_start is None:
            set_(self, "bag_start", np.zeros(len(self.bags)))

    @property
    def bag(self) -> str:
        """The source bag when the series comes from one bag (ValueError otherwise)."""
        if len(self.bags) != 1:
            raise ValueError(f"series spans {len(self.bags)} bags; use bags and bag_index")
        return self.bags[0]

    def column(self, name: str) -> np.ndarray:
        """Values of one channel."""
        if name not in self.names:
            raise KeyError(f"{self.role} has no channel '{name}' (has {', '.join(self.names)})")
        return self.values[:, self.names.index(name)]

    def window(self, start: float, stop: float, bag: int = 0) -> Series:
        """Rows with start <= t - bag_start[bag] < stop from bag number `bag` of `bags`."""
        rel = self.t - self.bag_start[bag]
        keep = (self.bag_index == bag) & (rel >= start) & (rel < stop)
        return replace(
            self, t=self.t[keep], values=self.values[keep], bag_index=self.bag_index[keep]
        )

    def __len__(self) -> int:
        return int(self.t.size)


@dataclass(frozen=True)
class Window:
    """A time window [start, stop) in seconds from the bag start; `bag` None: every bag.

    ``start``/``stop`` None mean the beginning/end of the data.
    """

    start: float | None = None
    stop: float | None = None
    bag: int | None = None

    def __post_init__(self):
        for name in ("start", "stop"):
            v = getattr(self, name)
            if v is not None and not math.isfinite(v):
                raise ValueError(f"window {name} must be finite, got {v}")
        if self.start is not None and self.start < 0:
            raise ValueError(f"window start must be >= 0 s, got {self.start}")
        if self.start is not None and self.stop is not None and self.stop <= self.start:
            raise ValueError(f"window {self.label()} ends before it starts")
        if self.bag is not None and self.bag < 0:
            raise ValueError(f"window bag index must be >= 0, got {self.bag}")

    def label(self) -> str:
        """The window as written on the command line, e.g. ``1@10:30``."""

        def fmt(v):
            return "" if v is None else f"{v:g}"

        prefix = "" if self.bag is None else f"{self.bag}@"
        return f"{prefix}{fmt(self.start)}:{fmt(self.stop)}"


_WINDOW_RE = re.compile(r"^\s*(?:(\d+)\s*@)?\s*([^:@]*?)\s*:\s*([^:@]*?)\s*$")


def parse_window(text: str) -> Window:
    """Parse ``START:STOP``, ``START:``, ``:STOP`` or ``K@START:STOP`` (bag index K, from 0)."""
    m = _WINDOW_RE.match(text)
    if not m:
        raise ValueError(f"window '{text}' is not START:STOP or K@START:STOP (seconds)")
    bag, a, b = m.groups()
    try:
        start = float(a) if a else None
        stop = float(b) if b else None
    except ValueError:
        raise ValueError(f"window '{text}': START and STOP must be numbers of seconds") from None
    return Window(start, stop, int(bag) if bag is not None else None)


def control_grid(start: float, stop: float, dt: float) -> np.ndarray:
    """Ticks ``start + k dt`` inside [start, stop): floor((stop - start)/dt) of them."""
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"control period dt must be > 0 s, got {dt}")
    count = int(math.floor((stop - start) / dt + 1e-9))
    return start + dt * np.arange(max(count, 0))


def _sorted(t, values):
    t = np.asarray(t, dtype=float).reshape(-1)
    values = np.asarray(values, dtype=float)
    if values.ndim == 1:
        values = values[:, None]
    if values.shape[0] != t.size:
        raise ResampleError(f"{t.size} stamps but {values.shape[0]} samples")
    if t.size > 1 and np.any(np.diff(t) < 0):
        order = np.argsort(t, kind="stable")
        t, values = t[order], values[order]
    return t, values


def check_span(t, grid: np.ndarray, dt: float, what: str, max_gap: float | None = None):
    """Raise ResampleError unless samples at `t` cover every tick of `grid` without a gap.

    The window may start up to one period before the first sample and end up to one period
    after the last one (a recording starts and stops with a phase offset to the grid).
    """
    t = np.asarray(t, dtype=float).reshape(-1)
    max_gap = GAP_PERIODS * dt if max_gap is None else float(max_gap)
    if grid.size == 0:
        return
    lo, hi = float(grid[0]), float(grid[-1])
    if t.size == 0:
        raise ResampleError(f"{what} has no data in this bag")
    if t[0] - lo > dt + 1e-9:
        raise ResampleError(
            f"starts at {lo:.2f} s, before the data: {what} begins at {t[0]:.2f} s"
        )
    if hi - t[-1] > dt + 1e-9:
        raise ResampleError(
            f"beyond the data: it runs to {hi + dt:.2f} s but {what} ends at {t[-1]:.2f} s"
        )
    # Intervals between consecutive samples that overlap [lo, hi].
    d = np.diff(t)
    overlap = (t[1:] > lo) & (t[:-1] < hi)
    bad = np.flatnonzero(overlap & (d > max_gap))
    if bad.size:
        i = bad[0]
        raise ResampleError(
            f"{what} has a gap of {d[i]:.2f} s at t = {t[i]:.2f} s inside the window "
            f"(more than one control period of {dt:g} s without data; choose a window "
            "around it)"
        )


def hold(t, values, grid) -> np.ndarray:
    """Zero-order hold: at each tick the latest sample at or before it (the first before that)."""
    t, values = _sorted(t, values)
    idx = np.searchsorted(t, np.asarray(grid, dtype=float) + 1e-9, side="right") - 1
    return values[np.clip(idx, 0, t.size - 1)]


def interpolate(t, values, grid) -> np.ndarray:
    """Linear interpolation of every column at the ticks (ends held)."""
    t, values = _sorted(t, values)
    grid = np.asarray(grid, dtype=float)
    return np.column_stack([np.interp(grid, t, values[:, j]) for j in range(values.shape[1])])


def channel_source(name: str, kind: str) -> tuple[str, str]:
    """(series role, method) of an input or output channel; ValueError for unknown names.

    Inputs are joint velocity commands (held). Outputs are the shovel point ``x``/``z``
    or joint angles (interpolated).
    """
    if kind == "input":
        if name in JOINT_NAMES:
            return COMMANDS, "hold"
        raise ValueError(f"unknown input '{name}' (inputs are joints: {', '.join(JOINT_NAMES)})")
    if name in POINT_NAMES:
        return SHOVEL, "interpolate"
    if name in JOINT_NAMES:
        return JOINT_STATES, "interpolate"
    known = ", ".join(POINT_NAMES + JOINT_NAMES)
    raise ValueError(f"unknown output '{name}' (known: {known})")


def data_span(series: Mapping[str, object], roles: Sequence[str]) -> tuple[float, float]:
    """Time range [first, last] in which every series of `roles` has samples."""
    lo, hi = -math.inf, math.inf
    for role in roles:
        s = _require(series, role, role)
        t = np.asarray(s.t, dtype=float)
        if t.size == 0:
            raise ResampleError(f"topic for {role} has no messages")
        lo, hi = max(lo, float(t.min())), min(hi, float(t.max()))
    if not hi > lo:
        raise ResampleError(f"the topics {', '.join(roles)} do not overlap in time")
    return lo, hi


def _require(series: Mapping[str, object], role: str, channel: str):
    s = series.get(role)
    if s is None:
        raise ResampleError(
            f"missing topic: the bag has no {role} messages (needed for {channel})"
        )
    return s


def sample_channels(
    series: Mapping[str, object],
    names: Sequence[str],
    kind: str,
    grid: np.ndarray,
    dt: float,
    max_gap: float | None = None,
) -> np.ndarray:
    """Channels `names` (inputs or outputs, see :func:`channel_source`) at the ticks: (T, len)."""
    cols = []
    for name in names:
        role, method = channel_source(name, kind)
        s = _require(series, role, f"{kind} '{name}'")
        if name not in s.names:
            raise ResampleError(f"{role} has no channel '{name}' (it has {', '.join(s.names)})")
        t = np.asarray(s.t, dtype=float)
        v = np.asarray(s.values, dtype=float)[:, list(s.names).index(name)]
        keep = np.isfinite(v)  # a message that lacks this joint is a missing sample
        check_span(t[keep], grid, dt, f"{getattr(s, 'topic', role)} ({name})", max_gap)
        if method == "hold":
            cols.append(hold(t[keep], v[keep], grid + 0.5 * dt)[:, 0])
        else:
            cols.append(interpolate(t[keep], v[keep], grid)[:, 0])
    return np.column_stack(cols) if cols else np.empty((grid.size, 0))


def align_window(
    series: Mapping[str, object],
    start: float,
    stop: float,
    dt: float,
    inputs: Sequence[str],
    outputs: Sequence[str],
    max_gap: float | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Grid (T,), inputs u (T, m) and outputs y (T, p) of the window [start, stop)."""
    grid = control_grid(start, stop, dt)
    if grid.size == 0:
        raise ResampleError(f"window {start:g}:{stop:g} s is shorter than one period {dt:g} s")
    u = sample_channels(series, inputs, "input", grid, dt, max_gap)
    y = sample_channels(series, outputs, "output", grid, dt, max_gap)
    return grid, u, y


@dataclass
class AlignedWindow:
    """One recorded window on the control grid, with where it came from."""

    source: str  # bag path as given
    bag: int  # index of the bag in the list
    start: float
    stop: float
    t: np.ndarray  # (T,) ticks, seconds from the bag start
    u: np.ndarray  # (T, m) inputs
    y: np.ndarray  # (T, p) outputs
    xz: np.ndarray | None = None  # (T, 2) shovel point, when recorded

    @property
    def samples(self) -> int:
        """Number of ticks T."""
        return int(self.t.size)

    def describe(self) -> dict:
        """JSON-ready summary (artifact metadata)."""
        return {
            "bag": self.source,
            "start": float(self.start),
            "stop": float(self.stop),
            "samples": self.samples,
        }


def smooth_zero_phase(t, values, cutoff_hz: float, order: int = 2) -> np.ndarray:
    """Zero-phase Butterworth low-pass (forward-backward) of samples `values` (k, c) at `t`.

    Denoises recorded outputs before they enter a Hankel matrix without shifting them in time
    against the inputs (a causal filter would). Each gap-free run of samples (steps at most
    three times the median step) is filtered on its own, padded by mirroring its samples (not
    by point reflection, which would carry the noise of the end sample into the first
    seconds); within about 2 / cutoff_hz seconds of a run's ends the result is less exact.
    Runs too short for the padding are kept as they are. Raises ResampleError when the
    cutoff is not below the Nyquist frequency of the sampling.
    """
    from scipy.signal import butter, filtfilt

    if not (math.isfinite(cutoff_hz) and cutoff_hz > 0):
        raise ResampleError(f"smoothing cutoff must be > 0 Hz, got {cutoff_hz}")
    t = np.asarray(t, dtype=float)
    v = np.asarray(values, dtype=float)
    out = v.copy()
    if t.size < 2:
        return out
    steps = np.diff(t)
    step = float(np.median(steps))
    wn = 2.0 * cutoff_hz * step  # of the Nyquist frequency
    if not wn < 1.0:
        raise ResampleError(
            f"smoothing cutoff {cutoff_hz:g} Hz is not below the Nyquist frequency "
            f"{0.5 / step:g} Hz of the recording"
        )
    b, a = butter(order, wn)
    pad = 3 * max(len(a), len(b))
    cuts = np.flatnonzero(steps > 3.0 * step) + 1
    for lo, hi in zip(np.r_[0, cuts], np.r_[cuts, t.size], strict=True):
        if hi - lo > pad:
            out[lo:hi] = filtfilt(b, a, v[lo:hi], axis=0, padtype="even")
    return out
