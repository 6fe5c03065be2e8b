"""Data fitness: how well recorded windows suit DeePC tracking of a reference (thesis §5.2.1).

The thesis gives three qualitative guidelines for choosing data and leaves "a method that
objectively quantifies data fitness" as its first future-work item (§7). Here each guideline
is a score in [0, 1] (1 = best), computed from the data on the control grid:

**Operational coverage** (Fig. 5.2: data must describe the reference's operating area).
For the reference points r_i (one period of a circle, or the whole path, sampled every dt)
and the data's shovel points p_j (all windows)::

    d_i = min_j ||r_i - p_j||,      coverage = (1/K) sum_i exp(-d_i^2 / (2 rho^2))

rho is the coverage radius (default 0.2 m): a reference point with data within rho counts
at least 0.61, one 2 rho away 0.14, one 3 rho away 0.01. 0.2 m is small against the arm's
reach of 5-10 m (the joint angles, and with them the dynamics, change by a few hundredths of
a radian over it), and large enough that a minute of excitation through the area scores
0.6-0.8 on a 0.3-0.5 m circle inside it (the sample bags), where 0.1 m would demand data
lines every few centimetres.

**Input smoothness** (Fig. 5.3: jerky excitation is passed on to the closed loop). For each
input channel v of each window (mean removed, T samples, period dt), with f_c the cutoff
(default 1 Hz, the lower edge of the chassis's critical 1-2 Hz band; the valves pass only
about 0.5 Hz)::

    spectral = 1 - E(f > f_c) / E          (E: energy of the one-sided spectrum of v)
    f_jerk   = arcsin(min(1, sqrt(rms(D2 v) / rms(v)) / 2)) / (pi dt)
    jerk     = 1 / (1 + (f_jerk / f_c)^2)
    channel  = sqrt(spectral * jerk)

D2 v is the second difference (D2 v / dt^2 is the jerk of the joint, as v is a velocity);
f_jerk is the frequency of the sinusoid with the same jerk-to-amplitude ratio (exact for a
sinusoid). smoothness is the mean of the channel scores weighted by window length; a channel
that never moves is left out (persistency of excitation, not smoothness, rejects it).

**Trajectory recognition** (Fig. 5.4: a reference piece present as one data trajectory beats the
same points spread over several). Reference snippets s (L = T_ini + N consecutive points)
against every single Hankel column j of the data (its L shovel points), both with their own
mean removed (shape and speed, not position: position is coverage's job)::

    R2_s = 1 - min_j ||s~ - y~_j||^2 / ||s~||^2,      recognition = mean_s max(0, R2_s)

R2_s is the share of the snippet's motion that one recorded snippet reproduces; 0 means no
column does better than standing still. A linear combination of columns generically fits
any snippet once there are more columns than 2L, so only single columns are scored: the score is
high exactly when the reference need not be assembled from combinations. ||s~||^2 is floored
at L (1 mm)^2 so a stationary reference does not divide by zero.

**Overall fitness** is the mean of the available scores (coverage and recognition need a
reference and the shovel position). Pure numpy/scipy.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from deepc_ros.core.metrics import CRITICAL_BAND

#: Coverage radius rho (m): data within it describes the reference's operating point.
DEFAULT_COVERAGE_RADIUS = 0.2
#: Smoothness cutoff f_c (Hz): the lower edge of the chassis's critical band (thesis Fig. 6.2).
DEFAULT_CUTOFF_HZ = CRITICAL_BAND[0]
#: Floor of a snippet's spread (m) in the recognition score.
MIN_SPREAD = 1e-3
#: At most this many reference snippets are scored (evenly strided).
MAX_SNIPPETS = 400


# --- reference sampling ----------------------------------------------------------------------
def reference_samples(
    reference, dt: float, length: int, max_snippets: int = MAX_SNIPPETS
) -> tuple[np.ndarray, np.ndarray]:
    """Reference points (K, 2) and snippets (S, length, 2) on the grid dt.

    `reference` is a circle (``circle_points`` and ``period``: one period, snippets wrap
    around), a path (``times`` and ``points``: from its first to its last stamp, ends held),
    or an array (K, 2) of points already sampled every dt.
    """
    length = int(length)
    if length < 1:
        raise ValueError(f"snippet length must be >= 1, got {length}")
    if isinstance(reference, np.ndarray) or isinstance(reference, list | tuple):
        pts = np.asarray(reference, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] == 0:
            raise ValueError(f"reference points must be (K, 2), got shape {pts.shape}")
        count = max(1, pts.shape[0] - length + 1)
        starts = np.arange(count)[:: max(1, math.ceil(count / max_snippets))]
        take = np.clip(starts[:, None] + np.arange(length), 0, pts.shape[0] - 1)
        return pts, pts[take]
    if hasattr(reference, "circle_points") and hasattr(reference, "period"):
        fn = reference.circle_points
        t0 = float(getattr(reference, "t0", 0.0)) + float(getattr(reference, "lead_in", 0.0))
        ticks = t0 + dt * np.arange(max(1, int(round(reference.period / dt))))
        starts = ticks
    elif hasattr(reference, "times") and hasattr(reference, "points"):
        fn = reference.points
        t0, t1 = float(reference.times[0]), float(reference.times[-1])
        ticks = t0 + dt * np.arange(int(math.floor((t1 - t0) / dt + 1e-9)) + 1)
        starts = ticks[: max(1, ticks.size - length + 1)]
    else:
        raise TypeError("reference must be a circle, a timed path or a (K, 2) array of points")
    starts = starts[:: max(1, math.ceil(starts.size / max_snippets))]
    times = (starts[:, None] + dt * np.arange(length)).reshape(-1)
    return fn(ticks), fn(times).reshape(starts.size, length, 2)


# --- operational coverage --------------------------------------------------------------------
def nearest_distances(reference_points, data_points) -> np.ndarray:
    """Distance from every reference point to the nearest data point, (K,)."""
    ref = np.asarray(reference_points, dtype=float).reshape(-1, 2)
    data = np.asarray(data_points, dtype=float).reshape(-1, 2)
    if data.shape[0] == 0:
        return np.full(ref.shape[0], np.inf)
    return cKDTree(data).query(ref)[0]


def coverage_from_distances(d, radius: float = DEFAULT_COVERAGE_RADIUS) -> float:
    """mean_i exp(-d_i^2 / (2 rho^2)) (see the module docstring)."""
    d = np.asarray(d, dtype=float)
    if not radius > 0:
        raise ValueError(f"coverage radius must be > 0 m, got {radius}")
    return float(np.mean(np.exp(-0.5 * (d / radius) ** 2))) if d.size else 0.0


def coverage_score(reference_points, data_points, radius: float = DEFAULT_COVERAGE_RADIUS):
    """Operational coverage of the reference points by the data points, in [0, 1]."""
    return coverage_from_distances(nearest_distances(reference_points, data_points), radius)


# --- input smoothness ------------------------------------------------------------------------
def channel_smoothness(v, dt: float, cutoff_hz: float = DEFAULT_CUTOFF_HZ):
    """(spectral, jerk, rms jerk) of one input channel, or None if it does not move.

    rms jerk is rms(D2 v) / dt^2 in the channel's unit per s^2 (rad/s^3 for a joint velocity).
    """
    v = np.asarray(v, dtype=float).reshape(-1)
    if v.size < 3:
        return None
    v = v - v.mean()
    rms = math.sqrt(float(np.mean(v * v)))
    if rms <= 1e-12:
        return None
    spec = np.abs(np.fft.rfft(v)) ** 2
    spec[1:] *= 2.0  # one-sided: every bin but DC (and Nyquist, for even T) counts twice
    if v.size % 2 == 0:
        spec[-1] /= 2.0
    freqs = np.fft.rfftfreq(v.size, d=dt)
    total = float(spec.sum())
    spectral = 1.0 - float(spec[freqs > cutoff_hz].sum()) / total if total > 0 else 1.0
    d2 = np.diff(v, 2)
    ratio = math.sqrt(float(np.mean(d2 * d2))) / rms
    f_jerk = math.asin(min(1.0, math.sqrt(ratio) / 2.0)) / (math.pi * dt)
    jerk = 1.0 / (1.0 + (f_jerk / cutoff_hz) ** 2)
    rms_jerk = math.sqrt(float(np.mean(d2 * d2))) / dt**2
    return min(1.0, max(0.0, spectral)), jerk, rms_jerk


def smoothness_score(u_windows, dt: float, cutoff_hz: float = DEFAULT_CUTOFF_HZ) -> float:
    """Input smoothness of one (T, m) window or a list of them, in [0, 1]."""
    windows = [u_windows] if isinstance(u_windows, np.ndarray) else list(u_windows)
    feats = [window_features(u, dt, cutoff_hz=cutoff_hz) for u in windows]
    return combine(feats).smoothness


# --- trajectory recognition ------------------------------------------------------------------
def _centred(snips: np.ndarray) -> np.ndarray:
    """(S, L, 2) -> (S, 2L) with each snippet's mean point removed."""
    return (snips - snips.mean(axis=1, keepdims=True)).reshape(snips.shape[0], -1)


