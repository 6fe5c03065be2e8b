"""Excitation signal (deepc_ros.core.excitation): PE, smooth, inside its box; no ROS needed."""

import numpy as np
import pytest

from deepc_ros.core.excitation import (
    DEFAULT_VELOCITY_LIMIT,
    Excitation,
    ExcitationConfig,
    box_guard,
)
from deepc_ros.core.hankel import block_hankel, persistency_of_excitation

DT = 0.05
Q0_4 = np.array([0.75, 0.03, 0.8, 0.0])


def run_plant(cfg, q0, dead_time=0.7, lag_hz=0.5, steps=None):
    """Excitation in closed loop with a hydraulic-like joint: dead time, lag, integrator.

    Returns the commands u (k, m) and the positions q (k, m).
    """
    ex = Excitation(cfg)
    q = np.array(q0[: len(cfg.joints)], dtype=float)
    ex.start(q)
    delay = [np.zeros(len(q))] * int(round(dead_time / DT))
    v = np.zeros(len(q))
    a = 1 - np.exp(-2 * np.pi * lag_hz * DT)
    us, qs = [], []
    for k in range(steps or int(round(cfg.duration / DT)) + 5):
        u = ex.step(k * DT, q)
        delay.append(u)
        v += a * (delay.pop(0) - v)
        q = q + v * DT
        us.append(u)
        qs.append(q.copy())
    return np.array(us), np.array(qs), ex


def jerk(u):
    """Largest |d^2u/dt^2| per joint (u is a velocity, so this is the position jerk)."""
    return np.abs(np.diff(u, 2, axis=0)).max(axis=0) / DT**2


@pytest.mark.parametrize(
    "joints, order",
    [(("boom", "dipper"), 40), (("boom", "dipper", "telescope", "shovel"), 50)],
)
def test_persistently_exciting_of_order_tini_plus_n(joints, order):
    """H_{T_ini+N}(u) has full row rank (T_ini = N = 20 for 2-DOF, 25 for 4-DOF) and is not
    just barely so: the smallest singular value is far above rounding noise."""
    u, _, _ = run_plant(ExcitationConfig(joints=joints, duration=40.0, seed=3), Q0_4)
    pe = persistency_of_excitation(u, order)
    assert pe.is_pe, pe.describe()
    s = np.linalg.svd(block_hankel(u, order), compute_uv=False)
    assert s[-1] / s[0] > 1e-6


def test_smooth_and_band_limited():
    """Bounded jerk, and the energy sits in the excitation band, not in 1-2 Hz chassis modes."""
    cfg = ExcitationConfig(joints=("boom", "dipper"), duration=60.0, seed=1)
    u, _, _ = run_plant(cfg, Q0_4)
    assert np.all(jerk(u) < 3.0), jerk(u)
    spec = np.abs(np.fft.rfft(u - u.mean(axis=0), axis=0)) ** 2
    f = np.fft.rfftfreq(len(u), DT)
    high = spec[f > 1.0].sum(axis=0) / spec.sum(axis=0)
    assert np.all(high < 0.01), high
    # The same energy as white noise (thesis Fig. 5.3 example B) is two orders jerkier.
    noisy = np.random.default_rng(0).standard_normal(u.shape) * u.std(axis=0)
    assert np.all(jerk(noisy) > 50 * jerk(u))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_stays_in_box_with_dead_time_even_at_large_amplitude(seed):
    joints = ("boom", "dipper", "telescope", "shovel")
    cfg = ExcitationConfig(
        joints=joints, duration=60.0, seed=seed, amplitude=0.3, velocity_limit=0.4
    )
    u, q, ex = run_plant(cfg, Q0_4)
    tol = 0.02  # rad (m): the joints coast on through the 0.7 s dead time
    assert np.all(q >= ex.lower - tol) and np.all(q <= ex.upper + tol)
    assert np.all(np.abs(u) <= 0.4 + 1e-12) and np.all(np.isfinite(u))
    # ... and the box is actually used, not avoided: most of every joint's range is visited.
    assert np.all((q.max(axis=0) - q.min(axis=0)) > 0.6 * (ex.upper - ex.lower))


def test_ramps_in_and_out_and_ends_at_zero():
    cfg = ExcitationConfig(joints=("boom", "dipper"), duration=20.0, ramp=3.0, seed=4)
    u, _, ex = run_plant(cfg, Q0_4, steps=int(22.0 / DT))
    t = np.arange(len(u)) * DT
    assert np.all(u[0] == 0.0)
    assert np.abs(u[t < 0.5]).max() < 0.01
    assert np.abs(u[(t > 5) & (t < 15)]).max() > 0.05
    assert np.all(u[t >= cfg.duration] == 0.0)
    assert np.abs(u[(t > cfg.duration - cfg.tail) & (t < cfg.duration)]).max() < 0.01
    assert ex.finished(cfg.duration) and not ex.finished(cfg.duration - DT)


