"""Message <-> array conversions shared by all nodes (one place for the wire formats)."""

from __future__ import annotations

import math

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import PointStamped
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from deepc_ros.core.channels import JOINT_NAMES

#: Allowed values of the `command_format` parameters.
COMMAND_FORMATS = ("joint_state", "float64_multi_array")


def make_command(names, velocities, stamp, fmt: str = "joint_state"):
    """Joint velocity command message in `fmt` (JointState by name or Float64MultiArray).

    Refuses (ValueError) non-finite values: a command to the machine is never NaN/inf.
    """
    vel = [float(v) for v in velocities]
    if len(vel) != len(names):
        raise ValueError(f"{len(vel)} velocities for {len(names)} joints")
    if not all(math.isfinite(v) for v in vel):
        raise ValueError("refusing to publish a non-finite joint velocity command")
    if fmt == "joint_state":
        msg = JointState()
        msg.header.stamp = stamp
        msg.name = list(names)
        msg.velocity = vel
        return msg
    if fmt == "float64_multi_array":
        msg = Float64MultiArray()
        msg.data = vel
        return msg
    raise ValueError(f"unknown command format '{fmt}' (use one of {', '.join(COMMAND_FORMATS)})")


def command_type(fmt: str):
    """Message class for a command format."""
    if fmt == "joint_state":
        return JointState
    if fmt == "float64_multi_array":
        return Float64MultiArray
    raise ValueError(f"unknown command format '{fmt}' (use one of {', '.join(COMMAND_FORMATS)})")


def joint_state_positions(msg: JointState, names=JOINT_NAMES) -> np.ndarray:
    """Positions of `names` from a JointState (NaN for a joint the message lacks)."""
    index = {n: i for i, n in enumerate(msg.name)}
    out = np.full(len(names), np.nan)
    for k, name in enumerate(names):
        i = index.get(name)
        if i is not None and i < len(msg.position):
            out[k] = msg.position[i]
    return out


def point_xz(msg: PointStamped) -> np.ndarray:
    """(x, z) of a PointStamped in the cabin frame."""
    return np.array([msg.point.x, msg.point.z], dtype=float)


def make_point(xz, stamp, frame_id: str = "cabin") -> PointStamped:
    """PointStamped at (x, 0, z) in `frame_id`."""
    msg = PointStamped()
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    msg.point.x = float(xz[0])
    msg.point.y = 0.0
    msg.point.z = float(xz[1])
    return msg


def command_velocities(msg, names=JOINT_NAMES, active=None) -> np.ndarray:
    """Joint velocity vector in `names` order from a command message.

    JointState: matched by joint name; joints the message omits are 0 (valve closed).
    Float64MultiArray: len(names) values in `names` order, or (ros2_control forward-command
    style) one value per `active` joint, in `active` order; the other joints get 0.
    ValueError naming the problem: unknown joint name, wrong length, non-finite value.
    """
    if isinstance(msg, JointState):
        if len(msg.velocity) != len(msg.name):
            raise ValueError(
                f"command has {len(msg.velocity)} velocities for {len(msg.name)} joint names"
            )
        out = np.zeros(len(names))
        for name, value in zip(msg.name, msg.velocity, strict=True):
            if name not in names:
                raise ValueError(f"command for unknown joint '{name}'")
            out[list(names).index(name)] = value
    elif isinstance(msg, Float64MultiArray):
        if len(msg.data) == len(names):
            out = np.array(msg.data, dtype=float)
        elif active is not None and len(msg.data) == len(active):
            out = np.zeros(len(names))
            for name, value in zip(active, msg.data, strict=True):
                out[list(names).index(name)] = value
        else:
            expected = f"{len(names)}" + (f" or {len(active)}" if active is not None else "")
            raise ValueError(f"command has {len(msg.data)} values, expected {expected}")
    else:
        raise ValueError(f"unsupported command message type {type(msg).__name__}")
    if not np.all(np.isfinite(out)):
        raise ValueError("non-finite joint velocity command")
    return out


def stamp_from_seconds(t: float):
    """builtin_interfaces/Time for `t` seconds (rounded to the nanosecond)."""
    ns = int(round(t * 1e9))
    msg = Time()
    msg.sec, msg.nanosec = divmod(ns, 1_000_000_000)
    return msg


def flush(publisher, timeout_s: float = 0.5) -> bool:
    """Wait until a reliable publisher's messages are acknowledged (at most `timeout_s`).

    Used after the final zero command before a node exits: without it DDS may drop the last
    message when the process ends right after publishing it (seen in tests).
    """
    from rclpy.duration import Duration

    try:
        return bool(publisher.wait_for_all_acked(Duration(nanoseconds=int(timeout_s * 1e9))))
    except Exception:  # context already shut down: nothing more can be delivered
        return False


def destroy_all(nodes, context) -> None:
    """Destroy in-process nodes (newest first) and shut their context down, ignoring nodes
    that are already gone: the teardown of the launch-free runs (demo, recordings)."""
    import rclpy

    for node in reversed(nodes):
        try:
            node.destroy_node()
        except Exception:
            pass
    rclpy.try_shutdown(context=context)


