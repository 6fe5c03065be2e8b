"""`m545_sim`: the pymunk M545 (deepc_ros.sim.m545) as a ROS node, and the clock source.

Subscribes `joint_velocity_commands`; publishes `joint_states`, `shovel_position` (frame
`cabin`), `imu` and `/clock` once per simulated period (0.05 s), stamped with simulated time.
The node runs on wall time itself (it *is* the clock); other nodes use `use_sim_time:=true`.

lockstep:=true advances one period per received command (and, after `lockstep_timeout` wall
seconds without one, a period with zero command so nothing deadlocks): closed loops become
deterministic. lockstep:=false runs free at `real_time_factor` (0 = as fast as possible) and
applies the newest command at each period; the simulator's watchdog closes the valves when
commands stop. The state at t = 0 is published at start and again whenever a new subscriber
connects before the first step, so a controller can begin.
"""

from __future__ import annotations

import math
import sys

import numpy as np
import rclpy
from geometry_msgs.msg import PointStamped
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.event_handler import PublisherEventCallbacks
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import Imu, JointState
from std_srvs.srv import Trigger

from deepc_ros.core.channels import ACTIVE_JOINTS, JOINT_NAMES
from deepc_ros.nodes.common import (
    command_type,
    command_velocities,
    declare_all,
    help_rows,
    help_text,
    make_point,
    spin_until_stopped,
    stamp_from_seconds,
    start_process,
)
from deepc_ros.sim.m545 import M545Measurement, M545Params, M545Sim

NODE_NAME = "m545_sim"
_D = M545Params()
#: (name, default, description); a Parameter.Type default is a typed array, [] = unset.
PARAMETERS = (
    ("dof", _D.dof, "2 (boom, dipper; telescope and shovel frozen) or 4"),
    ("lockstep", False, "advance one period per received command"),
    ("lockstep_timeout", 1.0, "wall s without a command before a zero-command period"),
    ("real_time_factor", 1.0, "free-running speed: 1.0 wall clock, 0.0 max speed"),
    ("noise_eta", _D.noise_eta, "measurement noise eta of thesis eq. (5.9)"),
    ("seed", 0, "noise generator seed (same seed: same trajectory)"),
    ("telescope_stroke", _D.telescope_stroke, "frozen telescope stroke in 2-DOF [m]"),
    ("shovel_angle", _D.shovel_angle, "frozen shovel angle in 2-DOF [rad]"),
    ("initial_pose", Parameter.Type.DOUBLE_ARRAY,
     "joint positions at start/reset [rad, rad, m, rad]; [] = the nominal pose"),
    ("load_mass", _D.load_mass, "payload in the shovel [kg]"),
    ("dead_time_scale", 1.0, "factor on the default valve dead times (0: none)"),
    ("watchdog_timeout", _D.watchdog_timeout, "valves close after this [sim s]"),
    ("command_format", "joint_state", "joint_state or float64_multi_array"),
    ("frame_id", "cabin", "frame of shovel_position and imu"),
)  # fmt: skip


