"""data_collector and excitation nodes: in-process with the simulator, and as processes
(kill -9, SIGTERM, bad output)."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rosbags.highlevel import AnyReader
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import SetBool

from deepc_ros.bagio import BagError
from deepc_ros.bagio.common import LOCK_NAME
from deepc_ros.bagio.read import bag_infos, read_series
from deepc_ros.bagio.repair import needs_recovery
from deepc_ros.core.channels import ACTIVE_JOINTS, JOINT_NAMES
from deepc_ros.core.excitation import DEFAULT_HALF_WIDTH
from deepc_ros.core.hankel import persistency_of_excitation
from deepc_ros.nodes.data_collector import DataCollector
from deepc_ros.tools.record_excitation import record_excitation

pytestmark = pytest.mark.ros


@pytest.fixture
def ctx(private_domain):
    """The test's context in the test's own domain: these tests kill nodes (conftest)."""
    context = Context()
    rclpy.init(context=context, domain_id=private_domain)
    yield context
    rclpy.try_shutdown(context=context)


def stop(proc) -> None:
    """SIGINT, then SIGKILL if it has not ended after 10 s."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()


def output_of(proc) -> tuple:
    """The process's (stdout, stderr) for a failure message; stopped first if still running,
    so a failing assertion never waits for a process that does not end."""
    stop(proc)
    return proc.communicate(timeout=10)


