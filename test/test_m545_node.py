"""Launch-free tests of the m545_sim node: one process, one executor, simulated time."""

import math
import time

import numpy as np
import pytest
import rclpy
from geometry_msgs.msg import PointStamped
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import Imu, JointState
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger

from deepc_ros.core.channels import JOINT_NAMES
from deepc_ros.nodes import m545_sim
from deepc_ros.nodes.common import command_velocities, make_command
from deepc_ros.nodes.m545_sim import M545SimNode

pytestmark = pytest.mark.ros
DT = 0.05
TARGET = np.array([0.9, -0.2, 0.8, 0.0])  # boom / dipper goal of the test controller


@pytest.fixture
def ctx():
    context = rclpy.context.Context()
    rclpy.init(context=context)
    yield context
    rclpy.try_shutdown(context=context)


def seconds(stamp) -> float:
    return stamp.sec + 1e-9 * stamp.nanosec


class Peer(Node):
    """A controller stand-in on sim time: answers every new state with a command."""

    def __init__(self, context, fmt="joint_state", respond=True):
        super().__init__(
            "peer",
            context=context,
            parameter_overrides=[Parameter("use_sim_time", value=True)],
        )
        self.fmt = fmt
        self.respond = respond
        self.states, self.points, self.imus, self.clocks = [], [], [], []
        self.ticks = 0
        msg_type = JointState if fmt == "joint_state" else Float64MultiArray
        self.pub = self.create_publisher(msg_type, "joint_velocity_commands", 10)
        self.create_subscription(JointState, "joint_states", self._on_state, 10)
        self.create_subscription(PointStamped, "shovel_position", self.points.append, 10)
        self.create_subscription(Imu, "imu", self.imus.append, 10)
        self.create_subscription(ClockMsg, "/clock", self.clocks.append, 10)
        self.create_timer(DT, self._on_tick)  # 20 Hz of simulated time
        self.reset_client = self.create_client(Trigger, "/m545_sim/reset")

    def _on_tick(self):
        self.ticks += 1

    def command_for(self, q):
        return np.clip(0.8 * (TARGET - q), -0.3, 0.3)

    def _on_state(self, msg):
        if self.states and seconds(msg.header.stamp) <= seconds(self.states[-1].header.stamp):
            return  # a repeated t = 0 state: answered already
        self.states.append(msg)
        if self.respond:
            self.send(self.command_for(np.array(msg.position)))

    def send(self, values, names=JOINT_NAMES):
        stamp = self.get_clock().now().to_msg()
        self.pub.publish(make_command(names, values, stamp, self.fmt))


def spin_until(executor, done, timeout=15.0):
    end = time.monotonic() + timeout
    while not done() and time.monotonic() < end:
        executor.spin_once(timeout_sec=0.05)
    return done()


def make_pair(ctx, overrides, **peer_kwargs):
    sim = M545SimNode(
        context=ctx, parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()]
    )
    peer = Peer(ctx, **peer_kwargs)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(sim)
    executor.add_node(peer)
    return sim, peer, executor


def closed_loop(ctx, steps=40):
    """Lockstep closed loop; the received joint positions (steps+1, 4) and the peer."""
    params = {"lockstep": True, "lockstep_timeout": 10.0, "noise_eta": 0.01, "seed": 3}
    sim, peer, executor = make_pair(ctx, params)
    try:
        assert spin_until(executor, lambda: len(peer.states) > steps)
        peer.respond = False  # stop the loop, then let the last messages arrive
        spin_until(executor, lambda: False, timeout=0.3)
        q = np.array([s.position for s in peer.states[: steps + 1]])
        return q, peer, sim
    finally:
        executor.shutdown()
        sim.destroy_node()
        peer.destroy_node()


def test_lockstep_closed_loop_on_sim_time_is_reproducible(ctx):
    q, peer, sim = closed_loop(ctx)
    stamps = np.array([seconds(s.header.stamp) for s in peer.states])
    # starts at t = 0 and advances exactly one period per command: 20 Hz of simulated time
    assert stamps[0] == 0.0
    assert np.allclose(np.diff(stamps), DT, atol=1e-9)
    assert list(peer.states[0].name) == list(JOINT_NAMES)
    point_stamps = sorted({seconds(p.header.stamp) for p in peer.points})  # t = 0 may repeat
    assert np.allclose(point_stamps, stamps[: len(point_stamps)])
    assert len(point_stamps) >= len(stamps) - 1
    assert all(p.header.frame_id == "cabin" for p in peer.points)
    assert peer.imus[-1].linear_acceleration.z == pytest.approx(9.81, abs=0.5)
    # the peer's clock is the simulator's: its sim-time 20 Hz timer fired once per period
    assert seconds(peer.clocks[-1].clock) == pytest.approx(stamps[-1])
    assert abs(peer.ticks - (len(stamps) - 1)) <= 2
    # the closed loop moves the boom towards its target
    assert abs(q[-1, 0] - TARGET[0]) < abs(q[0, 0] - TARGET[0]) - 0.05
    # same parameters, same commands: bit-identical states (noise included)
    q2, _, _ = closed_loop(ctx)
    assert np.array_equal(q, q2)