# ----------------------------------------------------------------------------- QoS
def sensor_qos():
    """QoS of the measurement subscriptions: best effort, so they match both reliable
    publishers and sensor drivers that publish with SensorDataQoS (best effort)."""
    from rclpy.qos import qos_profile_sensor_data

    return qos_profile_sensor_data


def command_qos():
    """QoS of the command publishers: reliable, volatile, keep last 10 -- the ROS default,
    which a valve node with default QoS and ros2_control's forward_command_controller
    (SystemDefaultsQoS) both match; best-effort subscribers match it too."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=10,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.VOLATILE,
    )


# ------------------------------------------------------------------------- signals
class StopSignals:
    """SIGINT and SIGTERM -> a flag the spin loop checks, so the node sends its final zero
    command with the context still up; a second signal raises KeyboardInterrupt.

    The handlers are installed explicitly, so a SIGINT that the process inherited as ignored
    (a shell's ``&``) stops the node too. Pass ``SignalHandlerOptions.NO`` to rclpy.init.
    When the process blocked both signals at its start (deepc_ros.entry: a solver's own SIGINT
    handler cannot swallow them then), a thread takes them with sigwait instead.
    """

    def __init__(self):
        import signal

        from deepc_ros.entry import STOP_SIGNALS as stop
        from deepc_ros.entry import take_blocked

        self.received: int | None = None
        for sig in stop:
            signal.signal(sig, self._handle)
        if set(stop) <= signal.pthread_sigmask(signal.SIG_BLOCK, []):
            take_blocked(stop, self._taken, "stop-signals")

    def _handle(self, signum, frame):
        if self.received is not None:
            raise KeyboardInterrupt
        self.received = signum

    def _taken(self, signum: int) -> None:
        import _thread

        if self.received is None:
            self.received = signum
        else:  # the second one: KeyboardInterrupt in the main thread, as without sigwait
            _thread.interrupt_main(signum)

    def __bool__(self) -> bool:
        return self.received is not None


def start_process(argv, usage) -> StopSignals | None:
    """The start of every node's main: None after printing `usage()` for --help (exit 0,
    nothing started); else rclpy initialised without its own signal handlers, and the
    StopSignals the spin loop checks."""
    import sys

    import rclpy
    from rclpy.signals import SignalHandlerOptions

    args = sys.argv if argv is None else argv
    if wants_help(args):
        print(usage(), end="")
        return None
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    return StopSignals()


def spin_until_stopped(node, stop: StopSignals, done=None, period: float = 0.1) -> None:
    """Spin `node` until a stop signal, the context's shutdown or ``done()``."""
    import rclpy

    while rclpy.ok(context=node.context) and not stop and not (done is not None and done()):
        rclpy.spin_once(node, timeout_sec=period)


# ---------------------------------------------------------------------------- --help
def wants_help(argv) -> bool:
    """True when the command line asks for --help / -h (before any --ros-args)."""
    args = list(argv[1:] if argv else [])
    if "--ros-args" in args:
        args = args[: args.index("--ros-args")]
    return any(a in ("-h", "--help") for a in args)


def format_value(value) -> str:
    """A parameter value as it would be written on the command line / in YAML."""
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(format_value(v) for v in value) + "]"
    if value is None:
        return "(unset)"
    return str(value)


def help_text(name: str, summary: str, rows, notes: str = "") -> str:
    """Usage and a parameter table: rows of (name, type, default, description)."""
    lines = [
        f"usage: {name} [-h] [--ros-args [--params-file FILE] [-p NAME:=VALUE ...] "
        "[-r __ns:=/NAMESPACE] [-r FROM:=TO ...]]",
        "",
        summary.strip(),
        "",
        "parameters (name, type, default: description):",
    ]
    for pname, kind, default, description in rows:
        lines.append(f"  {pname} ({kind}, {format_value(default)}): {description}")
    if notes:
        lines += ["", notes.strip()]
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------- parameters
def declare_all(node, rows) -> None:
    """Declare (name, default, description) rows; a `Parameter.Type` default declares a typed
    array set to [] (so every parameter has a readable value: ``ros2 param dump`` and
    GetParameters work; [] means unset)."""
    from rcl_interfaces.msg import ParameterDescriptor
    from rclpy.parameter import Parameter

    for name, default, description in rows:
        descriptor = ParameterDescriptor(description=description)
        param = node.declare_parameter(name, default, descriptor)
        if isinstance(default, Parameter.Type) and param.type_ == Parameter.Type.NOT_SET:
            node.set_parameters([Parameter(name, default, [])])


def help_rows(rows):
    """(name, type, default, description) for help_text from (name, default, description)."""
    from rclpy.parameter import Parameter

    out = []
    for name, default, description in rows:
        if isinstance(default, Parameter.Type):
            kind, value = default.name.lower(), []
        else:
            kind = Parameter.Type.from_parameter_value(default).name.lower()
            value = default
        out.append((name, kind, value, description))
    return out