def column_errors(snippets, xz, chunk: int = 4096, dtype=np.float64) -> np.ndarray:
    """||s~ - y~_j||^2 / ||s~||^2 for every reference snippet s and data column j: (S, c).

    `snippets` (S, L, 2); `xz` (T, 2) shovel points of one window, c = T - L + 1 columns.
    """
    snippets = np.asarray(snippets, dtype=float)
    S, L = snippets.shape[:2]
    w = np.asarray(xz, dtype=float).reshape(-1, 2)
    if w.shape[0] < L:
        return np.empty((S, 0), dtype=dtype)
    A = _centred(snippets)
    a2 = np.maximum(np.einsum("ij,ij->i", A, A), L * MIN_SPREAD**2)
    cols = np.lib.stride_tricks.sliding_window_view(w, L, axis=0).transpose(0, 2, 1)
    out = np.empty((S, cols.shape[0]), dtype=dtype)
    for k in range(0, cols.shape[0], chunk):
        B = _centred(cols[k : k + chunk])
        d = a2[:, None] + np.einsum("ij,ij->i", B, B)[None, :] - 2.0 * (A @ B.T)
        out[:, k : k + chunk] = np.maximum(d, 0.0) / a2[:, None]
    return out


def recognition_errors(snippets, xz_windows) -> np.ndarray:
    """Per reference snippet, the best (smallest) column error over all data columns, (S,).

    `xz_windows` one (T, 2) array or a list (each window its own columns).
    """
    snippets = np.asarray(snippets, dtype=float)
    best = np.full(snippets.shape[0], np.inf)
    windows = [xz_windows] if isinstance(xz_windows, np.ndarray) else list(xz_windows)
    for w in windows:
        e = column_errors(snippets, w)
        if e.shape[1]:
            best = np.minimum(best, e.min(axis=1))
    return best


