"""`excitation` node: smooth persistently exciting joint velocity commands for data collection.

Thin wrapper of `deepc_ros.core.excitation.Excitation`: it starts on the first `joint_states`
(the box is centred on that pose unless configured), publishes one command per period on
`joint_velocity_commands` in the controller's format (JointState by name or Float64MultiArray in
`joints` order), and commands zero when the signal is over, when joint states go stale and on
shutdown. With `publish_on: joint_states` it answers every joint state instead of running a
timer (for a simulator in lockstep, which only advances when it receives a command).
"""

from __future__ import annotations

import math
import sys

import numpy as np
import rclpy
from geometry_msgs.msg import PointStamped
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState

from deepc_ros.core.channels import JOINT_NAMES, joint_indices
from deepc_ros.core.excitation import Excitation, ExcitationConfig
from deepc_ros.nodes.common import (
    COMMAND_FORMATS,
    command_qos,
    command_type,
    declare_all,
    flush,
    help_rows,
    help_text,
    joint_state_positions,
    make_command,
    point_xz,
    sensor_qos,
    spin_until_stopped,
    start_process,
)

NODE_NAME = "excitation"
PUBLISH_ON = ("timer", "joint_states")
_DOUBLE_ARRAY = Parameter.Type.DOUBLE_ARRAY
#: (name, default, description); a Parameter.Type default is a typed array, [] = unset.
PARAMETERS = (
    ("joints", ["boom", "dipper"], "joints to excite, in command order (others are not sent)"),
    ("command_format", "joint_state", "joint_state (names + velocities) or float64_multi_array"),
    ("rate", 20.0, "commands per second (publish_on: timer), on ROS time"),
    ("publish_on", "timer", "timer, or joint_states: one command per joint state (lockstep sim)"),
    ("duration", 60.0, "length of the excitation (s), ramps and final zero tail included"),
    ("ramp", 3.0, "ramp in and ramp out (s)"),
    ("seed", 0, "random seed: same seed, same signal"),
    ("amplitude", _DOUBLE_ARRAY, "velocity amplitude per joint (rad/s, m/s); unset: defaults"),
    ("f_min", 0.05, "lowest excitation frequency (Hz)"),
    ("f_max", 0.5, "highest excitation frequency (Hz); the valves' bandwidth is about 0.5 Hz"),
    ("n_sines", 2, "frequency-modulated sines per joint"),
    ("chirp_share", 0.35, "fraction of the amplitude in the band-wide chirp"),
    ("chirp_period", 24.0, "seconds per chirp sweep f_min -> f_max -> f_min"),
    ("noise", 0.05, "marginal noise std as a fraction of the amplitude"),
    ("noise_cutoff", 2.0, "low-pass corner of the marginal noise (Hz)"),
    ("offset_gain", 0.3, "pull (1/s) towards the slowly moving target position"),
    ("offset_segment", [6.0, 14.0], "duration range (s) of one move of the target position"),
    ("coverage", 1.0, "fraction of the inner box the target positions visit"),
    ("box_center", _DOUBLE_ARRAY, "box centre per joint; unset: the pose at start"),
    ("box_half_width", _DOUBLE_ARRAY, "box half width per joint (rad, m); unset: defaults"),
    ("box_lower", _DOUBLE_ARRAY, "absolute lower box corner per joint (with box_upper)"),
    ("box_upper", _DOUBLE_ARRAY, "absolute upper box corner per joint (with box_lower)"),
    ("margin", 0.2, "guard band at each box edge as a fraction of the box width"),
    ("return_speed", 0.6, "velocity back into the box at its edge, fraction of the amplitude"),
    ("lookahead", 0.8, "seconds of commands still in flight (valve dead time)"),
    ("velocity_limit", _DOUBLE_ARRAY, "velocity limit per joint; unset: defaults"),
    ("smoothing_cutoff", 1.2, "corner (Hz) of the second-order smoothing of the command"),
    ("waypoints", _DOUBLE_ARRAY, "joint targets to visit in turn, rows of len(joints), flat"),
    ("region", _DOUBLE_ARRAY, "shovel region [x_min, x_max, z_min, z_max] (m) to stay in"),
    ("stale_timeout", 0.5, "joint states older than this (s) -> zero command"),
    ("exit_when_done", True, "main() returns once the excitation is over"),
    ("topics.joint_states", "joint_states", "joint angles in (sensor_msgs/JointState)"),
    ("topics.shovel_position", "shovel_position", "shovel point in (PointStamped), for region"),
    ("topics.commands", "joint_velocity_commands", "joint velocity commands out"),
)


