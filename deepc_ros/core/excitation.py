"""Smooth, persistently exciting joint velocity commands for data collection (no ROS).

Thesis section 5.2.1 ("input smoothness", Fig. 5.3): a data set whose inputs excite the system
by *varying frequency and magnitude* and by combining characteristic signals -- a slowly changing
offset, sines of varying frequency and marginal noise -- gives smooth DeePC behaviour, whereas
excitation by high-frequency noise is carried over into jerky control. Per active joint the
command (velocity, rad/s or m/s) is

    u(t) = ramp(t) * [ offset(t, q) + sum_k a_k(t) sin phi_k(t) + a_c sin phi_c(t) + n(t) ]

* offset: a slowly moving target position (random waypoints inside the box, cosine-blended
  over several seconds, independent per joint) followed by a gentle proportional pull plus the
  target's own velocity. It is the "slowly changing offset" and walks the arm over the whole
  box ("operational coverage").
* sines of varying frequency: each has a centre frequency in [f_min, f_max] that wanders
  slowly (frequency modulation) and a slowly varying amplitude.
* a chirp sweeping the whole band f_min -> f_max -> f_min.
* marginal noise: Gaussian, low-pass filtered, a few per cent of the amplitude.

The sum then passes the box guard (outward motion fades out in a margin band at the box
edges, judged on the position predicted over the hydraulic dead time, and a return velocity
pushes back), a critically damped second-order smoothing filter (bounded jerk) and the velocity
limit. Ramps in and out make the command start and end at zero; after `duration` it is zero.
Everything is deterministic in `seed` and `t`.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from deepc_ros.core.channels import ACTIVE_JOINTS, JOINT_LIMITS, JOINT_NAMES
from deepc_ros.core.reference import smoothstep as smootherstep

#: Default velocity amplitude of the excitation per joint (rad/s, m/s for the telescope).
DEFAULT_AMPLITUDE: dict[str, float] = {
    "boom": 0.08,
    "dipper": 0.12,
    "telescope": 0.12,
    "shovel": 0.2,
}
#: Default half width of the excitation box around its centre (rad, m for the telescope).
DEFAULT_HALF_WIDTH: dict[str, float] = {
    "boom": 0.25,
    "dipper": 0.35,
    "telescope": 0.4,
    "shovel": 0.5,
}
#: Default velocity limit of the excitation commands (never exceeded).
DEFAULT_VELOCITY_LIMIT: dict[str, float] = {
    "boom": 0.25,
    "dipper": 0.35,
    "telescope": 0.35,
    "shovel": 0.5,
}


def _per_joint(value, joints, name: str) -> np.ndarray:
    """A scalar or per-joint sequence as a finite float array of len(joints)."""
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        arr = np.full(len(joints), float(arr))
    if arr.shape != (len(joints),):
        raise ValueError(f"{name} needs 1 or {len(joints)} values, got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    return arr


def box_guard(q, u, lower, upper, margin, return_speed):
    """Velocity command `u` kept from driving positions `q` out of the box [lower, upper].

    Inside a band of width `margin` at each edge the outward part of u fades smoothly to
    zero at the edge, and a return velocity growing from 0 (inner side of the band) to
    `return_speed` (at and beyond the edge) pushes back. Continuous in q and u, so a smooth u
    stays smooth. All arguments broadcast per joint.
    """
    q = np.asarray(q, dtype=float)
    u = np.asarray(u, dtype=float)
    margin = np.maximum(np.asarray(margin, dtype=float), 1e-9)
    # Room left to each edge in units of the band: 1 at its inner side, 0 at the edge.
    room_up = (np.asarray(upper, dtype=float) - q) / margin
    room_dn = (q - np.asarray(lower, dtype=float)) / margin
    keep = np.where(u > 0.0, smootherstep(room_up), smootherstep(room_dn))
    push = np.asarray(return_speed, dtype=float) * (
        smootherstep(1.0 - room_dn) - smootherstep(1.0 - room_up)
    )
    return u * keep + push


@dataclass(frozen=True)
class ExcitationConfig:
    """Parameters of the excitation signal; per-joint values follow `joints`.

    The box is `box_lower`..`box_upper` (absolute joint positions) when both are given, else
    `box_center` +- `box_half_width` (defaults: the start pose and DEFAULT_HALF_WIDTH), clipped
    to JOINT_LIMITS.
    """

    joints: tuple[str, ...] = ACTIVE_JOINTS[2]
    amplitude: tuple[float, ...] | float | None = None  # velocity amplitude per joint
    f_min: float = 0.05  # Hz, lowest excitation frequency
    f_max: float = 0.5  # Hz, highest (the valves' bandwidth is about 0.5 Hz)
    n_sines: int = 2  # frequency-modulated sines per joint
    chirp_share: float = 0.35  # fraction of the amplitude in the band-wide chirp
    chirp_period: float = 24.0  # s for one sweep f_min -> f_max -> f_min
    noise: float = 0.05  # std of the marginal noise as a fraction of the amplitude
    noise_cutoff: float = 2.0  # Hz, low-pass of the marginal noise
    offset_gain: float = 0.3  # 1/s, pull of the slowly moving target position
    offset_segment: tuple[float, float] = (6.0, 14.0)  # s, duration range of one offset move
    coverage: float = 1.0  # waypoints fill this fraction of the inner box
    duration: float = 60.0  # s, total length including ramps and the final zero tail
    ramp: float = 3.0  # s, ramp in and ramp out
    tail: float = 1.0  # s of zero command at the end (the smoothing filter settles)
    dt: float = 0.05  # s, nominal command period
    box_center: tuple[float, ...] | None = None
    box_half_width: tuple[float, ...] | float | None = None
    box_lower: tuple[float, ...] | None = None
    box_upper: tuple[float, ...] | None = None
    margin: float = 0.2  # guard band as a fraction of the box width
    return_speed: float = 0.6  # return velocity at the box edge as a fraction of the amplitude
    lookahead: float = 0.8  # s of commands still in flight (valve dead time up to 0.7 s)
    velocity_limit: tuple[float, ...] | float | None = None
    smoothing_cutoff: float = 1.2  # Hz, second-order smoothing filter on the output
    seed: int = 0
    #: Optional joint-space waypoints (rows in `joints` order) the slowly moving target visits
    #: in turn, cyclically, instead of random ones: data along a planned path (e.g. the
    #: reference's inverse kinematics), the thesis's "trajectory recognition". Clipped into
    #: the inner box, so give a box that contains them.
    waypoints: tuple[tuple[float, ...], ...] | None = None
    #: Optional shovel-space region (x_min, x_max, z_min, z_max) in the cabin frame (m):
    #: outside it the offset target returns to the last pose seen inside.
    region: tuple[float, float, float, float] | None = None

    def __post_init__(self):
        """Validate everything a user can set, with messages naming the parameter."""
        if len(self.joints) == 0:
            raise ValueError("excitation needs at least one joint")
        for name in self.joints:
            if name not in JOINT_NAMES:
                raise ValueError(f"unknown joint '{name}' (known: {', '.join(JOINT_NAMES)})")
        if len(set(self.joints)) != len(self.joints):
            raise ValueError(f"joints listed twice: {list(self.joints)}")
        checks = {
            "dt": self.dt > 0,
            "f_min": 0 < self.f_min,
            "f_max": self.f_min < self.f_max < 0.5 / self.dt,
            "n_sines": self.n_sines >= 0,
            "chirp_share": 0 <= self.chirp_share <= 1,
            "chirp_period": self.chirp_period > 0,
            "noise": self.noise >= 0,
            "noise_cutoff": self.noise_cutoff > 0,
            "offset_gain": self.offset_gain >= 0,
            "offset_segment": 0 < self.offset_segment[0] <= self.offset_segment[1],
            "coverage": 0 <= self.coverage <= 1,
            "ramp": self.ramp >= 0,
            "tail": self.tail >= 0,
            "duration": self.duration > 2 * self.ramp + self.tail,
            "margin": 0 < self.margin < 0.5,
            "return_speed": self.return_speed >= 0,
            "lookahead": self.lookahead >= 0,
            "smoothing_cutoff": self.smoothing_cutoff > 0,
        }
        bad = [k for k, ok in checks.items() if not ok]
        if bad:
            raise ValueError(f"invalid excitation parameter {bad[0]}={getattr(self, bad[0])!r}")
        amp = self.amplitude_array
        if np.any(amp < 0):
            raise ValueError(f"amplitude must be >= 0, got {amp.tolist()}")
        if np.any(self.velocity_limit_array <= 0):
            raise ValueError("velocity_limit must be > 0")
        if self.waypoints is not None:
            wp = np.asarray(self.waypoints, dtype=float)
            if wp.ndim != 2 or wp.shape[1] != len(self.joints) or len(wp) == 0:
                raise ValueError(f"waypoints must be rows of {len(self.joints)} joint positions")
            if not np.all(np.isfinite(wp)):
                raise ValueError("waypoints must be finite")
        if self.region is not None:
            x0, x1, z0, z1 = (float(v) for v in self.region)
            if not (x0 < x1 and z0 < z1):
                raise ValueError(f"region must be (x_min, x_max, z_min, z_max), got {self.region}")

    @property
    def amplitude_array(self) -> np.ndarray:
        """Velocity amplitude per joint."""
        if self.amplitude is None:
            return np.array([DEFAULT_AMPLITUDE[j] for j in self.joints])
        return _per_joint(self.amplitude, self.joints, "amplitude")

    @property
    def velocity_limit_array(self) -> np.ndarray:
        """Velocity limit per joint."""
        if self.velocity_limit is None:
            return np.array([DEFAULT_VELOCITY_LIMIT[j] for j in self.joints])
        return _per_joint(self.velocity_limit, self.joints, "velocity_limit")

    def box(self, start=None) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) of the excitation box; `start` is the start pose (active joints)."""
        limits = np.array([JOINT_LIMITS[j] for j in self.joints])
        if self.box_lower is not None and self.box_upper is not None:
            lower = _per_joint(self.box_lower, self.joints, "box_lower")
            upper = _per_joint(self.box_upper, self.joints, "box_upper")
        else:
            if self.box_center is not None:
                center = _per_joint(self.box_center, self.joints, "box_center")
            elif start is not None:
                center = _per_joint(start, self.joints, "start pose")
            else:
                center = limits.mean(axis=1)
            if self.box_half_width is None:
                half = np.array([DEFAULT_HALF_WIDTH[j] for j in self.joints])
            else:
                half = _per_joint(self.box_half_width, self.joints, "box_half_width")
                if np.any(half <= 0):
                    raise ValueError(f"box_half_width must be > 0, got {half.tolist()}")
            lower = np.maximum(center - half, limits[:, 0])
            upper = np.minimum(center + half, limits[:, 1])
        if np.any(lower >= upper):
            raise ValueError(
                f"empty excitation box: lower {lower.tolist()} >= upper {upper.tolist()}"
            )
        return lower, upper


