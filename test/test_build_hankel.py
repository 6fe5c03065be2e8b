"""build_hankel and core.artifact: resampling to the control grid, the artifact, PE refusal, bad
input, window choice, the defaults, the coverage verdict.

Bags are written here with rosbags (MCAP, format 9) from a small kinematic arm: joint velocity
commands -> first-order valve lag -> joint angles -> shovel point. The sample bags in bags/ are
used too when present.
"""

import hashlib
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from deepc_ros.bagio.read import read_bags
from deepc_ros.core import artifact as art
from deepc_ros.core.channels import JOINT_NAMES
from deepc_ros.core.deepc import DeePC, DeePCConfig
from deepc_ros.core.hankel import HankelData
from deepc_ros.core.kinematics import (
    forward_kinematics,
    inverse_kinematics_2dof,
    jacobian,
    nominal_pose,
)
from deepc_ros.core.reference import CircleReference
from deepc_ros.core.resample import (
    ResampleError,
    Series,
    Window,
    align_window,
    check_span,
    control_grid,
    hold,
    interpolate,
    parse_window,
    sample_channels,
    smooth_zero_phase,
)
from deepc_ros.tools import build_hankel as bh

DT = 0.05
REPO = Path(__file__).resolve().parents[1]
TS = get_typestore(Stores.ROS2_JAZZY)
_T = TS.types


# --- synthetic recordings ------------------------------------------------------------------
def _smooth_noise(rng, k, m, cutoff_hz=0.4, scale=0.12):
    """Low-pass filtered white noise: smooth, and persistently exciting of any order."""
    a = math.exp(-2 * math.pi * cutoff_hz * DT)
    w = rng.normal(0, 1, (k, m))
    for _ in range(2):  # second order
        out = np.empty_like(w)
        acc = np.zeros(m)
        for i in range(k):
            acc = a * acc + (1 - a) * w[i]
            out[i] = acc
        w = out
    return scale * w / w.std(axis=0)


def _arm(cmd, q0):
    """Joint angles (k, 4) and shovel point (k, 2) of a toy arm driven by velocity commands."""
    q, qd = np.array(q0, dtype=float), np.zeros(4)
    qs, xz = [], []
    for c in cmd:
        qs.append(q.copy())
        a1, a2 = q[0], q[0] + q[1] - 1.2
        reach = 2.0 + 0.5 * q[2]
        a3 = a2 + q[3]
        xz.append(
            [
                1.0 + 2.85 * math.cos(a1) + reach * math.cos(a2) + 0.53 * math.cos(a3),
                0.5 + 2.85 * math.sin(a1) + reach * math.sin(a2) + 0.53 * math.sin(a3),
            ]
        )
        qd += DT / 0.3 * (c - qd)  # valve lag
        q = q + DT * qd
    return np.array(qs), np.array(xz)