@pytest.fixture
def spawn(private_domain):
    """Start a process in the test's domain; any still running at the end is stopped."""
    procs = []
    env = {**os.environ, "ROS_DOMAIN_ID": str(private_domain)}

    def start(args):
        proc = subprocess.Popen(
            [sys.executable, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            env=env,
        )  # fmt: skip
        procs.append(proc)
        return proc

    yield start
    for proc in procs:
        stop(proc)
        proc.communicate(timeout=10)


class Talker(Node):
    """Joint states (positions = a counter) and Float64MultiArray commands at 20 Hz wall time."""

    def __init__(self, **kwargs):
        super().__init__("talker", **kwargs)
        self.js = self.create_publisher(JointState, "joint_states", 10)
        self.cmd = self.create_publisher(Float64MultiArray, "joint_velocity_commands", 10)
        self.k = 0
        self.sent = []  # (wall time, k)

    def publish(self):
        msg = JointState()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.name = list(JOINT_NAMES)
        msg.position = [float(self.k), 0.0, 0.0, 0.0]
        self.js.publish(msg)
        self.cmd.publish(Float64MultiArray(data=[0.1, -0.1]))
        self.sent.append((time.time(), self.k))
        self.k += 1


def spin_for(executor, seconds, publish=None, period=0.05):
    """Spin `seconds`, calling `publish()` every `period` s of wall time."""
    end = time.monotonic() + seconds
    next_pub = time.monotonic()
    while time.monotonic() < end:
        if publish is not None and time.monotonic() >= next_pub:
            publish()
            next_pub += period
        executor.spin_once(timeout_sec=0.005)


def test_records_raw_messages_and_pauses_on_request(ctx, tmp_path):
    talker = Talker(context=ctx)
    collector = DataCollector(
        context=ctx,
        parameter_overrides=[
            Parameter("output", value=str(tmp_path / "bag")),
            Parameter("discovery_period", value=0.1),
        ],
    )
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(talker)
    ex.add_node(collector)
    spin_for(ex, 0.5)  # discovery
    assert set(collector.subscribed) == {"/joint_states", "/joint_velocity_commands"}
    spin_for(ex, 1.0, talker.publish)
    client = talker.create_client(SetBool, "/data_collector/record")
    assert client.wait_for_service(timeout_sec=2.0)
    future = client.call_async(SetBool.Request(data=False))
    ex.spin_until_future_complete(future, timeout_sec=2.0)
    assert future.result().success
    paused_from = talker.k
    spin_for(ex, 0.5, talker.publish)
    future = client.call_async(SetBool.Request(data=True))
    ex.spin_until_future_complete(future, timeout_sec=2.0)
    resumed_at = talker.k
    spin_for(ex, 1.0, talker.publish)
    collector.close()
    bag = collector.path
    s = read_series([bag])
    k = s["joint_states"].column("boom")
    assert len(k) > 30 and not np.any((k > paused_from + 1) & (k < resumed_at - 1))
    assert np.median(np.diff(s["joint_states"].t)) == pytest.approx(0.05, abs=0.01)
    assert np.allclose(s["commands"].values[:, :2], [0.1, -0.1])
    with AnyReader([collector.path]) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
    assert types == {
        "/joint_states": "sensor_msgs/msg/JointState",
        "/joint_velocity_commands": "std_msgs/msg/Float64MultiArray",
    }
    with pytest.raises(BagError, match="exists already"):
        DataCollector(
            context=ctx, parameter_overrides=[Parameter("output", value=str(tmp_path / "bag"))]
        )
    for node in (talker, collector):
        node.destroy_node()


def collector_args(out, *extra):
    return ["-m", "deepc_ros.nodes.data_collector", "--ros-args",
            "-p", f"output:={out}", "-p", "discovery_period:=0.1", *extra]  # fmt: skip


def talk_until_recorded(ctx, proc, seconds):
    """Publish until the collector process subscribed, then `seconds` more; the talker."""
    talker = Talker(context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(talker)
    deadline = time.monotonic() + 15.0
    while talker.js.get_subscription_count() < 1:
        assert proc.poll() is None and time.monotonic() < deadline, output_of(proc)
        spin_for(ex, 0.05)
    spin_for(ex, seconds, talker.publish)
    return talker, ex


def test_kill_9_loses_at_most_one_second(ctx, tmp_path, spawn):
    bag = tmp_path / "bag"
    proc = spawn(collector_args(bag))
    talker, ex = talk_until_recorded(ctx, proc, 2.3)
    proc.kill()  # SIGKILL
    t_kill = time.time()
    proc.wait(timeout=5)
    spin_for(ex, 0.2, talker.publish)
    assert needs_recovery(bag)
    js = read_series([bag])["joint_states"]
    start = bag_infos([bag])[0].start_ns / 1e9
    lost = t_kill - (start + js.t[-1])
    print(f"kill -9: last {lost:.3f} s lost")
    assert 0.0 <= lost <= 1.0
    k = js.column("boom")
    assert np.array_equal(k, np.arange(k[0], k[-1] + 1))  # nothing missing before that
    assert not (bag / LOCK_NAME).exists()
    talker.destroy_node()


def test_sigterm_closes_the_bag_cleanly(ctx, tmp_path, spawn):
    bag = tmp_path / "bag"
    proc = spawn(collector_args(bag, "-p", "storage:=sqlite3"))
    talker, ex = talk_until_recorded(ctx, proc, 0.5)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=10) == 0
    assert (bag / "metadata.yaml").exists() and not needs_recovery(bag)
    assert not (bag / LOCK_NAME).exists()
    assert len(read_series([bag])["joint_states"]) >= 5
    talker.destroy_node()


@pytest.mark.parametrize("problem", ["exists", "unwritable", "storage"])
def test_bad_output_exits_with_one_line(tmp_path, spawn, problem):
    out = tmp_path / "bag"
    extra = []
    if problem == "exists":
        out.mkdir()
        word = "exists already"
    elif problem == "unwritable":
        out = "/sys/bag" if os.geteuid() == 0 else "/bag"
        word = f"cannot create bag '{out}'"
    else:
        extra = ["-p", "storage:=hdf5"]
        word = "parameter 'storage'"
    proc = spawn(collector_args(out, *extra))
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 1
    lines = [x for x in err.splitlines() if x.startswith("data_collector:")]
    assert len(lines) == 1 and word in lines[0], err
    assert "Traceback" not in err


def test_excitation_ring_out_of_reach_fails_before_anything_is_recorded(tmp_path):
    """pipeline.collect retries a ring out of reach with a smaller one at the same path: the
    failed attempt must leave no bag there (it did, and the retry failed on 'exists')."""
    out = tmp_path / "bag"
    with pytest.raises(ValueError, match="out of reach"):
        record_excitation(out, dof=4, duration=5.0, cover=((5.5, 0.5), 1.28))
    assert not out.exists()


@pytest.mark.parametrize("dof", [2, 4])
def test_simulated_excitation_bag(tmp_path, dof):
    """m545_sim + excitation + data_collector on sim time: the bag a user would record."""
    bag = record_excitation(tmp_path / "bag", dof=dof, duration=30.0, seed=dof)
    with AnyReader([bag]) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
        first = next(
            reader.deserialize(raw, c.msgtype)
            for c, _, raw in reader.messages()
            if c.topic == "/joint_states"
        )
    assert topics == {
        "/joint_states": "sensor_msgs/msg/JointState",
        "/shovel_position": "geometry_msgs/msg/PointStamped",
        "/imu": "sensor_msgs/msg/Imu",
        "/joint_velocity_commands": "sensor_msgs/msg/JointState",
    }
    assert tuple(first.name) == JOINT_NAMES
    s = read_series([bag], required=("joint_states", "shovel_position", "commands", "imu"))
    for role in ("joint_states", "shovel_position", "commands", "imu"):
        assert 1.0 / np.median(np.diff(s[role].t)) == pytest.approx(20.0, rel=0.01)
        assert s[role].t[-1] == pytest.approx(30.0, abs=0.3)
    active = [JOINT_NAMES.index(j) for j in ACTIVE_JOINTS[dof]]
    u = s["commands"].values[:, active]
    assert np.all(np.isfinite(u))
    order = 40 if dof == 2 else 50  # T_ini + N = 20 + 20 / 25 + 25
    pe = persistency_of_excitation(u, order)
    assert pe.is_pe, pe.describe()
    assert np.all(np.abs(np.diff(u, 2, axis=0)).max(axis=0) / 0.05**2 < 3.0)  # jerk
    q = s["joint_states"].values[:, active]
    half = np.array([DEFAULT_HALF_WIDTH[j] for j in ACTIVE_JOINTS[dof]])
    assert np.all(np.abs(q - q[0]) <= half + 0.02)  # box centred on the start pose
    assert np.all(q.max(axis=0) - q.min(axis=0) > 0.5 * half)  # and used


@pytest.mark.parametrize("end", ["finished", "sigterm"])
def test_excitation_process_ends_with_a_zero_command(ctx, spawn, end):
    """The excitation executable excites on joint-state feedback, then commands zero: at the
    end of its duration (exit 0 by itself) and when it is terminated."""
    args = ["-p", "duration:=3.0", "-p", "ramp:=0.5"]
    proc = spawn(["-m", "deepc_ros.nodes.excitation", "--ros-args", *args])
    plant = Node("plant", context=ctx)  # holds the arm still; records the commands
    pub = plant.create_publisher(JointState, "joint_states", 10)
    got = []
    plant.create_subscription(
        JointState, "joint_velocity_commands", lambda m: got.append(list(m.velocity)), 10
    )
    state = JointState(name=list(JOINT_NAMES), position=[0.75, 0.03, 0.8, 0.0])

    def talker():
        pub.publish(state)

    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(plant)
    deadline = time.monotonic() + 15.0
    while not got:
        assert proc.poll() is None and time.monotonic() < deadline, output_of(proc)
        spin_for(ex, 0.05, talker)
    if end == "sigterm":
        spin_for(ex, 1.5, talker)
        proc.send_signal(signal.SIGTERM)
    else:
        spin_for(ex, 3.5, talker)
    assert proc.wait(timeout=10) == 0, output_of(proc)
    spin_for(ex, 0.3)
    u = np.array(got)
    assert u.shape[1] == 2 and np.abs(u).max() > 0.005  # boom, dipper excited
    assert np.all(u[-1] == 0.0)
    plant.destroy_node()
