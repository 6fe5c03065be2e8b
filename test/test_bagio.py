"""Bag recording, crash recovery and reading (deepc_ros.bagio); no ROS needed."""

import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import Reader

from deepc_ros.bagio import BagError
from deepc_ros.bagio.__main__ import main
from deepc_ros.bagio.common import LOCK_NAME, typestore
from deepc_ros.bagio.read import bag_infos, read_bags, read_series
from deepc_ros.bagio.record import BagRecorder
from deepc_ros.bagio.repair import needs_recovery, recover_bag
from deepc_ros.core.channels import JOINT_NAMES

TS = typestore()
T0 = 1_000_000_000_000  # bag time of the first message [ns]
PERIOD = 50_000_000  # 20 Hz


def _header(k):
    stamp = TS.types["builtin_interfaces/msg/Time"](sec=k // 20, nanosec=(k % 20) * PERIOD)
    return TS.types["std_msgs/msg/Header"](stamp=stamp, frame_id="cabin")


def joint_state(k, names=("shovel", "boom", "dipper", "telescope"), velocity=None):
    """JointState with positions boom = k/100, dipper 1, telescope 2, shovel 3 (any order)."""
    pos = {"boom": k / 100, "dipper": 1.0, "telescope": 2.0, "shovel": 3.0}
    msg = TS.types["sensor_msgs/msg/JointState"](
        header=_header(k),
        name=list(names),
        position=np.array([pos[n] for n in names]),
        velocity=np.array(velocity if velocity is not None else np.zeros(len(names)), float),
        effort=np.zeros(0),
    )
    return TS.serialize_cdr(msg, "sensor_msgs/msg/JointState")


def point(k):
    p = TS.types["geometry_msgs/msg/Point"](x=5.0 + k / 100, y=0.0, z=0.5)
    msg = TS.types["geometry_msgs/msg/PointStamped"](header=_header(k), point=p)
    return TS.serialize_cdr(msg, "geometry_msgs/msg/PointStamped")


def array(values):
    layout = TS.types["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)
    msg = TS.types["std_msgs/msg/Float64MultiArray"](layout=layout, data=np.array(values, float))
    return TS.serialize_cdr(msg, "std_msgs/msg/Float64MultiArray")


def imu(pitch):
    t = TS.types
    msg = t["sensor_msgs/msg/Imu"](
        header=_header(0),
        orientation=t["geometry_msgs/msg/Quaternion"](
            x=0.0, y=np.sin(pitch / 2), z=0.0, w=np.cos(pitch / 2)
        ),
        orientation_covariance=np.zeros(9),
        angular_velocity=t["geometry_msgs/msg/Vector3"](x=0.0, y=0.1, z=0.0),
        angular_velocity_covariance=np.zeros(9),
        linear_acceleration=t["geometry_msgs/msg/Vector3"](x=0.2, y=0.0, z=9.81),
        linear_acceleration_covariance=np.zeros(9),
    )
    return TS.serialize_cdr(msg, "sensor_msgs/msg/Imu")


def record(path, n=100, **kwargs):
    rec = BagRecorder(path, **kwargs)
    rec.open()
    rec.add_topic("/joint_states", "sensor_msgs/msg/JointState")
    rec.add_topic("/shovel_position", "geometry_msgs/msg/PointStamped")
    for k in range(n):
        rec.write("/joint_states", T0 + k * PERIOD, joint_state(k))
        rec.write("/shovel_position", T0 + k * PERIOD + 1000, point(k))
    rec.close()
    return rec


def test_recorded_bag_is_a_standard_rosbag2(tmp_path):
    rec = record(tmp_path / "bag", n=50)
    assert rec.path == tmp_path / "bag"
    assert not (rec.path / LOCK_NAME).exists()
    with AnyReader([rec.path]) as reader:
        assert {c.topic for c in reader.connections} == {"/joint_states", "/shovel_position"}
        assert reader.message_count == 100
        stamps = [ts for c, ts, _ in reader.messages() if c.topic == "/joint_states"]
        msgs = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages()]
    assert stamps == [T0 + k * PERIOD for k in range(50)]
    assert msgs[2].name == ["shovel", "boom", "dipper", "telescope"]
    meta = (rec.path / "metadata.yaml").read_text()
    assert "version: 9" in meta and "storage_identifier: mcap" in meta
    assert not needs_recovery(rec.path)


def test_read_series_roles_names_and_time(tmp_path):
    rec = BagRecorder(tmp_path / "bag")
    rec.open()
    for topic, typ in [
        ("/joint_states", "sensor_msgs/msg/JointState"),
        ("/joint_velocity_commands", "sensor_msgs/msg/JointState"),
        ("/imu", "sensor_msgs/msg/Imu"),
        ("/reference_point", "geometry_msgs/msg/PointStamped"),
    ]:
        rec.add_topic(topic, typ)
    for k in range(10):
        ts = T0 + k * PERIOD
        rec.write("/joint_states", ts, joint_state(k))
        cmd = joint_state(k, names=("dipper", "boom"), velocity=[-0.2, 0.1])
        rec.write("/joint_velocity_commands", ts, cmd)
        rec.write("/imu", ts, imu(0.01 * k))
        rec.write("/reference_point", ts, point(k))
    rec.close()
    s = read_series([rec.path], required=("joint_states", "commands"))
    assert set(s) == {"joint_states", "commands", "imu", "reference_point"}
    js = s["joint_states"]
    assert js.names == JOINT_NAMES and js.values.shape == (10, 4)
    assert np.allclose(js.values[:, 0], np.arange(10) / 100)  # boom, reordered by name
    assert np.allclose(js.values[:, 1:], [1.0, 2.0, 3.0])
    assert np.allclose(js.t, np.arange(10) * 0.05)  # seconds from the bag start
    assert js.bag == str(rec.path)
    cmd = s["commands"]
    assert np.allclose(cmd.values[:, :2], [0.1, -0.2]) and np.all(np.isnan(cmd.values[:, 2:]))
    assert s["imu"].names == ("pitch", "pitch_rate", "ax", "az")
    assert np.allclose(s["imu"].column("pitch"), 0.01 * np.arange(10))
    assert np.allclose(s["imu"].values[0, 1:], [0.1, 0.2, 9.81])
    assert s["reference_point"].names == ("x", "z")
    assert np.allclose(s["reference_point"].values[:, 1], 0.5)
    with pytest.raises(BagError, match="shovel_position"):
        read_series([rec.path], required=("shovel_position",))


def test_float64_multi_array_commands_in_joint_order(tmp_path):
    rec = BagRecorder(tmp_path / "bag")
    rec.open()
    rec.add_topic("/joint_velocity_commands", "std_msgs/msg/Float64MultiArray")
    rec.write("/joint_velocity_commands", T0, array([0.1, 0.2]))
    rec.close()
    cmd = read_series([rec.path])["commands"]
    assert np.allclose(cmd.values[0, :2], [0.1, 0.2]) and np.all(np.isnan(cmd.values[0, 2:]))
    cmd = read_series([rec.path], command_joints=("dipper", "shovel"))["commands"]
    assert cmd.values[0, 1] == 0.1 and cmd.values[0, 3] == 0.2


KILLED = textwrap.dedent(
    """
    import os, sys
    sys.path.insert(0, {test_dir!r})
    from test_bagio import joint_state, T0, PERIOD
    from deepc_ros.bagio.record import BagRecorder
    rec = BagRecorder(sys.argv[1], storage=sys.argv[2], flush_period=0.5,
                      split_duration=float(sys.argv[3]))
    rec.open()
    rec.add_topic('/joint_states', 'sensor_msgs/msg/JointState')
    for k in range(1000):
        rec.write('/joint_states', T0 + k * PERIOD, joint_state(k))
        if k == 300:
            print(k, flush=True)
            os.kill(os.getpid(), 9)
    """
)


def kill_during_recording(path, storage="mcap", split=0.0):
    """Record in a subprocess that kill -9s itself after message 300 (t = 15 s)."""
    code = KILLED.format(test_dir=str(Path(__file__).parent))
    proc = subprocess.run(
        [sys.executable, "-c", code, str(path), storage, str(split)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == -9, proc.stderr
    return 300 * PERIOD / 1e9  # bag time of the last written message, from the start


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_kill_9_loses_at_most_one_flush_period(tmp_path, storage):
    bag = tmp_path / "bag"
    t_last = kill_during_recording(bag, storage)
    assert needs_recovery(bag)
    assert (bag / LOCK_NAME).exists()  # left behind, but no longer locked
    js = read_series([bag])["joint_states"]  # recovers automatically
    assert t_last - js.t[-1] <= 0.5 + 1e-9
    assert np.allclose(np.diff(js.t), 0.05)  # nothing missing before that
    assert np.allclose(js.values[:, 0], np.arange(len(js)) / 100)
    assert not needs_recovery(bag) and not (bag / LOCK_NAME).exists()
    assert recover_bag(bag) == []  # idempotent
    with Reader(bag) as reader:  # the plain rosbag2 reader too
        assert reader.message_count == len(js)


def test_recovered_mcap_file_is_valid_on_its_own(tmp_path):
    """The repaired .mcap (summary, chunk indexes, footer) opens without metadata.yaml."""
    bag = tmp_path / "bag"
    kill_during_recording(bag)
    recover_bag(bag)
    with Reader(bag / "bag.mcap") as reader:
        n = sum(1 for _ in reader.messages())
        assert n == reader.message_count > 280
    data = (bag / "bag.mcap").read_bytes()
    assert data.endswith(b"\x89MCAP0\r\n") and data.startswith(b"\x89MCAP0\r\n")


def test_split_parts_are_read_as_one_series(tmp_path):
    bag = tmp_path / "bag"
    t_last = kill_during_recording(bag, split=4.0)
    parts = sorted(p.name for p in bag.iterdir() if p.is_dir())
    assert parts == [f"bag_{i:04d}" for i in range(4)]
    js = read_series([bag])["joint_states"]
    assert len(js.bags) == 4 and np.allclose(js.bag_start, [0.0, 4.0, 8.0, 12.0])
    assert np.allclose(np.diff(js.t), 0.05) and t_last - js.t[-1] <= 0.5 + 1e-9
    win = js.window(1.0, 2.0, bag=2)
    assert len(win) == 20 and np.allclose(win.t - 8.0, 1.0 + 0.05 * np.arange(20))
    with pytest.raises(ValueError, match="spans 4 bags"):
        _ = js.bag


def test_separate_sim_runs_are_concatenated_not_interleaved(tmp_path):
    """Two bags on clocks that both start near 0: the second follows the first."""
    a, b = record(tmp_path / "a", n=40), record(tmp_path / "b", n=20)
    js = read_series([a.path, b.path])["joint_states"]
    assert np.all(np.diff(js.t) > 0)
    assert list(np.bincount(js.bag_index)) == [40, 20]
    infos = bag_infos([a.path, b.path])
    assert infos[1].offset > infos[0].duration


def test_live_recording_is_not_touched(tmp_path):
    rec = BagRecorder(tmp_path / "bag")
    rec.open()
    rec.add_topic("/joint_states", "sensor_msgs/msg/JointState")
    rec.write("/joint_states", T0, joint_state(0))
    rec.flush()
    with pytest.raises(BagError, match="still being recorded"):
        recover_bag(rec.path)
    with pytest.raises(BagError, match="still being recorded"):
        read_series([rec.path])
    rec.close()
    assert len(read_series([rec.path])["joint_states"]) == 1


def test_existing_output_is_refused_unless_append_suffix(tmp_path):
    record(tmp_path / "bag", n=1)
    with pytest.raises(BagError, match="exists already.*append_suffix"):
        BagRecorder(tmp_path / "bag").open()
    rec = record(tmp_path / "bag", n=1, append_suffix=True)
    assert rec.path == tmp_path / "bag_1"


def test_unwritable_or_missing_directory_is_a_clear_error(tmp_path):
    with pytest.raises(BagError, match="does not exist"):
        BagRecorder(tmp_path / "no" / "such" / "bag").open()
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o500)
    # root ignores permission bits; /sys refuses new entries even to root
    parent = Path("/sys") if subprocess.os.geteuid() == 0 else locked
    with pytest.raises(BagError, match=f"cannot create bag '{parent}/bag'"):
        BagRecorder(parent / "bag").open()


FULL = textwrap.dedent(
    """
    import resource, signal, sys
    sys.path.insert(0, {test_dir!r})
    from test_bagio import joint_state, T0, PERIOD
    from deepc_ros.bagio.record import BagRecorder, BagError
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    rec = BagRecorder(sys.argv[1], flush_period=0.5, compress=False)
    rec.open()
    rec.add_topic('/joint_states', 'sensor_msgs/msg/JointState')
    resource.setrlimit(resource.RLIMIT_FSIZE, (40000, 40000))  # the disk is full at 40 kB
    try:
        for k in range(100000):
            rec.write('/joint_states', T0 + k * PERIOD, joint_state(k))
    except BagError as err:
        print(err)
        sys.exit(3)
    """
)


def test_write_error_is_clear_and_the_data_stays_readable(tmp_path):
    bag = tmp_path / "bag"
    code = FULL.format(test_dir=str(Path(__file__).parent))
    proc = subprocess.run(
        [sys.executable, "-c", code, str(bag)], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 3, proc.stderr
    assert proc.stdout.startswith(f"cannot write bag '{bag}'") or proc.stdout.startswith(
        f"cannot flush bag '{bag}'"
    ), proc.stdout
    assert "File too large" in proc.stdout
    js = read_series([bag])["joint_states"]
    assert len(js) > 50 and np.allclose(np.diff(js.t), 0.05)


def test_unreadable_input_gives_one_clear_error(tmp_path, capsys):
    with pytest.raises(BagError, match="does not exist"):
        read_series([tmp_path / "nope"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(BagError, match="not a rosbag2 bag"):
        read_series([tmp_path / "empty"])
    rec = record(tmp_path / "bag", n=20)
    mcap = rec.path / "bag.mcap"
    data = bytearray(mcap.read_bytes())
    data[200:400] = b"\0" * 200  # corrupt the first chunk; footer intact
    mcap.write_bytes(bytes(data))
    with pytest.raises(BagError, match=f"cannot read bag '{rec.path}'"):
        read_series([rec.path])
    with pytest.raises(BagError, match="unknown role"):
        read_series([rec.path], topics={"joints": "x"})
    assert main(["recover", str(tmp_path / "nope")]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: bag")


def test_command_line_recover_and_info(tmp_path, capsys):
    bag = tmp_path / "bag"
    kill_during_recording(bag)
    assert main(["recover", str(bag)]) == 0
    assert "recovered 1 bag" in capsys.readouterr().out
    assert main(["info", str(bag)]) == 0
    out = capsys.readouterr().out
    assert "/joint_states" in out and "sensor_msgs/msg/JointState" in out


def test_python_dash_m_recover_repairs_a_killed_recording(tmp_path):
    """`python -m deepc_ros.bagio recover BAG` (the package's __main__) repairs the bag, says
    so, and a second run finds it complete; a missing bag is one line on stderr, exit 1."""
    bag = tmp_path / "bag"
    kill_during_recording(bag)
    assert needs_recovery(bag)

    def run(*args):
        cmd = [sys.executable, "-m", "deepc_ros.bagio", *map(str, args)]
        return subprocess.run(cmd, capture_output=True, text=True, timeout=60)

    first = run("recover", bag)
    assert first.returncode == 0, first.stderr
    assert first.stdout.strip() == f"{bag}: recovered 1 bag(s)"
    assert not needs_recovery(bag) and len(read_series([bag])["joint_states"]) > 280
    again = run("recover", bag)
    assert again.returncode == 0 and again.stdout.strip() == f"{bag}: complete"
    missing = run("recover", tmp_path / "nope")
    assert missing.returncode == 1 and missing.stderr.count("\n") == 1
    assert "does not exist" in missing.stderr and "Traceback" not in missing.stderr


def test_read_bags_reads_each_bag_on_its_own_and_names_a_bad_one(tmp_path):
    a, b = record(tmp_path / "a", n=40), record(tmp_path / "b", n=20)
    per_bag = read_bags([a.path, b.path])
    assert [len(s["joint_states"]) for s in per_bag] == [40, 20]
    assert per_bag[1]["joint_states"].bag == str(b.path) and per_bag[1]["joint_states"].t[0] == 0
    with pytest.raises(BagError, match=f"cannot read bag {tmp_path / 'nope'}: .*does not exist"):
        read_bags([a.path, tmp_path / "nope"])