def _stamp(ns):
    return _T["builtin_interfaces/msg/Time"](sec=int(ns // 10**9), nanosec=int(ns % 10**9))


def write_bag(path, cmd, q, xz, *, topics=("js", "sp", "cmd"), drop=None, jitter=0.002, seed=0):
    """A bag with joint_states, shovel_position and joint_velocity_commands at 20 Hz.

    `drop` (start, stop): no messages in that time range (a gap). Receive times have jitter;
    commands arrive 10 ms after the measurement of the same tick.
    """
    rng = np.random.default_rng(seed)
    k = len(cmd)
    t0 = 1_000_000_000_000
    w = Writer(Path(path), version=9, storage_plugin=StoragePlugin.MCAP)
    w.open()
    conns = {}
    if "js" in topics:
        conns["js"] = w.add_connection("/joint_states", "sensor_msgs/msg/JointState", typestore=TS)
    if "sp" in topics:
        conns["sp"] = w.add_connection(
            "/shovel_position", "geometry_msgs/msg/PointStamped", typestore=TS
        )
    if "cmd" in topics:
        conns["cmd"] = w.add_connection(
            "/joint_velocity_commands", "sensor_msgs/msg/JointState", typestore=TS
        )
    empty = np.array([], dtype=float)
    for i in range(k):
        t = i * DT
        if drop is not None and drop[0] <= t < drop[1]:
            continue
        ns = t0 + int(round((t + rng.uniform(0, jitter)) * 1e9))
        header = _T["std_msgs/msg/Header"](stamp=_stamp(ns), frame_id="cabin")
        if "js" in conns:
            msg = _T["sensor_msgs/msg/JointState"](
                header=header,
                name=list(JOINT_NAMES),
                position=q[i].astype(float),
                velocity=empty,
                effort=empty,
            )
            w.write(conns["js"], ns, TS.serialize_cdr(msg, msg.__msgtype__))
        if "sp" in conns:
            pt = _T["geometry_msgs/msg/Point"](x=float(xz[i, 0]), y=0.0, z=float(xz[i, 1]))
            msg = _T["geometry_msgs/msg/PointStamped"](header=header, point=pt)
            w.write(conns["sp"], ns + 1000, TS.serialize_cdr(msg, msg.__msgtype__))
        if "cmd" in conns:
            msg = _T["sensor_msgs/msg/JointState"](
                header=header,
                name=list(JOINT_NAMES),
                position=empty,
                velocity=cmd[i].astype(float),
                effort=empty,
            )
            w.write(conns["cmd"], ns + 10_000_000, TS.serialize_cdr(msg, msg.__msgtype__))
    w.close()
    return Path(path)


def _recording(seconds, dof=2, seed=0, q0=(0.5, -0.3, 0.5, 0.0), constant=False):
    rng = np.random.default_rng(seed)
    k = int(round(seconds / DT))
    cmd = np.zeros((k, 4))
    joints = 2 if dof == 2 else 4
    cmd[:, :joints] = 0.3 if constant else _smooth_noise(rng, k, joints)
    if constant:
        cmd[:, 1] = -0.2
    q, xz = _arm(cmd, q0)
    return cmd, q, xz


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    """Bags shared by the tests of this module (written once, ~1 s)."""
    root = tmp_path_factory.mktemp("bags")
    rec = _recording(30.0, seed=1)
    out = {"rec": rec}
    out["good"] = write_bag(root / "good", *rec)
    out["four"] = write_bag(root / "four", *_recording(30.0, dof=4, seed=2))
    out["constant"] = write_bag(root / "constant", *_recording(12.0, constant=True))
    out["no_shovel"] = write_bag(root / "no_shovel", *_recording(12.0), topics=("js", "cmd"))
    out["gap"] = write_bag(root / "gap", *_recording(20.0), drop=(10.0, 10.5))
    # Same kind of motion at another operating point (about 1.5 m lower and closer).
    out["far"] = write_bag(root / "far", *_recording(30.0, seed=3, q0=(-0.1, 0.6, 0.5, 0.0)))
    return out


#: The sizes most tests here were written for (the builder's defaults before they became the
#: real-time controller's T_ini 10).
SIZES = {"t_ini": 20, "n": 20}


def _build(bags, out=None, report_dir=None, **settings):
    """Read `bags` and build as BuildConfig(**SIZES, **settings) says; write `out` if given."""
    bags = [str(b) for b in bags]
    res = art.build_result(read_bags(bags), bags, art.BuildConfig(**{**SIZES, **settings}))
    res.write(out, report_dir)
    return res.data


def _run(argv, capsys):
    rc = bh.main([str(a) for a in argv])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def _assert_one_line_error(rc, err, *needles):
    assert rc != 0
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    for n in needles:
        assert n in lines[0], lines[0]


# --- resampling ----------------------------------------------------------------------------
def test_parse_window_forms():
    assert parse_window("10:40") == Window(10.0, 40.0, None)
    assert parse_window("1@2.5:7") == Window(2.5, 7.0, 1)
    assert parse_window("5:") == Window(5.0, None, None)
    assert parse_window(":8") == Window(None, 8.0, None)
    assert parse_window("1@2.5:7").label() == "1@2.5:7"
    for bad in ("10", "a:b", "5:3", "1:2:3", "-1:4"):
        with pytest.raises(ValueError):
            parse_window(bad)


def test_grid_hold_and_interpolation():
    grid = control_grid(1.0, 2.0, DT)
    assert grid.size == 20 and grid[0] == 1.0 and grid[-1] == pytest.approx(1.95)
    t = np.arange(0.0, 3.0, DT) + 0.01  # commands 10 ms after each tick
    k = np.arange(t.size, dtype=float)
    held = hold(t, k, grid)[:, 0]
    # At tick 1.0 the latest command is the one received at 0.96 (index 19).
    assert np.array_equal(held, np.arange(19, 39, dtype=float))
    exact = hold(np.array([0.0, 1.0]), np.array([1.0, 2.0]), np.array([0.999, 1.0]))
    assert exact[:, 0].tolist() == [1.0, 2.0]  # a sample exactly at a tick counts
    tm = np.sort(np.random.default_rng(0).uniform(0, 3, 200))
    y = interpolate(tm, np.column_stack([2 * tm + 1, -tm]), grid)
    assert np.allclose(y, np.column_stack([2 * grid + 1, -grid]))


def test_command_pairing_is_causal_for_real_and_simulated_time_stamps():
    """u_k is the command answering measurement k, stamped at t_k (sim) or a bit later (real)."""
    from types import SimpleNamespace

    ticks = DT * np.arange(100)
    cmd = np.arange(100, dtype=float)[:, None]
    grid = control_grid(1.0, 3.0, DT)
    for latency in (0.0, 0.004, 0.02):
        s = {"commands": SimpleNamespace(t=ticks + latency, names=("boom",), values=cmd)}
        u = sample_channels(s, ("boom",), "input", grid, DT)
        assert np.array_equal(u[:, 0], np.arange(20, 60, dtype=float)), latency


def test_gaps_and_ranges_are_errors_naming_the_time():
    t = np.concatenate([np.arange(0, 5, DT), np.arange(5.4, 10, DT)])
    grid = control_grid(1.0, 9.0, DT)
    with pytest.raises(ResampleError, match=r"gap of 0\.45 s at t = 4\.95 s"):
        check_span(t, grid, DT, "joint_states")
    check_span(t, control_grid(5.5, 9.9, DT), DT, "joint_states")  # after the gap: fine
    with pytest.raises(ResampleError, match="beyond the data"):
        check_span(t, control_grid(8.0, 12.0, DT), DT, "joint_states")
    with pytest.raises(ResampleError, match="before the data"):
        check_span(t + 3.0, control_grid(1.0, 5.0, DT), DT, "joint_states")
    # One lost message is bridged, two in a row are a gap.
    ticks = np.arange(0, 5, DT)
    check_span(np.delete(ticks, 40), control_grid(0.0, 4.9, DT), DT, "x")
    with pytest.raises(ResampleError, match=r"gap of 0\.15 s at t = 1\.95 s"):
        check_span(np.delete(ticks, [40, 41]), control_grid(0.0, 4.9, DT), DT, "x")
    # Jitter up to half a period is no gap.
    jit = np.arange(0, 5, DT) + np.random.default_rng(1).uniform(0, 0.02, 100)
    check_span(np.sort(jit), control_grid(0.0, 4.9, DT), DT, "x")


def test_align_window_channels_and_missing(bags):
    from deepc_ros.bagio.read import read_series

    series = read_series([bags["good"]])
    cmd, q, xz = bags["rec"]
    t, u, y = align_window(series, 2.0, 8.0, DT, ("boom", "dipper"), ("x", "z", "boom"))
    assert u.shape == (120, 2) and y.shape == (120, 3)
    # Tick k (bag start = first message = tick 0 + jitter): the command sent 10 ms after
    # measurement k is the one in effect during period k, and the model used it for y_{k+1}.
    k0 = 40
    assert np.allclose(u, cmd[k0 : k0 + 120, :2])
    assert np.allclose(y[:, :2], xz[k0 : k0 + 120], atol=2e-3)
    assert np.allclose(y[:, 2], q[k0 : k0 + 120, 0], atol=2e-3)
    with pytest.raises(ValueError, match="unknown output 'y'"):
        align_window(series, 2.0, 8.0, DT, ("boom",), ("y",))
    no_shovel = read_series([bags["no_shovel"]])
    with pytest.raises(ResampleError, match="missing topic"):
        align_window(no_shovel, 2.0, 8.0, DT, ("boom",), ("x",))


# --- the artifact --------------------------------------------------------------------------
def test_build_2dof_artifact_loads_and_feeds_deepc(bags, tmp_path, capsys):
    out = tmp_path / "h.npz"
    rc, stdout, err = _run(
        [
            bags["good"],
            "--out",
            out,
            "--window",
            "1:13",
            "--window",
            "15:27",
            "--ref-center",
            4.0,
            -1.0,
            "--ref-radius",
            0.4,
            "--t-ini",
            20,
        ],
        capsys,
    )
    assert rc == 0, err
    assert "hr_y" in stdout and "PE rank 80/80" in stdout
    data = HankelData.load(out)
    assert data.t_ini == data.n == 20 and data.dt == DT
    assert data.input_names == ("boom", "dipper") and data.output_names == ("x", "z")
    assert data.window_lengths == (240, 240) and data.columns == 2 * (240 - 39)
    meta = data.meta
    assert meta["sources"] == [str(bags["good"])]
    assert [(w["start"], w["stop"], w["samples"]) for w in meta["windows"]] == [
        (1.0, 13.0, 240),
        (15.0, 27.0, 240),
    ]
    assert meta["pe"]["is_pe"] and meta["pe"]["rank"] == meta["pe"]["rows"] == 80
    assert meta["hr_y"] == pytest.approx(402 / 80)
    assert meta["input_units"] == ["rad/s", "rad/s"] and meta["output_units"] == ["m", "m"]
    for k in ("coverage", "smoothness", "recognition", "overall"):
        assert 0.0 <= meta["fitness"][k] <= 1.0
    assert meta["reference"]["type"] == "circle"
    # The data matrices hold the recorded trajectories: column 0 of Up is the first 20 commands.
    cmd = bags["rec"][0]
    assert np.allclose(data.Up[:, 0], cmd[20:40, :2].reshape(-1))
    # DeePC on the artifact: predict a recorded future from its own past.
    # (Unregularised, sigma = 0: the recorded future is a feasible prediction.)
    cfg = DeePCConfig(t_ini=20, n=20, dt=DT, Q=1.0, R=0.1)
    ctrl = DeePC(data, cfg)
    j = 150
    u_ini = data.Up[:, j].reshape(20, 2)
    y_ini = data.Yp[:, j].reshape(20, 2)
    r = data.Yf[:, j].reshape(20, 2)
    sol = ctrl.solve(u_ini, y_ini, r)
    assert sol.status in ("solved", "solved_inaccurate")
    assert np.max(np.abs(sol.y - r)) < 0.01


def test_build_4dof_and_joint_outputs_via_python_api(bags, tmp_path):
    data = _build(
        [bags["four"]],
        tmp_path / "four.npz",
        windows=["0.5:29.5"],
        inputs=JOINT_NAMES,
        outputs=("x", "z", "boom", "dipper"),
    )
    assert data.m == 4 and data.p == 4 and data.pe().is_pe
    loaded = HankelData.load(tmp_path / "four.npz")
    assert loaded.output_names == ("x", "z", "boom", "dipper")
    assert loaded.meta["fitness"]["coverage"] is None  # no reference given
    assert loaded.meta["fitness"]["smoothness"] > 0.5
    # out=None builds without writing.
    mem = _build([bags["four"]], None, inputs=JOINT_NAMES, outputs=("x", "z"), windows=[":"])
    (whole,) = mem.meta["windows"]  # --window ':' : all of the bag
    assert whole["start"] < 0.05 and whole["stop"] > 29.9 and whole["samples"] >= 597


def test_zero_phase_smoothing_denoises_without_delay_and_not_across_gaps():
    """The (5.9)-style noise on a slow sine is cut by more than 3x, the sine is not shifted in
    time (a causal filter would lag it), and a gap splits the recording into pieces that
    are filtered on their own (a step across the gap is not smeared)."""
    rng = np.random.default_rng(0)
    t = np.arange(0.0, 60.0, DT)
    clean = 5.5 + 0.5 * np.sin(2 * np.pi * t / 20.0)
    noisy = clean + 0.11 * np.sign(rng.standard_normal(t.size))
    out = smooth_zero_phase(t, noisy[:, None], 0.7)[:, 0]
    assert np.sqrt(np.mean((out - clean) ** 2)) < np.sqrt(np.mean((noisy - clean) ** 2)) / 3
    # zero phase: away from the recording's ends (3 s) the clean sine passes unchanged; a
    # causal 0.7 Hz filter of the same order lags it by ~6 samples, a 0.05 m error here
    passed = smooth_zero_phase(t, clean[:, None], 0.7)[:, 0]
    assert np.abs(passed - clean)[60:-60].max() < 1e-3
    tg = np.r_[np.arange(0.0, 10.0, DT), np.arange(20.0, 30.0, DT)]
    step = np.r_[np.zeros(200), np.ones(200)]
    sm = smooth_zero_phase(tg, step[:, None], 0.7)[:, 0]
    np.testing.assert_allclose(sm, step, atol=1e-9)
    with pytest.raises(ResampleError, match="Nyquist"):
        smooth_zero_phase(t, noisy[:, None], 15.0)


def test_smooth_outputs_changes_the_outputs_only_and_is_recorded(bags):
    raw = _build([bags["good"]], None, windows=["2:12"])
    sm = _build([bags["good"]], None, windows=["2:12"], smooth_outputs_hz=1.0)
    np.testing.assert_array_equal(sm.Up, raw.Up)
    np.testing.assert_array_equal(sm.Uf, raw.Uf)
    assert not np.array_equal(sm.Yp, raw.Yp)
    assert np.abs(sm.Yp - raw.Yp).max() < 0.05  # a smooth noise-free arm barely changes
    assert sm.meta["smooth_outputs_hz"] == 1.0 and raw.meta["smooth_outputs_hz"] is None


def test_windows_across_bags_and_whole_bags(bags, tmp_path):
    good, far = bags["good"], bags["far"]
    per_bag = _build([good, far], None, windows=["0@2:12", "1@5:15"])
    assert [w["bag"] for w in per_bag.meta["windows"]] == [str(good), str(far)]
    every = _build([good, far], None, windows=["2:12"])
    assert every.window_lengths == (200, 200)
    with pytest.raises(art.BuildError, match="no bag 2"):
        _build([good, far], None, windows=["2@2:12"])


def test_report_has_markdown_and_plots(bags, tmp_path):
    report = tmp_path / "report"
    _build(
        [bags["good"]],
        tmp_path / "h.npz",
        windows=["1:20"],
        report_dir=report,
        reference=CircleReference([4.0, -1.0], 0.4, 10.0),
    )
    md = (report / "report.md").read_text()
    assert "hr_y" in md and "coverage" in md and "recognition" in md and "rank 80/80" in md
    for png in ("timeseries", "coverage", "singular_values", "fitness"):
        f = report / f"{png}.png"
        assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and f.stat().st_size > 5000
        assert f"({png}.png)" in md


def test_reference_path_files(tmp_path, bags):
    csv_file = tmp_path / "ref.csv"
    csv_file.write_text("t,x,z\n0,4.0,-1.0\n2,4.0,-0.5\n4,4.5,-0.5\n")
    path = art.load_path_file(csv_file)
    assert np.allclose(path.points([1.0, 3.0]), [[4.0, -0.75], [4.25, -0.5]])
    yml = tmp_path / "ref.yaml"
    poses = [
        {
            "header": {"stamp": {"sec": 100 + i, "nanosec": 0}, "frame_id": "cabin"},
            "pose": {
                "position": {"x": 4.0 + 0.1 * i, "y": 0.0, "z": -1.0},
                "orientation": {"x": 0, "y": 0, "z": 0, "w": 1},
            },
        }
        for i in range(5)
    ]
    # As `ros2 topic echo --once /reference` prints it: one YAML document, then '---'.
    yml.write_text(json.dumps({"header": {"frame_id": "cabin"}, "poses": poses}) + "\n---\n")
    ypath = art.load_path_file(yml)
    assert np.allclose(ypath.times, [0, 1, 2, 3, 4]) and np.allclose(ypath.pts[-1], [4.4, -1.0])
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n1,2\n")
    with pytest.raises(art.BuildError, match="x and z"):
        art.load_path_file(bad)
    data = _build([bags["good"]], None, windows=["1:20"], reference=path)
    assert data.meta["reference"]["type"] == "path" and data.meta["fitness"]["recognition"] >= 0


# --- refusals and bad input: one line, non-zero exit ----------------------------------------
def test_constant_input_is_not_pe_unless_allowed(bags, tmp_path, capsys):
    out = tmp_path / "c.npz"
    rc, _, err = _run([bags["constant"], "--out", out], capsys)
    _assert_one_line_error(rc, err, "NOT persistently exciting", "--allow-not-pe")
    assert not out.exists()
    rc, stdout, err = _run([bags["constant"], "--out", out, "--allow-not-pe"], capsys)
    assert rc == 0, err
    meta = HankelData.load(out).meta
    assert meta["pe"]["is_pe"] is False and meta["pe"]["allowed_not_pe"] is True
    assert "NOT persistently exciting" in stdout


@pytest.mark.parametrize(
    "case, extra, needles",
    [
        ("missing_topic", [], ["missing topic 'shovel_position'", "x, z"]),
        ("beyond", ["--window", "5:45"], ["window 5:45: beyond the data", "ends at 29.9"]),
        ("few", ["--window", "2:3.5"], ["30 samples", "T_ini + N = 40"]),
        ("gap", ["--window", "2:18"], ["gap of", "t = 9.9"]),
        ("unknown_channel", ["--outputs", "x,y"], ["unknown output 'y'"]),
        ("nonexistent", [], ["cannot read bag", "does not exist"]),
        ("garbage", [], ["cannot read bag"]),
        ("auto_no_ref", ["--auto-windows", "1"], ["needs a reference"]),
        (
            "both_window_modes",
            [
                "--auto-windows",
                "1",
                "--window",
                "1:5",
                "--ref-center",
                "4",
                "-1",
                "--ref-radius",
                "0.5",
            ],
            ["either --window"],
        ),
        ("half_circle", ["--ref-center", "4", "-1"], ["--ref-radius"]),
        ("smooth_above_nyquist", ["--smooth-outputs", "15"], ["--smooth-outputs", "Nyquist"]),
    ],
)
def test_bad_input_gives_one_line(case, extra, needles, bags, tmp_path, capsys):
    bag = {
        "missing_topic": bags["no_shovel"],
        "beyond": bags["good"],
        "few": bags["good"],
        "gap": bags["gap"],
        "unknown_channel": bags["good"],
        "nonexistent": tmp_path / "nope",
        "auto_no_ref": bags["good"],
        "both_window_modes": bags["good"],
        "half_circle": bags["good"],
        "smooth_above_nyquist": bags["good"],
    }.get(case)
    if case == "garbage":
        bag = tmp_path / "garbage"
        bag.mkdir()
        (bag / "garbage.mcap").write_bytes(b"not an mcap file at all" * 10)
        (bag / "metadata.yaml").write_text("rosbag2_bagfile_information: [oops\n")
    if case == "few":
        extra = extra + ["--t-ini", "20", "--n", "20"]
    out = tmp_path / "x.npz"
    rc, _, err = _run([bag, "--out", out, *extra], capsys)
    _assert_one_line_error(rc, err, *needles)
    assert not out.exists()


def test_usage_errors_are_one_line(capsys, bags, tmp_path):
    for argv in (
        [bags["good"], "--out", tmp_path / "a.npz", "--window", "abc"],
        [bags["good"], "--out", tmp_path / "a.npz", "--t-ini", "0"],
        [bags["good"]],
    ):
        with pytest.raises(SystemExit) as exc:
            bh.main([str(a) for a in argv])
        assert exc.value.code == 2
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and "error" in err


def test_console_script_exit_code_and_stderr(bags, tmp_path):
    exe = Path(sys.executable).with_name("build_hankel")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "deepc_ros.tools.build_hankel"]
    res = subprocess.run(
        [*cmd, str(bags["good"]), "--out", str(tmp_path / "a.npz"), "--window", "5:45"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 1
    assert res.stderr.count("\n") == 1 and "beyond the data" in res.stderr
    assert "Traceback" not in res.stderr


# --- automatic window selection -----------------------------------------------------------
def test_auto_windows_pick_the_covering_window(bags, tmp_path, capsys):
    # The reference lies where the "good" recording moved; the "far" one moved elsewhere.
    xz = bags["rec"][2]
    center = xz[100:400].mean(axis=0)
    out = tmp_path / "auto.npz"
    rc, _, err = _run(
        [
            bags["far"],
            bags["good"],
            "--out",
            out,
            "--auto-windows",
            "1",
            "--ref-center",
            *center,
            "--ref-radius",
            0.3,
            "--no-progress",
            "--t-ini",
            20,
        ],
        capsys,
    )
    assert rc == 0, err
    meta = HankelData.load(out).meta
    assert meta["window_selection"]["mode"] == "auto"
    assert meta["window_selection"]["candidates"] > 10
    (win,) = meta["windows"]
    assert win["bag"] == str(bags["good"])
    # Sized for hr_y = 2.5: 200 columns + L - 1 samples.
    assert win["samples"] == 239 and meta["hr_y"] == pytest.approx(2.5)
    # The same pick as scoring both bags' best windows by hand.
    far_only = _build(
        [bags["far"]], None, auto_windows=1, reference=CircleReference(center, 0.3, 10.0)
    )
    assert far_only.meta["fitness"]["coverage"] < meta["fitness"]["coverage"]


def test_auto_windows_several_do_not_overlap(bags):
    data = _build(
        [bags["good"]],
        None,
        auto_windows=3,
        reference=CircleReference(bags["rec"][2][100:400].mean(axis=0), 0.3, 10.0),
    )
    wins = sorted((w["start"], w["stop"]) for w in data.meta["windows"])
    assert len(wins) == 3
    assert all(a[1] <= b[0] + 1e-9 for a, b in zip(wins[:-1], wins[1:], strict=True))
    assert data.hr_y == pytest.approx(2.5, abs=0.05)
    with pytest.raises(art.BuildError, match="non-overlapping"):
        _build(
            [bags["constant"]],
            None,
            auto_windows=2,
            reference=CircleReference([4.0, -1.0], 0.3, 10.0),
            allow_not_pe=True,
        )


# --- the sample bags of the repository (bags/, recorded from the simulator) ----------------
def _predict(data, u, y):
    """Fundamental-lemma prediction errors on a recorded trajectory: max |y_f - Yf g| per start.

    g solves [Up; Yp; Uf] g = [u_ini; y_ini; u_f] in least squares; this is DeePC's predictor
    without regularisation, so it checks that inputs and outputs are paired causally.
    """
    t, L = data.t_ini, data.t_ini + data.n
    pinv = np.linalg.pinv(np.vstack([data.Up, data.Yp, data.Uf]), rcond=1e-8)
    errs = []
    for k in range(0, len(u) - L, 10):
        b = np.concatenate([u[k : k + t].ravel(), y[k : k + t].ravel(), u[k + t : k + L].ravel()])
        g = pinv @ b
        errs.append(np.abs((data.Yf @ g).reshape(data.n, -1) - y[k + t : k + L]).max())
    return np.array(errs)


@pytest.mark.parametrize("name, moving", [("m545_2dof", 2), ("m545_4dof", 4)])
def test_sample_bags_build_and_predict_held_out_data(name, moving, tmp_path):
    from deepc_ros.bagio.read import read_series

    bag = REPO / "bags" / name
    series = read_series([bag])
    cmds = series["commands"]
    inputs = [
        n
        for n in JOINT_NAMES
        if np.all(np.isfinite(cmds.column(n))) and np.std(cmds.column(n)) > 1e-6
    ]
    assert len(inputs) == moving
    whole = _build([bag], None, inputs=inputs, outputs=("x", "z"), windows=[":"])
    assert whole.pe().is_pe and whole.meta["windows"][0]["samples"] > 1100  # all ~60 s
    out = tmp_path / "s.npz"
    _build([bag], out, inputs=inputs, outputs=("x", "z"), windows=["5:35"])
    loaded = HankelData.load(out)
    assert loaded.pe().is_pe and loaded.m == moving and loaded.columns == 600 - 39
    DeePC(loaded, DeePCConfig(t_ini=20, n=20, dt=DT, Q=1.0, R=0.1))  # accepted as it is
    # The data predict a later stretch of the recording they do not contain (1 s ahead).
    _, u, y = align_window(series, 38.0, 58.0, DT, inputs, ("x", "z"))
    errs = _predict(loaded, u, y)
    assert np.median(errs) < 0.05 and np.max(errs) < 0.15


# --- core.artifact: the same artifacts as before the move, from series without a bag ------
def _digest(data):
    h = hashlib.sha256()
    for k in ("Up", "Yp", "Uf", "Yf"):
        h.update(np.ascontiguousarray(getattr(data, k), dtype="<f8").tobytes())
    return h.hexdigest()[:32]


#: Hankel matrices (sha256 of Up, Yp, Uf, Yf) and windows that build_hankel and the pipeline
#: wrote from bags/m545_2dof before the builder moved into core.artifact (commit d96dea9).
BEFORE = {
    "manual": ("5c52fc841d9d9fe95216aad5f3b07d6a", [(5.0, 35.0)]),
    "auto2": ("6dcbef6b83c2bebba2cf09797727817b", [(29.0, 34.2), (48.0, 53.2)]),
    "pipeline": ("38ec0f1abbe069722311849b3dfa8d32", [(47.0, 55.95)]),
    "pipeline_noisy": ("4359b8ea0fe78cafbb9f99e8906decb8", [(45.0, 56.95)]),
}


@pytest.mark.parametrize("case", list(BEFORE))
def test_artifacts_are_bit_identical_to_before_the_move(case, tmp_path, capsys):
    """Fixed command lines, and the pipeline's window count chosen by held-out prediction
    error (raw and smoothed outputs), give the very matrices the old code wrote."""
    bag = REPO / "bags" / "m545_2dof"
    circle = ["--ref-center", 5.5, 0.5, "--ref-radius", 0.5, "--ref-period", 20]
    out = tmp_path / "h.npz"
    if case == "manual":
        rc, _, err = _run([bag, "--out", out, "--window", "5:35", "--t-ini", 20], capsys)
    elif case == "auto2":
        rc, _, err = _run(
            [bag, "--out", out, "--auto-windows", 2, *circle, "--no-progress"], capsys
        )
    else:  # what pipeline.build asks for: T_ini 10 (20 with noise), 1 or 2 windows
        ref = CircleReference((5.5, 0.5), 0.5, 20.0, lead_in=3.0)
        noisy = case == "pipeline_noisy"
        cfg = art.BuildConfig(
            t_ini=20 if noisy else 10,
            reference=ref,
            auto_windows=(1, 2),
            smooth_outputs_hz=0.7 if noisy else None,
        )
        art.build_result(read_bags([bag]), [bag], cfg).write(out)
        rc, err = 0, ""
    assert rc == 0, err
    data = HankelData.load(out)
    digest, windows = BEFORE[case]
    assert [(w["start"], w["stop"]) for w in data.meta["windows"]] == windows
    assert _digest(data) == digest


def test_series_without_a_bag_build_like_the_bag(bags):
    """ROS-free code builds from core.resample.Series made of arrays: the same artifact as
    from the bag those arrays were read from."""
    (read,) = read_bags([bags["good"]])
    free = {
        role: Series(role, s.names, s.t, s.values, msgtype=s.msgtype) for role, s in read.items()
    }
    assert free["commands"].topic == "joint_velocity_commands" and free["commands"].bag == ""
    cfg = art.BuildConfig(windows=("2:20",), **SIZES)
    a = art.build([read], ["rec"], cfg)
    b = art.build([free], ["rec"], cfg)
    for k in ("Up", "Yp", "Uf", "Yf"):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
    assert a.meta["windows"] == b.meta["windows"]


def test_build_config_one_line_errors_and_defaults():
    cfg = art.BuildConfig()
    assert (cfg.t_ini, cfg.n, cfg.dt, cfg.hr_y) == (10, 20, 0.05, 2.5)
    assert cfg.windows is None and cfg.window_counts() == art.DEFAULT_AUTO_WINDOWS
    assert art.BuildConfig(windows=[":"]).windows == (Window(),)
    assert art.BuildConfig(auto_windows=(3,)).auto_windows == 3
    for kwargs, needle in (
        ({"auto_windows": 0}, "--auto-windows must be >= 1"),
        ({"auto_windows": 1, "windows": ["1:5"]}, "either --window"),
        ({"windows": ["abc"]}, "not START:STOP"),
        ({"t_ini": 0}, "--t-ini and --n"),
        ({"outputs": ("x", "x")}, "twice"),
        ({"inputs": ("arm",)}, "unknown input 'arm'"),
    ):
        with pytest.raises(art.BuildError, match=needle):
            art.BuildConfig(**kwargs)


def test_window_count_chosen_by_held_out_error_on_the_built_data(monkeypatch):
    """With candidate counts every count is built and scored on the series the artifact is
    built from (smoothed when smoothing); the lowest held-out error wins, recorded in meta."""
    bag = REPO / "bags" / "m545_2dof"
    (raw,) = read_bags([bag])
    seen = []
    orig = art.held_out_error

    def spy(data, series_list, sources):
        seen.append((data.meta["window_selection"]["k"], series_list[0]))
        return orig(data, series_list, sources)

    monkeypatch.setattr(art, "held_out_error", spy)
    cfg = art.BuildConfig(
        auto_windows=(1, 2),
        reference=CircleReference((5.5, 0.5), 0.5, 20.0),
        smooth_outputs_hz=0.7,
    )
    data = art.build([raw], [bag], cfg)
    assert [k for k, _ in seen] == [1, 2]
    scored = seen[0][1]["shovel_position"].values
    assert not np.allclose(scored, raw["shovel_position"].values)  # the smoothed outputs
    counts = data.meta["window_selection"]["counts"]
    errors = {c["k"]: c["held_out_error"] for c in counts}
    assert data.meta["window_selection"]["k"] == min(errors, key=errors.get)
    assert len(data.meta["windows"]) == data.meta["window_selection"]["k"]


# --- the defaults size the artifact for the real-time controller ---------------------------
def test_defaults_choose_windows_for_hr_y_and_say_so(tmp_path, capsys):
    """No --window: T_ini 10 / N 20 and windows for hr_y 2.5 (not the whole bag), chosen by
    the recording's own path without a reference and by fitness for one with it."""
    bag = REPO / "bags" / "m545_2dof"
    out = tmp_path / "a.npz"
    rc, stdout, err = _run([bag, "--out", out, "--no-progress"], capsys)
    assert rc == 0 and err == "", err
    data = HankelData.load(out)
    assert (data.t_ini, data.n) == (10, 20) and 2.0 <= data.hr_y <= 3.0
    assert data.meta["window_selection"]["target"] == "recording"
    assert "hr_y 2.50" in stdout and "sized for hr_y 2.5" in stdout
    assert "the recording's own path" in stdout and "predicted the rest of the recording" in stdout
    rc, stdout, err = _run(
        [bag, "--out", out, "--ref-center", 5.5, 0.5, "--ref-radius", 0.5, "--no-progress"],
        capsys,
    )
    assert rc == 0 and "chosen by fitness for the reference" in stdout
    assert 2.0 <= HankelData.load(out).hr_y <= 3.0


def test_whole_bag_warns_when_too_large_for_the_controller(tmp_path, capsys):
    bag = REPO / "bags" / "m545_2dof"
    out = tmp_path / "a.npz"
    rc, stdout, err = _run([bag, "--out", out, "--window", ":"], capsys)
    assert rc == 0 and out.exists()
    (line,) = err.strip().splitlines()
    assert line.startswith("build_hankel: warning: hr_y") and "above 4" in line
    assert HankelData.load(out).hr_y > art.REALTIME_HR_Y and "as given" in stdout
    rc, _, err = _run([bag, "--out", out, "--window", "5:20"], capsys)  # hr_y 4.5 at T_ini 10
    assert rc == 0 and "above 4" in err
    rc, _, err = _run([bag, "--out", out, "--window", "5:15"], capsys)
    assert rc == 0 and err == ""


# --- the coverage verdict --------------------------------------------------------------------
CENTER, RADIUS = (5.5, 0.5), 0.5


def _postures(keep=lambda x, z: True, shovel=0.0):
    """Joint positions (k, 4) of a 2-DOF arm whose shovel visited a 4 cm grid of points of
    the annulus 0.3-0.7 m about CENTER (where `keep`), telescope 0.8 m."""
    xs, zs = np.meshgrid(np.arange(4.7, 6.31, 0.04), np.arange(-0.3, 1.31, 0.04))
    out = []
    for x, z in zip(xs.ravel(), zs.ravel(), strict=True):
        if 0.3 <= math.hypot(x - CENTER[0], z - CENTER[1]) <= 0.7 and keep(x, z):
            q = inverse_kinematics_2dof(x, z, 0.8, shovel)
            out.append((q[0], q[1], 0.8, shovel))
    return np.array(out)


def test_coverage_of_a_reference_inside_the_data():
    ref = CircleReference(CENTER, RADIUS, 20.0)
    v = art.coverage_of(ref, _postures())
    assert v.shovel == 1.0 and v.joint == 1.0 and v.both == 1.0 and v.ok
    assert v.uncovered is None and v.unreachable == 0 and v.warning() is None
    assert v.points == 400 and v.frozen == (0.8, 0.0) and "ok" in v.describe()
    assert jacobian(nominal_pose()).shape == (2, 4)


def test_coverage_of_a_circle_half_outside_the_data():
    """Data only left of the centre: half the circle is covered, and the uncovered stretch is
    the right half as one piece (it wraps around the circle's start at phase 0)."""
    ref = CircleReference(CENTER, RADIUS, 20.0)
    v = art.coverage_of(ref, _postures(keep=lambda x, z: x <= CENTER[0] - 0.2))
    assert 0.4 < v.shovel < 0.6 and abs(v.joint - v.shovel) < 0.05 and not v.ok
    u = v.uncovered
    assert 9.0 < u["duration_s"] < 12.0 and u["start_s"] > 10.0  # the run wraps past t = 20 s
    assert u["from"][0] > CENTER[0] - 0.1 and u["to"][0] > CENTER[0] - 0.1
    text = v.warning()
    assert "only" in text and "longest uncovered stretch" in text and "\n" not in text


def test_joint_space_sees_a_shovel_frozen_elsewhere():
    """Data along the circle at shovel 0 rad, tracking with the shovel frozen at -0.5 rad
    (thesis Fig. 6.5): every point was visited (shovel space), but with other boom and dipper
    angles than tracking needs there (joint space)."""
    ref = CircleReference(CENTER, RADIUS, 20.0)
    q = _postures(keep=lambda x, z: abs(math.hypot(x - CENTER[0], z - CENTER[1]) - 0.5) < 0.1)
    same = art.coverage_of(ref, q)
    other = art.coverage_of(ref, q, frozen=(0.8, -0.5))
    assert same.ok and same.joint == 1.0 and other.shovel == 1.0
    assert other.joint < 0.6 and not other.ok and "joint space" in other.warning()


def test_build_stores_the_verdict_and_the_recorded_postures(tmp_path, capsys):
    """With a reference: the verdict in the meta, one warning line below the threshold (with
    what the whole recording covers), the windows' joint positions in the .npz; an artifact
    without them (as before) still loads and has no verdict."""
    bag = REPO / "bags" / "m545_2dof"
    out = tmp_path / "a.npz"
    circle = ["--ref-center", 5.5, 0.5, "--ref-radius", 0.8, "--ref-period", 20]
    rc, stdout, err = _run([bag, "--out", out, *circle, "--no-progress"], capsys)
    assert rc == 0
    data = HankelData.load(out)
    cov = data.meta["coverage"]
    assert cov["ok"] is False and 0 < cov["both"] < art.COVERAGE_THRESHOLD
    assert cov["recording"]["both"] > cov["both"]
    (line,) = err.strip().splitlines()
    assert "warning: only" in line and "the whole recording covers" in line
    assert "reference coverage" in stdout
    q = data.recorded["joint_positions"]
    assert q.shape == (sum(data.window_lengths), 4) and data.recorded["shovel_xz"].shape[1] == 2
    np.testing.assert_allclose(forward_kinematics(q), data.recorded["shovel_xz"], atol=1e-3)
    again = art.coverage_for(data, CircleReference((5.5, 0.5), 0.8, 20.0))
    assert again.both == pytest.approx(cov["both"])
    # an artifact written without the recorded arrays
    old = tmp_path / "old.npz"
    with np.load(out) as z:
        np.savez(old, **{k: z[k] for k in ("Up", "Yp", "Uf", "Yf", "meta")})
    loaded = HankelData.load(old)
    assert loaded.recorded == {} and art.coverage_for(loaded, again) is None
    np.testing.assert_array_equal(loaded.Up, data.Up)