class ExcitationNode(Node):
    """Publishes the excitation signal for the configured joints, then zero."""

    def __init__(self, node_name: str = NODE_NAME, **kwargs):
        super().__init__(node_name, **kwargs)
        declare_all(self, PARAMETERS)
        p = {name: self.get_parameter(name).value for name, _, _ in PARAMETERS}
        self.joints = tuple(p["joints"] or ())
        joint_indices(self.joints)  # ValueError naming an unknown joint
        if p["command_format"] not in COMMAND_FORMATS:
            raise ValueError(
                f"parameter 'command_format' is '{p['command_format']}' "
                f"(use one of {', '.join(COMMAND_FORMATS)})"
            )
        if p["publish_on"] not in PUBLISH_ON:
            raise ValueError(
                f"parameter 'publish_on' is '{p['publish_on']}' (use {' or '.join(PUBLISH_ON)})"
            )
        if not (p["rate"] > 0 and math.isfinite(p["rate"])):
            raise ValueError(f"parameter 'rate' must be > 0, got {p['rate']}")
        if not p["stale_timeout"] > 0:
            raise ValueError(f"parameter 'stale_timeout' must be > 0, got {p['stale_timeout']}")
        self.format = p["command_format"]
        self.stale_timeout = float(p["stale_timeout"])
        self.exit_when_done = bool(p["exit_when_done"])

        def opt(name):
            v = p[name]
            return None if v is None or len(v) == 0 else tuple(float(x) for x in v)

        region = opt("region")
        if region is not None and len(region) != 4:
            raise ValueError("parameter 'region' needs 4 values: x_min, x_max, z_min, z_max")
        segment = tuple(float(x) for x in p["offset_segment"])
        if len(segment) != 2:
            raise ValueError("parameter 'offset_segment' needs 2 values: min and max seconds")
        waypoints = opt("waypoints")
        if waypoints is not None:
            m = len(self.joints)
            if m == 0 or len(waypoints) % m:
                raise ValueError(f"parameter 'waypoints' needs a multiple of {m} values")
            waypoints = tuple(waypoints[i : i + m] for i in range(0, len(waypoints), m))
        if (opt("box_lower") is None) != (opt("box_upper") is None):
            raise ValueError("parameters 'box_lower' and 'box_upper' go together")
        try:
            self.config = ExcitationConfig(
                joints=self.joints,
                amplitude=opt("amplitude"),
                f_min=float(p["f_min"]),
                f_max=float(p["f_max"]),
                n_sines=int(p["n_sines"]),
                chirp_share=float(p["chirp_share"]),
                chirp_period=float(p["chirp_period"]),
                noise=float(p["noise"]),
                noise_cutoff=float(p["noise_cutoff"]),
                offset_gain=float(p["offset_gain"]),
                offset_segment=segment,
                coverage=float(p["coverage"]),
                duration=float(p["duration"]),
                ramp=float(p["ramp"]),
                dt=1.0 / float(p["rate"]),
                box_center=opt("box_center"),
                box_half_width=opt("box_half_width"),
                box_lower=opt("box_lower"),
                box_upper=opt("box_upper"),
                margin=float(p["margin"]),
                return_speed=float(p["return_speed"]),
                lookahead=float(p["lookahead"]),
                velocity_limit=opt("velocity_limit"),
                smoothing_cutoff=float(p["smoothing_cutoff"]),
                seed=int(p["seed"]),
                region=region,
                waypoints=waypoints,
            )
            self.excitation = Excitation(self.config)
        except ValueError as err:
            raise ValueError(f"excitation parameters: {err}") from None

        self._cmd_pub = self.create_publisher(
            command_type(self.format), p["topics.commands"], command_qos()
        )
        sub = self.create_subscription
        sub(JointState, p["topics.joint_states"], self._on_joints, sensor_qos())
        if region is not None:
            sub(PointStamped, p["topics.shovel_position"], self._on_point, sensor_qos())
        self._index = [JOINT_NAMES.index(n) for n in self.joints]
        self._q = None
        self._q_time = None
        self._xz = None
        self._t0 = None
        self._last_stamp = None
        self.done = False
        self.commands_sent = 0
        if p["publish_on"] == "timer":
            self._timer = self.create_timer(1.0 / float(p["rate"]), self._tick)
        else:
            self._timer = None
        self.get_logger().info(
            f"excitation of {', '.join(self.joints)} for {self.config.duration:.1f} s "
            f"(seed {self.config.seed}), waiting for joint states"
        )

    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _on_joints(self, msg: JointState) -> None:
        q = joint_state_positions(msg, JOINT_NAMES)[self._index]
        if not np.all(np.isfinite(q)):
            return
        if self._timer is not None:
            self._q, self._q_time = q, self._now()
            return
        # publish_on joint_states: answer each new joint state once, on its own stamp (the
        # simulator's time), so a repeated state never makes a lockstep loop run twice.
        stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        if self._last_stamp is not None and stamp <= self._last_stamp:
            return
        self._last_stamp = stamp
        self._q, self._q_time = q, stamp
        self._tick(now=stamp)

    def _on_point(self, msg: PointStamped) -> None:
        self._xz = point_xz(msg)

    def _tick(self, now: float | None = None) -> None:
        """One command: the signal while running, zero when stale or over."""
        if self.done:
            return
        now = self._now() if now is None else now
        if self._q is None:
            return  # nothing commanded before the first joint state
        if self._t0 is None:
            self._t0 = now
            self.excitation.start(self._q)
            lo, hi = self.excitation.lower, self.excitation.upper
            box = ", ".join(
                f"{n} [{a:.3f}, {b:.3f}]" for n, a, b in zip(self.joints, lo, hi, strict=True)
            )
            self.get_logger().info(f"excitation started; box {box}")
        t = now - self._t0
        if self.excitation.finished(t):
            self.publish_zero()
            self.done = True
            self.get_logger().info(f"excitation finished after {t:.1f} s")
            return
        if now - self._q_time > self.stale_timeout:
            self.publish_zero()
            self.excitation.hold()  # resume smoothly from zero once joint states are back
            return
        u = self.excitation.step(t, self._q, self._xz)
        self._publish(u)

    def _publish(self, u) -> None:
        self._cmd_pub.publish(
            make_command(self.joints, u, self.get_clock().now().to_msg(), self.format)
        )
        self.commands_sent += 1

    def publish_zero(self, wait: bool = False) -> None:
        """Zero velocity for every excited joint (end, stale input, shutdown); `wait` blocks
        until subscribers acknowledged it (before exiting)."""
        self._publish(np.zeros(len(self.joints)))
        if wait:
            flush(self._cmd_pub)