def test_deterministic_in_seed_and_joints_differ():
    cfg = ExcitationConfig(joints=("boom", "dipper"), duration=30.0, seed=7)
    u1, _, _ = run_plant(cfg, Q0_4)
    u2, _, _ = run_plant(cfg, Q0_4)
    u3, _, _ = run_plant(ExcitationConfig(joints=("boom", "dipper"), duration=30.0, seed=8), Q0_4)
    assert np.array_equal(u1, u2)
    assert not np.allclose(u1, u3)
    assert abs(np.corrcoef(u1[:, 0], u1[:, 1])[0, 1]) < 0.5


def test_default_velocity_limits_hold():
    joints = ("boom", "dipper", "telescope", "shovel")
    u, _, _ = run_plant(ExcitationConfig(joints=joints, duration=30.0, amplitude=2.0), Q0_4)
    limit = np.array([DEFAULT_VELOCITY_LIMIT[j] for j in joints])
    assert np.all(np.abs(u) <= limit + 1e-12)


def test_box_guard():
    lower, upper, margin, ret = np.array([0.0]), np.array([1.0]), 0.2, 0.1
    # Far inside: unchanged. At the upper edge: outward motion gone, a return velocity left.
    assert box_guard([0.5], [0.3], lower, upper, margin, ret)[0] == pytest.approx(0.3)
    assert box_guard([1.0], [0.3], lower, upper, margin, ret)[0] == pytest.approx(-ret)
    assert box_guard([1.0], [-0.3], lower, upper, margin, ret)[0] == pytest.approx(-0.3 - ret)
    assert box_guard([-0.1], [-0.3], lower, upper, margin, ret)[0] == pytest.approx(ret)
    # Continuous through the band.
    q = np.linspace(0.7, 1.05, 200)
    g = [box_guard([x], [0.3], lower, upper, margin, ret)[0] for x in q]
    assert np.max(np.abs(np.diff(g))) < 0.02


def test_hold_restarts_smoothly_from_zero():
    ex = Excitation(ExcitationConfig(joints=("boom",), duration=30.0, seed=2))
    ex.start([0.75])
    for k in range(200):
        ex.step(k * DT, [0.75])
    ex.hold()
    first = ex.step(200 * DT, [0.75])
    assert abs(first[0]) < 0.02


def test_waypoints_are_visited():
    wp = ((0.5, -0.2), (0.9, 0.3))
    cfg = ExcitationConfig(
        joints=("boom", "dipper"),
        duration=40.0,
        waypoints=wp,
        box_lower=(0.3, -0.5),
        box_upper=(1.1, 0.6),
        amplitude=0.02,
        seed=1,
    )
    _, q, _ = run_plant(cfg, Q0_4, dead_time=0.2)
    for p in wp:
        assert np.min(np.linalg.norm(q - np.array(p), axis=1)) < 0.08


def test_region_pulls_back_to_last_pose_inside():
    """Outside the shovel region the target becomes the last pose seen inside."""
    cfg = ExcitationConfig(
        joints=("boom",), duration=30.0, amplitude=0.0, region=(0.0, 10.0, 0.0, 1.0)
    )
    ex = Excitation(cfg)
    ex.start([0.75])
    for k in range(100):
        ex.step(k * DT, [0.75], shovel_xz=(5.0, 0.5))  # inside: 0.75 remembered
    for k in range(100, 140):
        u = ex.step(k * DT, [0.95], shovel_xz=(5.0, 2.0))  # outside, above that pose
    assert u[0] == pytest.approx(cfg.offset_gain * (0.75 - 0.95), rel=0.05)


@pytest.mark.parametrize(
    "kwargs, word",
    [
        (dict(joints=("boom", "stick")), "stick"),
        (dict(f_max=10.0), "f_max"),
        (dict(duration=5.0, ramp=3.0), "duration"),
        (dict(amplitude=(0.1, 0.2, 0.3)), "amplitude"),
        (dict(box_lower=(1.0, 0.0), box_upper=(0.5, 1.0)), "empty excitation box"),
        (dict(waypoints=((0.1,),)), "waypoints"),
        (dict(region=(5.0, 4.0, 0.0, 1.0)), "region"),
    ],
)
def test_config_errors_name_the_problem(kwargs, word):
    with pytest.raises(ValueError, match=word):
        Excitation(ExcitationConfig(**{"joints": ("boom", "dipper"), **kwargs}))