def recognition_from_errors(e) -> float:
    """mean_s max(0, 1 - e_s) (see the module docstring)."""
    e = np.asarray(e, dtype=float)
    return float(np.mean(np.clip(1.0 - e, 0.0, 1.0))) if e.size else 0.0


def recognition_score(snippets, xz_windows) -> float:
    """Trajectory recognition of the reference snippets by single data snippets, in [0, 1]."""
    return recognition_from_errors(recognition_errors(snippets, xz_windows))


# --- per-window features, combination, window selection --------------------------------------
@dataclass
class WindowFeatures:
    """What a window contributes to the fitness scores; several combine without recomputing.

    Coverage and recognition of a union of windows are element-wise minima of the distances
    and errors; smoothness is a length-weighted mean.
    """

    samples: int
    smooth: np.ndarray  # (m, 3) weighted sums of spectral, jerk, channel score
    smooth_weight: np.ndarray  # (m,) samples of moving channels
    rms_jerk_sq: np.ndarray  # (m,) weighted sum of rms jerk^2
    coverage_d: np.ndarray | None = None  # (K,) nearest distances of the reference points
    recognition_e: np.ndarray | None = None  # (S,) best relative errors of the snippets


def window_features(
    u,
    dt: float,
    xz=None,
    reference_points=None,
    snippets=None,
    cutoff_hz: float = DEFAULT_CUTOFF_HZ,
    recognition_e=None,
) -> WindowFeatures:
    """Features of one window: inputs u (T, m), shovel points xz (T, 2) when known.

    `recognition_e` (S,) replaces the recognition errors computed from `snippets` (callers
    scoring many overlapping windows take minima of one :func:`column_errors` matrix).
    """
    u = np.asarray(u, dtype=float)
    if u.ndim == 1:
        u = u[:, None]
    T, m = u.shape
    smooth, weight, jerk_sq = np.zeros((m, 3)), np.zeros(m), np.zeros(m)
    for i in range(m):
        r = channel_smoothness(u[:, i], dt, cutoff_hz)
        if r is None:
            continue
        spectral, jerk, rms_jerk = r
        smooth[i] = T * np.array([spectral, jerk, math.sqrt(spectral * jerk)])
        weight[i] = T
        jerk_sq[i] = T * rms_jerk**2
    feat = WindowFeatures(T, smooth, weight, jerk_sq)
    if xz is not None and reference_points is not None:
        feat.coverage_d = nearest_distances(reference_points, xz)
    if recognition_e is not None:
        feat.recognition_e = np.asarray(recognition_e, dtype=float)
    elif xz is not None and snippets is not None:
        feat.recognition_e = recognition_errors(snippets, np.asarray(xz, dtype=float))
    return feat


