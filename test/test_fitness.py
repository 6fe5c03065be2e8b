"""Data-fitness scores (thesis §5.2.1, Figs. 5.2-5.4) and the window selection built on them."""

import math

import numpy as np
import pytest

from deepc_ros.core import fitness as fit
from deepc_ros.core.reference import CircleReference, TimedPath

DT = 0.05
L = 40


@pytest.fixture(scope="module")
def circle():
    return CircleReference([4.0, -1.0], 0.5, 10.0)


def _t(seconds):
    return DT * np.arange(int(round(seconds / DT)))


def _smooth_inputs(t, rng):
    """Fig. 5.3 A: a slowly changing offset plus a sine of varying frequency, marginal noise."""
    chirp = 0.15 * np.sin(2 * np.pi * (0.05 * t + 0.004 * t**2))
    offset = 0.05 * np.sin(2 * np.pi * 0.02 * t)
    u0 = offset + chirp + rng.normal(0, 0.001, t.size)
    u1 = 0.1 * np.cos(2 * np.pi * (0.08 * t + 0.003 * t**2)) + rng.normal(0, 0.001, t.size)
    return np.column_stack([u0, u1])


def _jerky_inputs(t, rng):
    """Fig. 5.3 B: excitation by high-frequency, noisy, nervous commands."""
    steps = rng.choice([-0.15, 0.15], size=(t.size // 2 + 1, 2)).repeat(2, axis=0)[: t.size]
    return steps + rng.normal(0, 0.05, (t.size, 2))


# --- reference sampling --------------------------------------------------------------------
def test_reference_samples_circle_one_period_with_wrapping_snippets(circle):
    pts, snippets = fit.reference_samples(circle, DT, L)
    assert pts.shape == (200, 2) and snippets.shape == (200, L, 2)
    assert np.allclose(np.linalg.norm(pts - circle.center, axis=1), 0.5)
    # A snippet starting near the end of the period continues past the start (wraps).
    assert np.allclose(snippets[-1, 1], pts[0])
    assert np.allclose(snippets[3], pts[3 : 3 + L])


def test_reference_samples_path_and_array_and_stride():
    path = TimedPath([0.0, 4.0], [[3.0, -1.0], [3.0, 0.0]])
    pts, snippets = fit.reference_samples(path, DT, L)
    assert pts.shape == (81, 2) and snippets.shape == (81 - L + 1, L, 2)
    assert np.allclose(snippets[0, :, 1], -1.0 + 0.25 * DT * np.arange(L))
    arr_pts, arr_snips = fit.reference_samples(pts, DT, L)
    assert np.allclose(arr_snips, snippets)
    _, few = fit.reference_samples(pts, DT, L, max_snippets=10)
    assert few.shape[0] <= 10 and np.allclose(few[0], snippets[0])
    # A path shorter than a snippet is one snippet with its end held.
    _, short = fit.reference_samples(TimedPath([0.0, 1.0], [[0, 0], [1, 0]]), DT, L)
    assert short.shape == (1, L, 2) and np.allclose(short[0, -1], [1.0, 0.0])
    with pytest.raises(TypeError):
        fit.reference_samples(object(), DT, L)


# --- operational coverage (Fig. 5.2) -------------------------------------------------------
def test_coverage_formula_and_ordering(circle):
    rng = np.random.default_rng(1)
    pts, _ = fit.reference_samples(circle, DT, L)
    # Data sweeping the area around the reference (a Lissajous figure over 1.6 m x 1.6 m).
    t = _t(60)
    around = np.column_stack(
        [4.0 + 0.8 * np.sin(2 * np.pi * 0.11 * t), -1.0 + 0.8 * np.sin(2 * np.pi * 0.17 * t)]
    )
    elsewhere = around + np.array([-2.5, 1.5])  # same motion, 2.9 m away
    cov_a = fit.coverage_score(pts, around)
    cov_b = fit.coverage_score(pts, elsewhere)
    assert cov_a > 0.8 and cov_b < 0.01
    # Exactly on the reference: 1; every point at rho: exp(-1/2); rho sets the scale.
    assert fit.coverage_score(pts, pts) == pytest.approx(1.0)
    shifted = pts + np.array([0.0, 0.1])
    d = fit.nearest_distances(pts, shifted)
    assert np.all(d <= 0.1 + 1e-12)
    one = fit.coverage_from_distances(np.full(5, 0.1), radius=0.1)
    assert one == pytest.approx(math.exp(-0.5))
    assert fit.coverage_score(pts, np.empty((0, 2))) == 0.0
    assert fit.coverage_score(pts, around, radius=0.05) < cov_a
    noisy = around + rng.normal(0, 0.01, around.shape)
    assert abs(fit.coverage_score(pts, noisy) - cov_a) < 0.05


# --- input smoothness (Fig. 5.3) -----------------------------------------------------------
def test_smooth_excitation_scores_higher_than_jerky():
    rng = np.random.default_rng(2)
    t = _t(30)
    smooth = fit.smoothness_score(_smooth_inputs(t, rng), DT)
    jerky = fit.smoothness_score(_jerky_inputs(t, rng), DT)
    assert smooth > 0.85 and jerky < 0.2
    assert 0.0 <= jerky < smooth <= 1.0


def test_channel_smoothness_sine_frequency_is_exact():
    # f_jerk inverts the second difference of a sinusoid exactly: at f = f_c the jerk score is 1/2.
    t = _t(40)
    spectral, jerk, rms_jerk = fit.channel_smoothness(np.sin(2 * np.pi * 1.0 * t), DT, 1.0)
    assert jerk == pytest.approx(0.5, abs=1e-3)
    assert rms_jerk == pytest.approx((2 * np.pi) ** 2 / math.sqrt(2), rel=0.02)
    slow = fit.channel_smoothness(np.sin(2 * np.pi * 0.2 * t), DT, 1.0)
    assert slow[0] > 0.999 and slow[1] == pytest.approx(1 / (1 + 0.04), abs=1e-3)
    fast = fit.channel_smoothness(np.sin(2 * np.pi * 3.0 * t), DT, 1.0)
    assert fast[0] < 0.01
    assert fit.channel_smoothness(np.full(100, 0.3), DT) is None  # no motion: left out


def test_smoothness_is_length_weighted_and_ignores_still_channels():
    rng = np.random.default_rng(3)
    t = _t(20)
    s = _smooth_inputs(t, rng)
    j = _jerky_inputs(t, rng)
    frozen = np.column_stack([s[:, 0], np.zeros(t.size)])
    # A frozen channel neither helps nor hurts.
    assert fit.smoothness_score(frozen, DT) == pytest.approx(
        fit.smoothness_score(s[:, :1], DT), rel=1e-9
    )
    both = fit.smoothness_score([s, j], DT)
    assert both == pytest.approx(
        0.5 * (fit.smoothness_score(s, DT) + fit.smoothness_score(j, DT)), rel=1e-9
    )
    long_smooth = fit.smoothness_score([np.vstack([s, s]), j], DT)
    assert long_smooth > both


# --- trajectory recognition (Fig. 5.4) -----------------------------------------------------
def _fig54():
    """A vertical reference; data A: a near-copy; data B: three horizontal sweeps through it."""
    T = 120
    z = np.linspace(-1.5, -0.3, T)  # 1.2 m up in 6 s
    ref = np.column_stack([np.full(T, 4.0), z])
    rng = np.random.default_rng(4)
    wiggle = 0.03 * np.sin(np.linspace(0, 3 * np.pi, T))
    copy = ref + np.column_stack([wiggle, 0.0 * wiggle]) + rng.normal(0, 0.003, (T, 2))
    sweeps = []
    for level in (-1.3, -0.9, -0.5):
        x = np.linspace(3.0, 5.0, T)  # 2 m sideways in 6 s, crossing the reference
        sweeps.append(np.column_stack([x, np.full(T, level) + 0.05 * (x - 4.0)]))
    return ref, copy, sweeps


def test_near_copy_of_reference_is_recognised_combinations_are_not():
    ref, copy, sweeps = _fig54()
    _, snippets = fit.reference_samples(ref, DT, L)
    rec_a = fit.recognition_score(snippets, copy)
    rec_b = fit.recognition_score(snippets, sweeps)
    assert rec_a > 0.9 and rec_b < 0.3
    # Recognition is about the motion's shape and speed, not where: that is coverage's job.
    assert fit.recognition_score(snippets, copy + np.array([1.0, 0.5])) == pytest.approx(rec_a)
    # The same path at a third of the speed is a different trajectory: for a straight line the
    # best snippet leaves (1 - 1/3)^2 of the motion unexplained, R2 = 1 - 4/9.
    slow = np.repeat(ref, 3, axis=0)
    assert fit.recognition_score(snippets, slow) == pytest.approx(5 / 9, abs=0.01)
    # Standing still explains none of the motion.
    assert fit.recognition_score(snippets, np.tile([4.0, -1.0], (200, 1))) == pytest.approx(0.0)


def test_recognition_errors_use_whole_columns_of_every_window():
    ref, copy, sweeps = _fig54()
    _, snippets = fit.reference_samples(ref, DT, L)
    e_all = fit.recognition_errors(snippets, [sweeps[0], copy])
    assert np.allclose(e_all, fit.recognition_errors(snippets, copy))
    # A window shorter than a snippet has no column and contributes nothing.
    assert np.all(np.isinf(fit.recognition_errors(snippets, [copy[: L - 1]])))
    assert fit.recognition_from_errors([0.0, 0.5, 2.0]) == pytest.approx(0.5)


# --- combination and window selection -----------------------------------------------------
def test_combine_scores_in_unit_interval_and_union_semantics(circle):
    rng = np.random.default_rng(5)
    pts, snips = fit.reference_samples(circle, DT, L)
    t = _t(20)
    xz_on = circle.circle_points(t)
    xz_off = xz_on + np.array([2.0, 0.0])
    u = _smooth_inputs(t, rng)
    f_on = fit.window_features(u, DT, xz_on, pts, snips)
    f_off = fit.window_features(u, DT, xz_off, pts, snips)
    on, off = fit.combine([f_on]), fit.combine([f_off])
    both = fit.combine([f_on, f_off], input_names=["boom", "dipper"])
    for s in (on, off, both):
        for v in (s.coverage, s.smoothness, s.recognition, s.overall):
            assert 0.0 <= v <= 1.0
    assert on.coverage > 0.99 and off.coverage < 0.01
    assert on.recognition > 0.95 and off.recognition == pytest.approx(on.recognition)
    assert both.coverage == pytest.approx(on.coverage)  # union: the best window counts
    assert on.overall > off.overall
    assert set(both.details["smoothness"]["channels"]) == {"boom", "dipper"}
    # Without a reference only smoothness is known, and it is the overall score.
    no_ref = fit.combine([fit.window_features(u, DT)])
    assert no_ref.coverage is None and no_ref.recognition is None
    assert no_ref.overall == no_ref.smoothness
    d = no_ref.as_dict()
    assert set(d) == {"coverage", "smoothness", "recognition", "overall", "details"}


def test_select_windows_prefers_covering_and_complementary_windows(circle):
    rng = np.random.default_rng(6)
    pts, snips = fit.reference_samples(circle, DT, L)
    t = _t(10)
    u = _smooth_inputs(t, rng)
    top = circle.circle_points(t[:100] + 0.0)  # first half of the circle
    bottom = circle.circle_points(t[:100] + 5.0)  # second half
    far = top + np.array([0.0, 2.5])
    feats = [fit.window_features(u[:100], DT, xz, pts, snips) for xz in (far, top, bottom, top)]
    spans = [(0, 0.0, 5.0), (0, 5.0, 10.0), (1, 0.0, 5.0), (0, 7.0, 12.0)]
    assert fit.select_windows(feats, spans, 1) == [1]
    # Two windows: the halves that complete the circle, not the far one, not the overlapping copy.
    assert fit.select_windows(feats, spans, 2) == [1, 2]
    # Asking for more than fit without overlap returns what fits.
    assert len(fit.select_windows(feats, spans, 4)) == 3
    with pytest.raises(ValueError):
        fit.select_windows(feats, spans, 0)


def _lti(seed, T, a):
    """Noise-free trajectory of a stable 1-input, 1-output second-order system (pole a)."""
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(T, 1))
    y = np.zeros((T, 1))
    for k in range(2, T):
        y[k] = 2 * a * y[k - 1] - a * a * y[k - 2] + 0.5 * u[k - 1]
    return u, y


def test_prediction_error_tells_the_right_model_from_a_wrong_one():
    from deepc_ros.core.hankel import HankelData

    u, y = _lti(0, 400, 0.8)
    t = np.arange(400) * 0.05
    right = HankelData.from_trajectories(u[:200], y[:200], 4, 6, dt=0.05)
    uw, yw = _lti(1, 200, 0.3)  # a different system
    wrong = HankelData.from_trajectories(uw, yw, 4, 6, dt=0.05)
    held_out = [(t[0], t[199])]  # only the second half of the recording is scored
    e_right = fit.prediction_error(right, t, u, y, exclude=held_out)
    e_wrong = fit.prediction_error(wrong, t, u, y, exclude=held_out)
    assert e_right < 1e-4 * np.abs(y).mean() and e_wrong > 0.1 * np.abs(y).mean()
    # nothing left to score: nan, not a misleading number
    assert math.isnan(fit.prediction_error(right, t, u, y, exclude=[(t[0], t[-1])]))
