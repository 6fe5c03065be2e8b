"""Reference trajectories for the shovel contact point, and the DeePC reference horizon.

Every reference here is a function of time returning shovel points (x, z) in the cabin
frame: ``ref.points(times) -> (k, 2)``. Times are seconds on the controller's clock (ROS
time, sim time in simulation). Pure numpy, no ROS.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from deepc_ros.core.channels import POINT_NAMES


def smoothstep(s) -> np.ndarray:
    """Quintic 0->1 blend 6s^5 - 15s^4 + 10s^3 on s clipped to [0, 1].

    Zero first and second derivative at both ends, so a blend built with it starts and
    ends without a jump in velocity or acceleration (no excitation of the chassis).
    """
    s = np.clip(np.asarray(s, dtype=float), 0.0, 1.0)
    return s * s * s * (s * (6.0 * s - 15.0) + 10.0)


class CircleReference:
    """Circle of `radius` around `center` (x, z), one lap per `period` seconds.

    The reference starts at `t0` at `start` (the shovel's position then) and blends into
    the circle over `lead_in` seconds with a quintic smoothstep, reaching the circle point
    at angle `phase` (rad, 0 = +x of the centre, pi/2 = above it) at ``t0 + lead_in``.
    `direction` +1 runs counter-clockwise in the x-z plane (x forward, z up), -1 clockwise.
    """

    def __init__(
        self,
        center: Sequence[float],
        radius: float,
        period: float,
        *,
        phase: float = 0.0,
        direction: int = 1,
        lead_in: float = 0.0,
        start: Sequence[float] | None = None,
        t0: float = 0.0,
    ):
        self.center = np.asarray(center, dtype=float).reshape(-1)
        if self.center.shape != (2,) or not np.all(np.isfinite(self.center)):
            raise ValueError(f"circle center must be two finite numbers [x, z], got {center}")
        if not (math.isfinite(radius) and radius > 0.0):
            raise ValueError(f"circle radius must be > 0, got {radius}")
        if not (math.isfinite(period) and period > 0.0):
            raise ValueError(f"circle period must be > 0, got {period}")
        if direction not in (1, -1):
            raise ValueError(f"circle direction must be 1 (ccw) or -1 (cw), got {direction}")
        if not (math.isfinite(lead_in) and lead_in >= 0.0):
            raise ValueError(f"lead-in time must be >= 0, got {lead_in}")
        if not math.isfinite(phase):
            raise ValueError(f"circle phase must be finite, got {phase}")
        self.radius = float(radius)
        self.period = float(period)
        self.phase = float(phase)
        self.direction = int(direction)
        self.lead_in = float(lead_in)
        self.t0 = float(t0)
        if start is None:
            start = self.circle_points([self.t0 + self.lead_in])[0]
        self.start = np.asarray(start, dtype=float).reshape(2)
        if not np.all(np.isfinite(self.start)):
            raise ValueError(f"lead-in start point must be finite, got {start}")

    def circle_points(self, times) -> np.ndarray:
        """Points of the circle itself (no lead-in) at `times`, shape (k, 2)."""
        tau = np.asarray(times, dtype=float).reshape(-1) - (self.t0 + self.lead_in)
        angle = self.phase + self.direction * 2.0 * math.pi * tau / self.period
        return self.center + self.radius * np.column_stack((np.cos(angle), np.sin(angle)))

    def points(self, times) -> np.ndarray:
        """Reference points (k, 2) at `times`: lead-in blend, then the circle."""
        times = np.asarray(times, dtype=float).reshape(-1)
        circle = self.circle_points(times)
        if self.lead_in <= 0.0:
            return circle
        w = smoothstep((times - self.t0) / self.lead_in)[:, None]
        return self.start + w * (circle - self.start)


class TimedPath:
    """Piecewise-linear path through stamped points, sampled by time.

    Before the first stamp the first point holds; after the last stamp the last point
    holds (the machine stops at the end of a path instead of extrapolating).
    """

    def __init__(self, times, points):
        times = np.asarray(times, dtype=float).reshape(-1)
        points = np.asarray(points, dtype=float)
        if points.ndim != 2 or points.shape[0] != times.size or points.shape[1] != 2:
            raise ValueError(
                f"path needs k stamps and (k, 2) points, got {times.size} and {points.shape}"
            )
        if times.size == 0:
            raise ValueError("path has no poses")
        if not (np.all(np.isfinite(times)) and np.all(np.isfinite(points))):
            raise ValueError("path contains non-finite stamps or points")
        if np.any(np.diff(times) < 0.0):
            raise ValueError("path stamps must be non-decreasing")
        self.times = times
        self.pts = points

    def points(self, times) -> np.ndarray:
        """Interpolated points (k, 2) at `times`, ends held."""
        times = np.asarray(times, dtype=float).reshape(-1)
        if self.times.size == 1:
            return np.repeat(self.pts, times.size, axis=0)
        x = np.interp(times, self.times, self.pts[:, 0])
        z = np.interp(times, self.times, self.pts[:, 1])
        return np.column_stack((x, z))


def horizon_times(t: float, n: int, dt: float, offset: int = 1) -> np.ndarray:
    """The n instants ``t + (offset + k) dt`` the DeePC horizon rows k = 0..n-1 refer to."""
    return t + (offset + np.arange(n)) * dt


def output_horizon(
    reference, t: float, n: int, dt: float, output_names, hold=None, offset: int = 1
) -> np.ndarray:
    """Reference r (n, p) for the DeePC outputs `output_names` at time `t`.

    Rows are the reference at :func:`horizon_times`. Columns named ``x``/``z`` come from
    `reference` (anything with ``points(times) -> (k, 2)``); any other output (a joint
    angle) has no Cartesian reference and is held at its value in `hold` (a mapping or a
    length-p vector of the latest measurement) — weight such channels with Q = 0 to track
    the shovel point only, or Q > 0 to damp the joint motion.
    """
    names = list(output_names)
    points = reference.points(horizon_times(t, n, dt, offset))
    r = np.empty((n, len(names)))
    for j, name in enumerate(names):
        if name in POINT_NAMES:
            r[:, j] = points[:, POINT_NAMES.index(name)]
            continue
        if hold is None:
            raise ValueError(f"output '{name}' has no reference; pass its held value")
        value = hold[name] if isinstance(hold, dict) else np.asarray(hold, dtype=float)[j]
        r[:, j] = float(value)
    return r