@dataclass(frozen=True)
class FitnessScores:
    """The three scores in [0, 1] (None: not computable without a reference), their mean."""

    coverage: float | None
    smoothness: float
    recognition: float | None
    overall: float
    details: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        """JSON-ready dict (artifact metadata, report)."""
        return {
            "coverage": self.coverage,
            "smoothness": self.smoothness,
            "recognition": self.recognition,
            "overall": self.overall,
            "details": self.details,
        }


def combine(
    features: Sequence[WindowFeatures],
    radius: float = DEFAULT_COVERAGE_RADIUS,
    input_names: Sequence[str] | None = None,
) -> FitnessScores:
    """Fitness scores of the union of windows."""
    if not features:
        raise ValueError("no windows to score")
    smooth = sum(f.smooth for f in features)
    weight = sum(f.smooth_weight for f in features)
    jerk_sq = sum(f.rms_jerk_sq for f in features)
    moving = weight > 0
    smoothness = float(smooth[moving, 2].sum() / weight[moving].sum()) if moving.any() else 1.0
    names = list(input_names) if input_names else [f"u{i}" for i in range(weight.size)]
    per_channel = {}
    for i, name in enumerate(names):
        if weight[i] > 0:
            per_channel[name] = {
                "spectral": float(smooth[i, 0] / weight[i]),
                "jerk": float(smooth[i, 1] / weight[i]),
                "score": float(smooth[i, 2] / weight[i]),
                "rms_jerk": math.sqrt(float(jerk_sq[i] / weight[i])),
            }
        else:
            per_channel[name] = None  # the channel never moves
    details: dict = {"smoothness": {"channels": per_channel}}
    coverage = recognition = None
    if all(f.coverage_d is not None for f in features):
        d = np.min(np.stack([f.coverage_d for f in features]), axis=0)
        coverage = coverage_from_distances(d, radius)
        details["coverage"] = {
            "radius": radius,
            "fraction_within_radius": float(np.mean(d <= radius)),
            "mean_distance": float(np.mean(d)),
            "max_distance": float(np.max(d)),
        }
    if all(f.recognition_e is not None for f in features):
        e = np.min(np.stack([f.recognition_e for f in features]), axis=0)
        recognition = recognition_from_errors(e)
        r2 = np.clip(1.0 - e, 0.0, 1.0)
        details["recognition"] = {
            "snippets": int(e.size),
            "median_r2": float(np.median(r2)),
            "min_r2": float(np.min(r2)),
        }
    scores = [s for s in (coverage, smoothness, recognition) if s is not None]
    return FitnessScores(coverage, smoothness, recognition, float(np.mean(scores)), details)