def test_free_running_float64_commands_and_rejects(ctx):
    params = {
        "real_time_factor": 0.0,
        "command_format": "float64_multi_array",
        "dof": 4,
        "dead_time_scale": 0.0,
    }
    sim, peer, executor = make_pair(ctx, params, fmt="float64_multi_array", respond=False)
    try:
        # keep sending a boom command; the simulator runs as fast as it can
        def boom_moving():
            peer.send([0.3, 0.0, 0.0, 0.0])
            return bool(peer.states) and peer.states[-1].velocity[0] > 0.2

        assert spin_until(executor, boom_moving)
        stamps = [seconds(s.header.stamp) for s in peer.states]
        assert np.allclose(np.diff(stamps), DT, atol=1e-9)
        # a wrong-length command is rejected and treated as zero
        sim._on_command(Float64MultiArray(data=[0.3, 0.1]))
        sim.advance(sim._pending)
        assert np.array_equal(sim.sim.command, np.zeros(4))
        nan = Float64MultiArray(data=[math.nan, 0.0, 0.0, 0.0])
        sim._on_command(nan)
        assert np.array_equal(sim._pending, np.zeros(4))
    finally:
        executor.shutdown()
        sim.destroy_node()
        peer.destroy_node()


def test_unknown_joint_lockstep_timeout_and_reset(ctx):
    params = {"lockstep": True, "lockstep_timeout": 0.1}
    sim, peer, executor = make_pair(ctx, params, respond=False)
    try:
        # no commands at all: the timeout advances with zero command, nothing deadlocks
        assert spin_until(executor, lambda: len(peer.states) >= 4)
        assert seconds(peer.states[-1].header.stamp) >= 3 * DT - 1e-9
        # a command naming an unknown joint advances one period with zero command
        t = sim.advance(np.array([0.3, 0.0, 0.0, 0.0])).t
        assert np.array_equal(sim.sim.command, [0.3, 0.0, 0.0, 0.0])
        sim._on_command(JointState(name=["bucket"], velocity=[0.5]))
        assert sim.last.t == pytest.approx(t + DT)
        assert np.array_equal(sim.sim.command, np.zeros(4))
        # reset service: back to t = 0 at the initial pose
        q0 = np.array(peer.states[0].position)
        assert peer.reset_client.wait_for_service(timeout_sec=5.0)
        future = peer.reset_client.call_async(Trigger.Request())
        assert spin_until(executor, future.done)
        assert future.result().success
        assert sim.last.t == 0.0
        assert sim.last.joint_positions == pytest.approx(q0)
    finally:
        executor.shutdown()
        sim.destroy_node()
        peer.destroy_node()


def test_bad_parameter_gives_one_line_and_nonzero_exit(capsys):
    code = m545_sim.main(["m545_sim", "--ros-args", "-p", "dof:=3"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1
    assert len(err) == 1 and "dof" in err[0] and "Traceback" not in err[0]


def test_command_velocities_by_name_and_order():
    msg = JointState(name=["dipper", "boom"], velocity=[0.2, -0.1])
    assert command_velocities(msg) == pytest.approx([-0.1, 0.2, 0.0, 0.0])
    with pytest.raises(ValueError, match="unknown joint 'bucket'"):
        command_velocities(JointState(name=["bucket"], velocity=[0.1]))
    with pytest.raises(ValueError, match="non-finite"):
        command_velocities(JointState(name=["boom"], velocity=[math.inf]))
    assert command_velocities(Float64MultiArray(data=[1.0, 2.0, 3.0, 4.0])) == pytest.approx(
        [1, 2, 3, 4]
    )
    with pytest.raises(ValueError, match="3 values, expected 4"):
        command_velocities(Float64MultiArray(data=[1.0, 2.0, 3.0]))


def test_float64_multi_array_with_one_value_per_active_joint():
    """ros2_control style: a 2-DOF consumer sends [boom, dipper] only; others stay closed."""
    import numpy as np
    from std_msgs.msg import Float64MultiArray

    from deepc_ros.nodes.common import command_velocities

    msg = Float64MultiArray()
    msg.data = [0.1, -0.2]
    np.testing.assert_array_equal(
        command_velocities(msg, active=("boom", "dipper")), [0.1, -0.2, 0.0, 0.0]
    )
    with pytest.raises(ValueError, match="expected 4 or 2"):
        msg.data = [0.1, 0.2, 0.3]
        command_velocities(msg, active=("boom", "dipper"))