@dataclass
class _Sine:
    """One frequency- and amplitude-modulated sine (analytic phase, so any t works)."""

    f_c: float
    f_dev: float
    w_f: float
    ph_f: float
    a: float
    a_dev: float
    w_a: float
    ph_a: float
    ph0: float

    def __call__(self, t):
        phase = 2 * np.pi * self.f_c * t - 2 * np.pi * self.f_dev / self.w_f * (
            np.cos(self.w_f * t + self.ph_f) - math.cos(self.ph_f)
        )
        amp = self.a * (1.0 + self.a_dev * np.sin(self.w_a * t + self.ph_a))
        return amp * np.sin(phase + self.ph0)


@dataclass
class _Offset:
    """Cosine-blended random waypoints of one joint: target position and its velocity."""

    times: np.ndarray
    points: np.ndarray

    def __call__(self, t: float) -> tuple[float, float]:
        i = int(np.searchsorted(self.times, t, side="right")) - 1
        if i >= len(self.times) - 1:
            return float(self.points[-1]), 0.0
        i = max(i, 0)
        t0, t1 = self.times[i], self.times[i + 1]
        s = (t - t0) / (t1 - t0)
        d = self.points[i + 1] - self.points[i]
        pos = self.points[i] + d * 0.5 * (1.0 - math.cos(math.pi * s))
        vel = d * 0.5 * math.pi * math.sin(math.pi * s) / (t1 - t0)
        return float(pos), float(vel)


