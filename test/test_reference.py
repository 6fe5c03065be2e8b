"""Reference trajectories: circle geometry, lead-in smoothness, timed paths, DeePC horizon."""

import math

import numpy as np
import pytest

from deepc_ros.core.reference import (
    CircleReference,
    TimedPath,
    horizon_times,
    output_horizon,
    smoothstep,
)


def test_smoothstep_ends_flat_and_monotone():
    s = np.linspace(-0.5, 1.5, 2001)
    w = smoothstep(s)
    assert w[0] == 0.0 and w[-1] == 1.0
    assert np.all(np.diff(w) >= 0.0)
    h = 1e-4
    for end in (0.0, 1.0):
        d1 = (smoothstep(end + h) - smoothstep(end - h)) / (2 * h)
        d2 = (smoothstep(end + h) - 2 * smoothstep(end) + smoothstep(end - h)) / h**2
        assert abs(d1) < 1e-6 and abs(d2) < 1e-3


def test_circle_radius_period_phase_and_direction():
    ref = CircleReference([4.0, 1.0], 0.5, 20.0, phase=math.pi / 2, direction=1)
    t = np.linspace(0.0, 40.0, 801)
    p = ref.points(t)
    np.testing.assert_allclose(np.linalg.norm(p - [4.0, 1.0], axis=1), 0.5, atol=1e-12)
    np.testing.assert_allclose(p[0], [4.0, 1.5], atol=1e-12)  # phase pi/2: top of the circle
    np.testing.assert_allclose(ref.points([20.0])[0], p[0], atol=1e-12)  # one lap per period
    # counter-clockwise in x-z: from the top the point moves to -x
    assert ref.points([1.0])[0, 0] < 4.0
    cw = CircleReference([4.0, 1.0], 0.5, 20.0, phase=math.pi / 2, direction=-1)
    assert cw.points([1.0])[0, 0] > 4.0


def test_lead_in_starts_at_the_shovel_and_joins_the_circle_smoothly():
    start = np.array([3.0, 0.0])
    ref = CircleReference([4.0, 1.0], 0.5, 20.0, phase=0.0, lead_in=4.0, start=start, t0=10.0)
    np.testing.assert_allclose(ref.points([10.0])[0], start, atol=1e-12)
    np.testing.assert_allclose(ref.points([5.0])[0], start, atol=1e-12)  # before t0: held
    np.testing.assert_allclose(ref.points([14.0])[0], [4.5, 1.0], atol=1e-12)  # phase 0 joint
    t = np.arange(10.0, 20.0, 0.01)
    after = t >= 14.0
    p = ref.points(t)
    np.testing.assert_allclose(p[after], ref.circle_points(t[after]), atol=1e-12)
    v = np.diff(p, axis=0) / 0.01
    assert np.linalg.norm(v[0]) < 1e-3  # starts from rest
    assert np.max(np.linalg.norm(np.diff(v, axis=0), axis=1)) < 0.01  # no velocity jump


@pytest.mark.parametrize(
    "kwargs",
    [
        {"radius": 0.0},
        {"radius": -1.0},
        {"period": 0.0},
        {"direction": 2},
        {"lead_in": -1.0},
        {"center": [1.0, float("nan")]},
        {"center": [1.0, 2.0, 3.0]},
    ],
)
def test_circle_rejects_bad_parameters(kwargs):
    args = {"center": [4.0, 1.0], "radius": 0.5, "period": 20.0, **kwargs}
    with pytest.raises(ValueError):
        CircleReference(args.pop("center"), args.pop("radius"), args.pop("period"), **args)


def test_timed_path_interpolates_by_time_and_holds_the_ends():
    path = TimedPath([1.0, 2.0, 4.0], [[0.0, 0.0], [1.0, 2.0], [3.0, 2.0]])
    p = path.points([0.0, 1.0, 1.5, 3.0, 4.0, 10.0])
    np.testing.assert_allclose(
        p, [[0, 0], [0, 0], [0.5, 1.0], [2.0, 2.0], [3.0, 2.0], [3.0, 2.0]], atol=1e-12
    )
    single = TimedPath([5.0], [[1.0, 2.0]])
    np.testing.assert_allclose(single.points([0.0, 9.0]), [[1.0, 2.0], [1.0, 2.0]])
    with pytest.raises(ValueError, match="non-decreasing"):
        TimedPath([2.0, 1.0], [[0, 0], [1, 1]])
    with pytest.raises(ValueError, match="no poses"):
        TimedPath([], np.zeros((0, 2)))


def test_output_horizon_rows_columns_and_held_joint_channels():
    ref = CircleReference([4.0, 1.0], 0.5, 20.0)
    r = output_horizon(ref, 3.0, 5, 0.05, ["x", "z", "boom"], hold=[0.0, 0.0, 0.7])
    times = horizon_times(3.0, 5, 0.05, offset=1)
    np.testing.assert_allclose(times, 3.0 + 0.05 * np.arange(1, 6))
    np.testing.assert_allclose(r[:, :2], ref.points(times), atol=1e-12)
    np.testing.assert_allclose(r[:, 2], 0.7)
    swapped = output_horizon(ref, 3.0, 5, 0.05, ["z", "x"], offset=0)
    np.testing.assert_allclose(swapped[:, ::-1], ref.points(horizon_times(3.0, 5, 0.05, 0)))
    with pytest.raises(ValueError, match="dipper"):
        output_horizon(ref, 3.0, 5, 0.05, ["x", "z", "dipper"])