def usage() -> str:
    """--help: the parameters with their descriptions and defaults."""
    return help_text(
        NODE_NAME,
        "Smooth persistently exciting joint velocity commands for data collection (thesis "
        "5.2.1): starts on the first joint_states, zero when over, stale or stopped.",
        help_rows(PARAMETERS),
        "example: excitation --ros-args --params-file config/excitation.yaml -p duration:=120.0",
    )


def main(argv=None) -> int:
    """Run the excitation until it is over (exit_when_done) or SIGINT/SIGTERM; exit 1 with one
    error line on bad parameters.

    rclpy's own signal handlers would shut the context down before the final zero command could
    go out, so SIGINT/SIGTERM only raise a flag here (common.StopSignals; also when SIGINT was
    inherited ignored) and the zero command goes out with the context still up.
    """
    stop = start_process(argv, usage)
    if stop is None:  # --help
        return 0
    node = None
    rc = 0
    try:
        node = ExcitationNode()
        spin_until_stopped(node, stop, done=lambda: node.done and node.exit_when_done)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ValueError, ParameterException) as err:
        print(f"{NODE_NAME}: {' '.join(str(err).split())}", file=sys.stderr)
        rc = 1
    finally:
        if node is not None:
            if rclpy.ok():
                node.publish_zero(wait=True)
            node.destroy_node()
        rclpy.try_shutdown()
    return rc


if __name__ == "__main__":
    sys.exit(main())