def select_windows(
    features: Sequence[WindowFeatures],
    spans: Sequence[tuple[int, float, float]],
    k: int,
    radius: float = DEFAULT_COVERAGE_RADIUS,
) -> list[int]:
    """Indices of up to k non-overlapping candidate windows that maximise the overall fitness.

    Greedy: each step adds the candidate whose union with the chosen ones scores highest, so a
    second window is picked for what it adds (coverage elsewhere, other snippets), not for
    repeating the first. `spans` are (bag index, start, stop) of the candidates. Returned in
    (bag, start) order.
    """
    if k < 1:
        raise ValueError(f"the number of windows must be >= 1, got {k}")
    if len(features) != len(spans):
        raise ValueError(f"{len(features)} candidate features but {len(spans)} spans")

    def overlaps(a, b):
        return a[0] == b[0] and a[1] < b[2] and b[1] < a[2]

    chosen: list[int] = []
    for _ in range(k):
        best, best_score = None, -math.inf
        for i in range(len(features)):
            if i in chosen or any(overlaps(spans[i], spans[j]) for j in chosen):
                continue
            score = combine([features[j] for j in chosen] + [features[i]], radius).overall
            if score > best_score + 1e-12:
                best, best_score = i, score
        if best is None:
            break
        chosen.append(best)
    return sorted(chosen, key=lambda i: (spans[i][0], spans[i][1]))


# --- validation ---------------------------------------------------------------------------------
#: Ridge of the held-out predictor, relative to the mean diagonal of A A'.
PREDICTION_RIDGE = 1e-6


def prediction_error(data, t, u, y, exclude=(), stride: int = 5) -> float:
    """Held-out N-step prediction error of a Hankel artifact: mean ||y_pred - y|| per step.

    For every trajectory of length T_ini + N in (t, u, y) (the whole recording on the control
    grid, every `stride` samples) that does not overlap the `exclude` time spans (the
    artifact's windows), g is the ridge least-norm solution of [Up; Yp; Uf] g = [u_ini;
    y_ini; u_f] and the prediction is Yf g — the behaviour DeePC relies on, tested on data
    it was not built from. Windows that score well by fitness can still predict badly (they
    cover the circle but not the motions needed to track it); this is the check that
    catches it. nan when no held-out trajectory remains.
    """
    t_ini, n = int(data.t_ini), int(data.n)
    L = t_ini + n
    A = np.vstack([data.Up, data.Yp, data.Uf])
    AAt = A @ A.T
    ridge = PREDICTION_RIDGE * float(np.trace(AAt)) / max(AAt.shape[0], 1)
    M = data.Yf @ A.T @ np.linalg.inv(AAt + ridge * np.eye(AAt.shape[0]))
    t, u, y = (np.asarray(a, dtype=float) for a in (t, u, y))
    starts = []
    for s in range(0, len(t) - L + 1, max(1, int(stride))):
        t0, t1 = t[s], t[s + L - 1]
        if not any(t0 <= b and t1 >= a for a, b in exclude):
            starts.append(s)
    if not starts:
        return math.nan
    idx = np.asarray(starts)[:, None] + np.arange(L)[None, :]
    U, Y = u[idx], y[idx]  # (K, L, m), (K, L, p)
    B = np.concatenate(
        [U[:, :t_ini].reshape(len(starts), -1), Y[:, :t_ini].reshape(len(starts), -1),
         U[:, t_ini:].reshape(len(starts), -1)], axis=1,
    )  # fmt: skip
    pred = (B @ M.T).reshape(len(starts), n, -1)
    return float(np.linalg.norm(pred - Y[:, t_ini:], axis=2).mean())