class M545SimNode(Node):
    """ROS wrapper of M545Sim: commands in, joint states / shovel point / IMU / clock out."""

    def __init__(self, **kwargs):
        super().__init__(NODE_NAME, **kwargs)
        declare_all(self, PARAMETERS)
        if self.get_parameter("use_sim_time").value:
            self.get_logger().warning("m545_sim is the clock source: ignoring use_sim_time:=true")
            self.set_parameters([Parameter("use_sim_time", value=False)])
        self.sim = M545Sim(self._sim_params(), seed=self.get_parameter("seed").value)
        self.lockstep = bool(self.get_parameter("lockstep").value)
        self.frame_id = self.get_parameter("frame_id").value
        rtf = self.get_parameter("real_time_factor").value
        timeout = self.get_parameter("lockstep_timeout").value
        if not (math.isfinite(rtf) and rtf >= 0):
            raise ValueError(f"parameter 'real_time_factor' must be >= 0, got {rtf}")
        if not (math.isfinite(timeout) and timeout > 0):
            raise ValueError(f"parameter 'lockstep_timeout' must be > 0 s, got {timeout}")
        msg_type = command_type(self.get_parameter("command_format").value)

        self._fresh = True  # nothing stepped since start/reset: re-publish t = 0 on new matches
        self._pubs = {}
        for key, msg_cls, topic in (
            ("joints", JointState, "joint_states"),
            ("point", PointStamped, "shovel_position"),
            ("imu", Imu, "imu"),
            ("clock", ClockMsg, "/clock"),
        ):
            events = PublisherEventCallbacks(matched=lambda info, k=key: self._on_matched(k, info))
            self._pubs[key] = self.create_publisher(msg_cls, topic, 10, event_callbacks=events)
        self.create_subscription(msg_type, "joint_velocity_commands", self._on_command, 10)
        self.create_service(Trigger, "~/reset", self._on_reset)

        self._pending = None  # newest command since the last free-running period
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        if self.lockstep:
            self._timer = self.create_timer(timeout, self._on_lockstep_timeout, clock=steady)
        else:
            period = self.sim.dt / rtf if rtf > 0 else 0.0
            self._timer = self.create_timer(period, self._on_free_tick, clock=steady)
        self.add_on_set_parameters_callback(self._refuse_changes)
        self.last = self.sim.reset()
        self.publish_state(self.last)
        p = self.sim.params
        self.get_logger().info(
            f"M545 {p.dof}-DOF, dt {self.sim.dt} s, "
            + ("lockstep" if self.lockstep else f"real-time factor {rtf:g}")
            + f", shovel at ({self.last.shovel_xz[0]:.2f}, {self.last.shovel_xz[1]:.2f}) m"
        )

    # -- parameters ----------------------------------------------------------------------------

    def _sim_params(self) -> M545Params:
        """M545Params from the node parameters (ValueError naming a bad one)."""
        get = self.get_parameter
        pose = list(get("initial_pose").value or []) or None
        scale = get("dead_time_scale").value
        if not (math.isfinite(scale) and scale >= 0):
            raise ValueError(f"parameter 'dead_time_scale' must be >= 0, got {scale}")
        d = M545Params()
        return M545Params(
            dof=get("dof").value,
            noise_eta=get("noise_eta").value,
            telescope_stroke=get("telescope_stroke").value,
            shovel_angle=get("shovel_angle").value,
            initial_pose=pose,
            load_mass=get("load_mass").value,
            watchdog_timeout=get("watchdog_timeout").value,
            dead_time_pos=tuple(scale * v for v in d.dead_time_pos),
            dead_time_neg=tuple(scale * v for v in d.dead_time_neg),
        )

    def _refuse_changes(self, params):
        """Parameters are read at start-up only."""
        return SetParametersResult(
            successful=False, reason="m545_sim parameters are read at start-up; restart the node"
        )

    # -- stepping and publishing ---------------------------------------------------------------

    def advance(self, cmd=None) -> M545Measurement:
        """Step one period with `cmd` ((4,) in JOINT_NAMES order; None = no new command) and
        publish the result. Public so tests and the demo can drive the loop themselves."""
        self.last = self.sim.step(cmd)
        self._fresh = False
        if self.lockstep:
            self._timer.reset()
        self.publish_state(self.last)
        return self.last

    def publish_state(self, meas: M545Measurement) -> None:
        """Publish joint states, shovel point and IMU, then /clock, all stamped meas.t."""
        for key in ("joints", "point", "imu", "clock"):
            self._publish(key, meas)

    def _publish(self, key: str, meas: M545Measurement) -> None:
        stamp = stamp_from_seconds(meas.t)
        if key == "joints":
            msg = self._joint_state_msg(meas, stamp)
        elif key == "point":
            msg = make_point(meas.shovel_xz, stamp, self.frame_id)
        elif key == "imu":
            msg = self._imu_msg(meas, stamp)
        else:
            msg = ClockMsg()
            msg.clock = stamp
        self._pubs[key].publish(msg)

    def _joint_state_msg(self, meas, stamp) -> JointState:
        msg = JointState()
        msg.header.stamp = stamp
        msg.name = list(JOINT_NAMES)
        msg.position = [float(v) for v in meas.joint_positions]
        msg.velocity = [float(v) for v in meas.joint_velocities]
        return msg

    def _imu_msg(self, meas, stamp) -> Imu:
        msg = Imu()
        msg.header.stamp = stamp
        msg.header.frame_id = self.frame_id
        half = 0.5 * meas.chassis_pitch  # rotation about the cabin y axis (REP-103)
        msg.orientation.y = math.sin(half)
        msg.orientation.w = math.cos(half)
        msg.angular_velocity.y = float(meas.chassis_pitch_rate)
        msg.linear_acceleration.x = float(meas.chassis_linear_acceleration[0])
        msg.linear_acceleration.z = float(meas.chassis_linear_acceleration[1])
        return msg

    # -- callbacks -----------------------------------------------------------------------------

    def _on_command(self, msg) -> None:
        try:
            cmd = command_velocities(msg, active=ACTIVE_JOINTS[self.sim.params.dof])
        except ValueError as err:
            self.get_logger().warning(
                f"rejected joint velocity command ({err}): using zero", throttle_duration_sec=5.0
            )
            cmd = np.zeros(len(JOINT_NAMES))
        if self.lockstep:
            self.advance(cmd)
        else:
            self._pending = cmd

    def _on_free_tick(self) -> None:
        cmd, self._pending = self._pending, None
        self.advance(cmd)

    def _on_lockstep_timeout(self) -> None:
        self.get_logger().warning(
            "no joint velocity command within lockstep_timeout: advancing with zero command",
            throttle_duration_sec=10.0,
        )
        self.advance(np.zeros(len(JOINT_NAMES)))

    def _on_matched(self, key: str, info) -> None:
        """A subscriber connected to topic `key`: before the first step, send it t = 0."""
        if self._fresh and info.current_count_change > 0:
            self._publish(key, self.last)

    def reset_sim(self) -> M545Measurement:
        """Back to the initial pose at t = 0 (noise generator restarted) and publish."""
        self.last = self.sim.reset()
        self._fresh = True
        self._pending = None
        if self.lockstep:
            self._timer.reset()
        self.publish_state(self.last)
        return self.last

    def _on_reset(self, request, response):
        meas = self.reset_sim()
        response.success = True
        response.message = (
            f"reset to t = 0, shovel at ({meas.shovel_xz[0]:.3f}, {meas.shovel_xz[1]:.3f}) m"
        )
        return response


def usage() -> str:
    """--help: the parameters with their descriptions and defaults."""
    return help_text(
        NODE_NAME,
        "The pymunk M545 as a ROS node and the clock source: joint_velocity_commands in; "
        "joint_states, shovel_position, imu and /clock out every simulated period.",
        help_rows(PARAMETERS),
        "example: m545_sim --ros-args --params-file config/sim.yaml -p lockstep:=true",
    )


def main(argv=None) -> int:
    """Entry point: spin the simulator node until SIGINT/SIGTERM (also when SIGINT was
    inherited ignored) or shutdown; exit 1 with one line on a bad parameter."""
    stop = start_process(argv, usage)
    if stop is None:  # --help
        return 0
    try:
        node = M545SimNode()
    except (ValueError, ParameterException) as err:
        print(f"{NODE_NAME}: {' '.join(str(err).split())}", file=sys.stderr)
        rclpy.try_shutdown()
        return 1
    try:
        spin_until_stopped(node, stop)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
