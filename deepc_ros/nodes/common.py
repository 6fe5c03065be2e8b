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
