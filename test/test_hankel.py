"""Block Hankel construction, mosaic data, persistency of excitation and the artifact."""

import json
import zipfile

import numpy as np
import pytest

from deepc_ros.core.hankel import (
    ArtifactError,
    HankelData,
    block_hankel,
    hankel_ratio,
    persistency_of_excitation,
    recommend_length,
    willems_min_length,
)


def test_block_hankel_small_example_by_hand():
    # w_k = (k, 10k): two channels, T = 4, depth L = 2 -> 4 rows, 3 columns.
    w = np.array([[0, 0], [1, 10], [2, 20], [3, 30]], dtype=float)
    H = block_hankel(w, 2)
    expected = np.array(
        [
            [0, 1, 2],
            [0, 10, 20],
            [1, 2, 3],
            [10, 20, 30],
        ],
        dtype=float,
    )
    np.testing.assert_array_equal(H, expected)


def test_block_hankel_shape_and_column_order():
    rng = np.random.default_rng(0)
    w = rng.normal(size=(30, 3))
    H = block_hankel(w, 5)
    assert H.shape == (15, 26)
    for j in (0, 7, 25):
        np.testing.assert_array_equal(H[:, j], w[j : j + 5].reshape(-1))


def test_block_hankel_rejects_short_signal():
    with pytest.raises(ValueError, match="shorter than the Hankel depth"):
        block_hankel(np.zeros((3, 1)), 4)


def test_from_trajectories_splits_past_and_future():
    rng = np.random.default_rng(1)
    u, y = rng.normal(size=(40, 2)), rng.normal(size=(40, 3))
    d = HankelData.from_trajectories(u, y, t_ini=4, n=6)
    assert d.Up.shape == (8, 31) and d.Uf.shape == (12, 31)
    assert d.Yp.shape == (12, 31) and d.Yf.shape == (18, 31)
    assert (d.m, d.p, d.columns) == (2, 3, 31)
    # column 5: past = samples 5..8, future = samples 9..14
    np.testing.assert_array_equal(d.Up[:, 5], u[5:9].reshape(-1))
    np.testing.assert_array_equal(d.Uf[:, 5], u[9:15].reshape(-1))
    np.testing.assert_array_equal(d.Yp[:, 5], y[5:9].reshape(-1))
    np.testing.assert_array_equal(d.Yf[:, 5], y[9:15].reshape(-1))


def test_mosaic_columns_never_straddle_windows():
    u1, y1 = np.arange(12.0)[:, None], np.arange(12.0)[:, None] * 2
    u2, y2 = 100 + np.arange(9.0)[:, None], 200 + np.arange(9.0)[:, None]
    d = HankelData.from_trajectories([u1, u2], [y1, y2], t_ini=2, n=3)
    # window 1 gives 12-5+1 = 8 columns, window 2 gives 9-5+1 = 5 columns
    assert d.columns == 13 and d.window_lengths == (12, 9)
    H = np.vstack([d.Up, d.Uf])
    np.testing.assert_array_equal(H[:, :8], block_hankel(u1, 5))
    np.testing.assert_array_equal(H[:, 8:], block_hankel(u2, 5))
    # every column is a contiguous ramp from one window only
    assert np.all(np.diff(H, axis=0) == 1)


def test_from_trajectories_rejects_bad_input():
    with pytest.raises(ValueError, match="fewer than t_ini"):
        HankelData.from_trajectories(np.zeros((5, 1)), np.zeros((5, 1)), 3, 3)
    with pytest.raises(ValueError, match="NaN"):
        u = np.zeros((20, 1))
        u[3] = np.nan
        HankelData.from_trajectories(u, np.zeros((20, 1)), 3, 3)
    with pytest.raises(ValueError, match="output samples"):
        HankelData.from_trajectories(np.zeros((20, 1)), np.zeros((19, 1)), 3, 3)


def test_pe_true_for_random_input_and_false_for_constant_or_short():
    rng = np.random.default_rng(2)
    m, L = 2, 10
    T = willems_min_length(m, L)  # the shortest possible PE window
    assert T == 29
    assert persistency_of_excitation(rng.normal(size=(T, m)), L).is_pe
    short = persistency_of_excitation(rng.normal(size=(T - 1, m)), L)
    assert not short.is_pe and "record more data" in short.describe()
    const = persistency_of_excitation(np.ones((200, m)), L)
    assert not const.is_pe and const.rank == 1
    # a single sinusoid excites only order 2 per channel
    t = np.arange(300)
    sine = np.stack([np.sin(0.3 * t), np.cos(0.5 * t)], axis=1)
    assert persistency_of_excitation(sine, 2).is_pe
    assert not persistency_of_excitation(sine, 3).is_pe


def test_pe_of_mosaic_uses_all_windows():
    rng = np.random.default_rng(3)
    m, L = 1, 8
    # each window alone has 5 columns < 8 rows; together 15 >= 8
    wins = [rng.normal(size=(12, m)) for _ in range(3)]
    assert not persistency_of_excitation(wins[0], L).is_pe
    assert persistency_of_excitation(wins, L).is_pe


