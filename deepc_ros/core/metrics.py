"""Performance metrics of a closed-loop run (thesis §5.2, eqs. 5.2-5.4, and §6.1).

c_obj, c_prec and t_solve_avg are the thesis's metrics; e_max is the largest tracking error
it reports for the machine (§6.2); t_solve_p99 shows the tail against the 50 ms budget; the
1-2 Hz band energy of the chassis acceleration measures the oscillation that λ_u and λ_a
are meant to suppress (Fig. 6.2). Pure numpy.
"""

from __future__ import annotations

import numpy as np

#: Frequency band (Hz) in which the walking legs make the chassis oscillate (thesis Fig. 6.2).
CRITICAL_BAND = (1.0, 2.0)


def _errors(y, r) -> np.ndarray:
    """Euclidean distance per step between rows of y and r (both (k, 2) or (k, p))."""
    y = np.atleast_2d(np.asarray(y, dtype=float))
    r = np.atleast_2d(np.asarray(r, dtype=float))
    if y.shape != r.shape:
        raise ValueError(f"positions {y.shape} and references {r.shape} differ in shape")
    return np.linalg.norm(y - r, axis=1)


def c_obj(costs) -> float:
    """Objective value (5.2): the sum of the optimal DeePC costs over all steps."""
    return float(np.sum(np.asarray(costs, dtype=float)))


def c_prec(y, r) -> float:
    """Precision value (5.3): mean distance between shovel point and reference, in m."""
    e = _errors(y, r)
    return float(np.mean(e)) if e.size else float("nan")


def e_max(y, r) -> float:
    """Largest distance between shovel point and reference over the run, in m."""
    e = _errors(y, r)
    return float(np.max(e)) if e.size else float("nan")


def t_solve_avg(solve_times) -> float:
    """Average solve time per step (5.4), in s."""
    t = np.asarray(solve_times, dtype=float)
    return float(np.mean(t)) if t.size else float("nan")


def t_solve_p99(solve_times) -> float:
    """99th percentile of the solve time per step, in s."""
    t = np.asarray(solve_times, dtype=float)
    return float(np.percentile(t, 99)) if t.size else float("nan")


def band_energy(acc, dt: float, band=CRITICAL_BAND) -> float:
    """Energy ∫ a_band(t)² dt of the acceleration in `band` (Hz), in (m/s²)²·s.

    `acc` is (k,) or (k, d) sampled every `dt` seconds (d components are summed). The mean
    is removed, and by Parseval the band energy is the sum of the one-sided periodogram
    bins with ``band[0] <= f <= band[1]``: the energy of the ideal band-pass-filtered signal.
    Runs of equal length compare directly; divide by the duration for a mean power.
    """
    a = np.asarray(acc, dtype=float)
    if a.ndim == 1:
        a = a[:, None]
    k = a.shape[0]
    if k < 2:
        return 0.0
    if not np.all(np.isfinite(a)):
        raise ValueError("acceleration series contains non-finite values")
    a = a - a.mean(axis=0)
    spec = np.fft.rfft(a, axis=0)
    freqs = np.fft.rfftfreq(k, d=dt)
    weight = np.full(freqs.size, 2.0)  # one-sided: every bin but DC and Nyquist counts twice
    weight[0] = 1.0
    if k % 2 == 0:
        weight[-1] = 1.0
    mask = (freqs >= band[0]) & (freqs <= band[1])
    power = np.sum(weight[mask, None] * np.abs(spec[mask]) ** 2) / k**2  # mean square
    return float(power * k * dt)


def summarize(y, r, costs, solve_times, **extra) -> dict:
    """The run metrics as a flat dict (what the controller logs and the demo writes)."""
    out = {
        "c_prec": c_prec(y, r),
        "e_max": e_max(y, r),
        "c_obj": c_obj(costs),
        "t_solve_avg": t_solve_avg(solve_times),
        "t_solve_p99": t_solve_p99(solve_times),
    }
    out.update(extra)
    return out


class StreamingStats:
    """Count, mean, max and a quantile of a stream in constant memory (a shift-long run).

    The quantile comes from a histogram with logarithmic bins of `resolution` relative width
    between `low` and `high` (values outside are counted in the end bins), so p99 of solve
    times is known to about 1 % without keeping them.
    """

    def __init__(self, low: float = 1e-6, high: float = 100.0, resolution: float = 0.01):
        self.low, self.high = float(low), float(high)
        self._log_step = float(np.log1p(resolution))
        bins = int(np.ceil(np.log(self.high / self.low) / self._log_step)) + 2
        self._hist = np.zeros(bins, dtype=np.int64)
        self.count = 0
        self.total = 0.0
        self.max = float("nan")

    def add(self, value: float) -> None:
        """Add one finite value (non-finite values are ignored)."""
        v = float(value)
        if not np.isfinite(v):
            return
        self.count += 1
        self.total += v
        self.max = v if self.count == 1 else max(self.max, v)
        if v <= self.low:
            k = 0
        else:
            k = min(int(np.log(v / self.low) / self._log_step) + 1, self._hist.size - 1)
        self._hist[k] += 1

    @property
    def mean(self) -> float:
        return self.total / self.count if self.count else float("nan")

    def quantile(self, q: float) -> float:
        """The q-quantile (0..1), to the histogram's resolution (upper bin edge, capped at
        the maximum seen)."""
        if not self.count:
            return float("nan")
        rank = q * self.count
        k = int(np.searchsorted(np.cumsum(self._hist), rank, side="left"))
        edge = self.low * float(np.exp(self._log_step * k))
        return min(edge, self.max)
