"""Run metrics: thesis eqs. 5.2-5.4, e_max, and the 1-2 Hz band energy of the chassis."""

import math

import numpy as np
import pytest

from deepc_ros.core import metrics


def test_tracking_metrics_on_hand_computed_errors():
    y = np.array([[0.0, 0.0], [3.0, 4.0], [1.0, 1.0]])
    r = np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 2.0]])
    # distances 0, 5, 1
    assert metrics.c_prec(y, r) == pytest.approx(2.0)
    assert metrics.e_max(y, r) == pytest.approx(5.0)
    with pytest.raises(ValueError, match="shape"):
        metrics.c_prec(y, r[:2])
    assert math.isnan(metrics.c_prec(np.zeros((0, 2)), np.zeros((0, 2))))


def test_cost_and_solve_time_metrics():
    assert metrics.c_obj([1.0, 2.5, 3.5]) == pytest.approx(7.0)
    times = np.linspace(0.001, 0.100, 100)
    assert metrics.t_solve_avg(times) == pytest.approx(np.mean(times))
    p99 = metrics.t_solve_p99(times)
    assert 0.098 < p99 <= 0.100
    s = metrics.summarize([[0, 0]], [[0, 1]], [2.0], [0.01], ticks=1)
    assert s == {
        "c_prec": 1.0,
        "e_max": 1.0,
        "c_obj": 2.0,
        "t_solve_avg": 0.01,
        "t_solve_p99": 0.01,
        "ticks": 1,
    }


def test_band_energy_counts_only_the_critical_band():
    dt, duration = 0.01, 20.0
    t = np.arange(0.0, duration, dt)
    in_band = 2.0 * np.sin(2 * np.pi * 1.5 * t)  # mean square 2, energy 2 * duration
    below = 3.0 * np.sin(2 * np.pi * 0.3 * t)
    above = 3.0 * np.sin(2 * np.pi * 5.0 * t)
    assert metrics.band_energy(in_band, dt) == pytest.approx(2.0 * duration, rel=1e-6)
    assert metrics.band_energy(below + above + 7.0, dt) == pytest.approx(0.0, abs=1e-9)
    mixed = metrics.band_energy(in_band + below + above, dt)
    assert mixed == pytest.approx(2.0 * duration, rel=1e-6)
    # components of a (k, d) series add up
    two = metrics.band_energy(np.column_stack([in_band, in_band]), dt)
    assert two == pytest.approx(4.0 * duration, rel=1e-6)
    # a smoother (lower-amplitude) oscillation has less band energy: what lambda_u/a aim at
    assert metrics.band_energy(0.5 * in_band, dt) < metrics.band_energy(in_band, dt)
    with pytest.raises(ValueError, match="non-finite"):
        metrics.band_energy(np.array([0.0, np.nan, 1.0]), dt)


def test_streaming_stats_match_the_exact_figures_in_constant_memory():
    """Mean and max exact, p99 within the histogram's 1 % resolution; memory independent of
    the number of values (a shift-long controller run)."""
    from deepc_ros.core.metrics import StreamingStats

    rng = np.random.default_rng(3)
    x = rng.lognormal(mean=np.log(2e-3), sigma=0.6, size=20000)
    s = StreamingStats()
    size = s._hist.nbytes
    for v in x:
        s.add(v)
    s.add(float("nan"))  # ignored
    assert s.count == x.size and s._hist.nbytes == size
    assert s.mean == pytest.approx(x.mean(), rel=1e-12) and s.max == x.max()
    assert s.quantile(0.99) == pytest.approx(np.percentile(x, 99), rel=0.015)
    assert StreamingStats().quantile(0.99) != StreamingStats().quantile(0.99)  # nan when empty