def test_hankel_ratios_and_recommended_length():
    # thesis 4-DOF numbers: T=450, t_ini=N=25, p=2, m=4
    assert hankel_ratio(450 - 50 + 1, 2, 50) == pytest.approx(4.01)
    assert hankel_ratio(450 - 50 + 1, 4, 50) == pytest.approx(2.005)
    T = recommend_length(25, 25, 2)
    assert hankel_ratio(T - 50 + 1, 2, 50) >= 2.5
    assert hankel_ratio(T - 1 - 50 + 1, 2, 50) < 2.5
    rng = np.random.default_rng(4)
    d = HankelData.from_trajectories(rng.normal(size=(T, 4)), rng.normal(size=(T, 2)), 25, 25)
    assert d.hr_y == pytest.approx(2.5, abs=0.02)
    assert d.hr_u == pytest.approx(d.hr_y / 2)


def _data(seed=5):
    rng = np.random.default_rng(seed)
    return HankelData.from_trajectories(
        rng.normal(size=(60, 2)),
        rng.normal(size=(60, 2)),
        t_ini=5,
        n=5,
        dt=0.05,
        input_names=("boom", "dipper"),
        output_names=("x", "z"),
        meta={"source": {"bags": ["a"], "windows": [[0.0, 3.0]]}},
    )


def test_artifact_round_trip_without_pickle(tmp_path):
    d = _data()
    path = d.save(tmp_path / "h.npz")
    with np.load(path, allow_pickle=False) as z:
        assert set(z.files) == {"Up", "Yp", "Uf", "Yf", "meta"}
        meta = json.loads(str(z["meta"][()]))
    assert meta["t_ini"] == 5 and meta["n"] == 5 and meta["dt"] == 0.05
    assert meta["input_names"] == ["boom", "dipper"] and meta["input_units"] == ["rad/s"] * 2
    assert meta["output_units"] == ["m", "m"] and meta["is_pe"] is True
    assert meta["source"]["windows"] == [[0.0, 3.0]] and "created" in meta
    e = HankelData.load(path)
    for k in ("Up", "Yp", "Uf", "Yf"):
        np.testing.assert_array_equal(getattr(e, k), getattr(d, k))
    assert e.input_names == d.input_names and e.output_names == d.output_names
    assert e.window_lengths == d.window_lengths and e.hr_y == pytest.approx(d.hr_y)


def test_corrupt_and_foreign_files_give_clear_errors(tmp_path):
    bad = tmp_path / "corrupt.npz"
    bad.write_bytes(b"PK\x03\x04 definitely not a zip")
    with pytest.raises(ArtifactError, match="not an .npz archive"):
        HankelData.load(bad)
    text = tmp_path / "README.md"  # the wrong file (numpy calls it "pickled data")
    text.write_text("# not an artifact\n")
    with pytest.raises(ArtifactError, match="is not a Hankel artifact .not an .npz archive"):
        HankelData.load(text)
    with pytest.raises(ArtifactError, match="not found"):
        HankelData.load(tmp_path / "missing.npz")
    other = tmp_path / "other.npz"
    np.savez(other, a=np.zeros(3))
    with pytest.raises(ArtifactError, match="missing"):
        HankelData.load(other)
    # truncated artifact (a crash while copying)
    good = _data().save(tmp_path / "good.npz")
    trunc = tmp_path / "trunc.npz"
    trunc.write_bytes(good.read_bytes()[:200])
    with pytest.raises(ArtifactError):
        HankelData.load(trunc)
    # tampered metadata
    tampered = tmp_path / "tampered.npz"
    with zipfile.ZipFile(good) as z:
        arrays = {k[:-4]: np.load(z.open(k)) for k in z.namelist()}
    meta = json.loads(str(arrays["meta"][()]))
    meta["t_ini"] = 7
    arrays["meta"] = np.array(json.dumps(meta))
    np.savez(tampered, **arrays)
    with pytest.raises(ArtifactError, match="inconsistent"):
        HankelData.load(tampered)


def test_recorded_arrays_round_trip_and_are_optional(tmp_path):
    """HankelData.recorded is saved as extra arrays an old reader ignores (it opens the file
    with its five names), loaded back, carried by with_window, and validated like the rest."""
    d = _data()
    q = np.linspace(0.0, 1.0, 40).reshape(10, 4)
    d.recorded = {"joint_positions": q}
    path = d.save(tmp_path / "h.npz")
    with np.load(path, allow_pickle=False) as z:
        assert set(z.files) == {"Up", "Yp", "Uf", "Yf", "meta", "recorded_joint_positions"}
    e = HankelData.load(path)
    np.testing.assert_array_equal(e.recorded["joint_positions"], q)
    assert e.with_window(np.ones((12, 2)), np.ones((12, 2))).recorded.keys() == {"joint_positions"}
    assert HankelData.load(_data().save(tmp_path / "plain.npz")).recorded == {}
    d.recorded = {"joint_positions": np.full((2, 4), np.nan)}
    bad = d.save(tmp_path / "bad.npz")
    with pytest.raises(ArtifactError, match="joint_positions is not a finite"):
        HankelData.load(bad)