@dataclass
class Excitation:
    """Stateful excitation generator: call `start(q0)`, then `step(t, q)` every period.

    `t` is the time since the start (s, non-decreasing), `q` the measured positions of the
    active joints. The return value is the velocity command of the active joints.
    """

    config: ExcitationConfig
    lower: np.ndarray = field(init=False)
    upper: np.ndarray = field(init=False)

    def __post_init__(self):
        cfg = self.config
        self._m = len(cfg.joints)
        self._amp = cfg.amplitude_array
        self._vmax = self.config.velocity_limit_array
        rng = np.random.default_rng(cfg.seed)
        self._rng_offsets = np.random.default_rng(rng.integers(2**63))
        self._sines = [self._make_sines(rng, j) for j in range(self._m)]
        self._noise = self._make_noise(rng)
        self.lower, self.upper = cfg.box()
        self._offsets: list[_Offset] = []
        self._started = False

    # -- construction -----------------------------------------------------------------------

    def _make_sines(self, rng, j: int) -> list[_Sine]:
        """FM sines of joint j (log-spaced band slots, so the joints differ) and the chirp."""
        cfg = self.config
        amp = self._amp[j]
        lo, hi = math.log(cfg.f_min), math.log(cfg.f_max)
        out = []
        n = cfg.n_sines
        share = (1.0 - cfg.chirp_share) / max(n, 1)
        for k in range(n):
            # Centre frequency in the k-th log slot of the band, jittered per joint.
            f_c = math.exp(lo + (hi - lo) * (k + rng.uniform(0.15, 0.85)) / n)
            f_dev = 0.35 * min(f_c - cfg.f_min, cfg.f_max - f_c, f_c)
            out.append(
                _Sine(
                    f_c=f_c,
                    f_dev=max(f_dev, 0.0),
                    w_f=2 * np.pi / rng.uniform(15.0, 40.0),
                    ph_f=rng.uniform(0, 2 * np.pi),
                    a=amp * share,
                    a_dev=0.4,
                    w_a=2 * np.pi / rng.uniform(10.0, 30.0),
                    ph_a=rng.uniform(0, 2 * np.pi),
                    ph0=rng.uniform(0, 2 * np.pi),
                )
            )
        if cfg.chirp_share > 0:
            # Sinusoidal sweep f_min -> f_max -> f_min every chirp_period (each joint offset).
            f_mid, f_half = 0.5 * (cfg.f_min + cfg.f_max), 0.5 * (cfg.f_max - cfg.f_min)
            out.append(
                _Sine(
                    f_c=f_mid,
                    f_dev=f_half,
                    w_f=2 * np.pi / cfg.chirp_period,
                    ph_f=np.pi + 2 * np.pi * j / max(self._m, 1),
                    a=amp * cfg.chirp_share,
                    a_dev=0.0,
                    w_a=1.0,
                    ph_a=0.0,
                    ph0=rng.uniform(0, 2 * np.pi),
                )
            )
        return out

    def _make_noise(self, rng) -> np.ndarray:
        """Low-pass Gaussian noise on the dt grid, (samples, joints), std noise*amplitude."""
        cfg = self.config
        n = int(math.ceil(cfg.duration / cfg.dt)) + 400
        white = rng.standard_normal((n, self._m))
        alpha = 1.0 - math.exp(-2 * math.pi * cfg.noise_cutoff * cfg.dt)
        y1 = np.zeros(self._m)
        y2 = np.zeros(self._m)
        out = np.empty_like(white)
        for i in range(n):
            y1 += alpha * (white[i] - y1)
            y2 += alpha * (y1 - y2)
            out[i] = y2
        out = out[200:]  # drop the filter's start-up
        std = out.std(axis=0)
        std[std == 0] = 1.0
        return out / std * (cfg.noise * self._amp)

    def _make_offsets(self, q0: np.ndarray) -> list[_Offset]:
        cfg = self.config
        rng = self._rng_offsets
        width = self.upper - self.lower
        inner_lo = self.lower + cfg.margin * width
        inner_hi = self.upper - cfg.margin * width
        center = 0.5 * (inner_lo + inner_hi)
        half = 0.5 * (inner_hi - inner_lo) * cfg.coverage
        out = []
        if cfg.waypoints is not None:
            return self._waypoint_offsets(q0, inner_lo, inner_hi)
        for j in range(self._m):
            times = [0.0]
            points = [float(np.clip(q0[j], inner_lo[j], inner_hi[j]))]
            # Alternate sides of the box centre, so every joint sweeps the whole box.
            side = rng.choice((-1.0, 1.0))
            while times[-1] < cfg.duration:
                times.append(times[-1] + rng.uniform(*cfg.offset_segment))
                points.append(center[j] + side * half[j] * rng.uniform(0.4, 1.0))
                side = -side
            out.append(_Offset(np.array(times), np.array(points)))
        return out

    def _waypoint_offsets(self, q0, inner_lo, inner_hi) -> list[_Offset]:
        """Targets through the configured waypoints, starting at the one nearest to q0."""
        cfg = self.config
        wp = np.clip(np.asarray(cfg.waypoints, dtype=float), inner_lo, inner_hi)
        k = int(np.argmin(np.linalg.norm((wp - q0) / (inner_hi - inner_lo + 1e-9), axis=1)))
        times = [0.0]
        points = [np.clip(q0, inner_lo, inner_hi)]
        while times[-1] < cfg.duration:
            times.append(times[-1] + self._rng_offsets.uniform(*cfg.offset_segment))
            points.append(wp[k % len(wp)])
            k += 1
        t, pts = np.array(times), np.array(points)
        return [_Offset(t, pts[:, j]) for j in range(self._m)]

    # -- evaluation ---------------------------------------------------------------------

    @property
    def joints(self) -> tuple[str, ...]:
        """Active joints, the order of q and of the commands."""
        return self.config.joints

    def ramp(self, t):
        """Envelope: 0 -> 1 over `ramp` s, 1 -> 0 ending `tail` s before `duration`."""
        cfg = self.config
        t_end = cfg.duration - cfg.tail
        if cfg.ramp == 0:
            return np.where((np.asarray(t) >= 0) & (np.asarray(t) < t_end), 1.0, 0.0)
        t = np.asarray(t, dtype=float)
        return smootherstep(t / cfg.ramp) * smootherstep((t_end - t) / cfg.ramp)

    def oscillation(self, t) -> np.ndarray:
        """Sines, chirp and noise of every active joint at times t: shape (len(t), joints)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        out = np.zeros((t.size, self._m))
        for j, sines in enumerate(self._sines):
            for s in sines:
                out[:, j] += s(t)
        x = np.clip(t / self.config.dt, 0, len(self._noise) - 1)
        i0 = np.floor(x).astype(int)
        i1 = np.minimum(i0 + 1, len(self._noise) - 1)
        w = (x - i0)[:, None]
        return out + (1 - w) * self._noise[i0] + w * self._noise[i1]

    def start(self, q0, lower=None, upper=None) -> None:
        """Begin at pose q0 (active joints); the box is centred there unless configured."""
        q0 = _per_joint(q0, self.joints, "start pose")
        if lower is not None and upper is not None:
            self.lower = _per_joint(lower, self.joints, "box lower")
            self.upper = _per_joint(upper, self.joints, "box upper")
        else:
            self.lower, self.upper = self.config.box(start=q0)
        self._offsets = self._make_offsets(q0)
        self._f1 = np.zeros(self._m)
        self._f2 = np.zeros(self._m)
        self._t_last: float | None = None
        self._inflight: deque[tuple[float, np.ndarray]] = deque()
        self._last_inside = q0.copy()
        self._started = True

    def hold(self) -> None:
        """The machine got a zero command instead of `step`: restart the smoothing from zero."""
        if self._started:
            self._f1[:] = 0.0
            self._f2[:] = 0.0
            self._inflight.clear()

    def finished(self, t: float) -> bool:
        """True once the excitation is over (commands are zero from then on)."""
        return t >= self.config.duration

    def target(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Slowly moving target positions and their velocities at t."""
        pv = np.array([off(t) for off in self._offsets])
        return pv[:, 0], pv[:, 1]

    def step(self, t: float, q, shovel_xz=None) -> np.ndarray:
        """Velocity command of the active joints at time t for measured positions q."""
        if not self._started:
            raise RuntimeError("Excitation.step before start(q0)")
        cfg = self.config
        t = float(t)
        q = _per_joint(q, self.joints, "joint positions")
        dt = cfg.dt if self._t_last is None else min(max(t - self._t_last, 0.0), 4 * cfg.dt)
        self._t_last = t
        if self.finished(t):
            self._f1[:] = 0.0
            self._f2[:] = 0.0
            self._inflight.clear()
            return np.zeros(self._m)

        target, target_vel = self.target(t)
        if cfg.region is not None and shovel_xz is not None:
            x0, x1, z0, z1 = cfg.region
            x, z = float(shovel_xz[0]), float(shovel_xz[1])
            if x0 <= x <= x1 and z0 <= z <= z1:
                self._last_inside = q.copy()
            else:  # operational coverage: head back to where the shovel was inside
                target, target_vel = self._last_inside, np.zeros(self._m)
        offset = target_vel + cfg.offset_gain * (target - q)
        raw = float(self.ramp(t)) * (offset + self.oscillation(t)[0])

        # Guard on the position the joints reach once the commands in flight have acted.
        q_pred = q + sum((d * u for d, u in self._inflight), np.zeros(self._m))
        width = self.upper - self.lower
        guarded = box_guard(
            q_pred, raw, self.lower, self.upper, cfg.margin * width, cfg.return_speed * self._amp
        )
        alpha = 1.0 - math.exp(-2 * math.pi * cfg.smoothing_cutoff * dt)
        self._f1 += alpha * (guarded - self._f1)
        self._f2 += alpha * (self._f1 - self._f2)
        u = np.clip(self._f2, -self._vmax, self._vmax)
        # Last resort: never drive further out of the box than the joint already is.
        u = np.where((q > self.upper) & (u > 0) | (q < self.lower) & (u < 0), 0.0, u)

        self._inflight.append((dt, u.copy()))
        while sum(d for d, _ in self._inflight) > cfg.lookahead + 1e-9:
            self._inflight.popleft()
        return u
