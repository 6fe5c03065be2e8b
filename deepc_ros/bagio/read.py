"""Reading bags into arrays (`read_series`, `bag_infos`, `expand_bags`); no ROS needed.

Topics by role (`deepc_ros.core.resample.DEFAULT_TOPICS` names by default) into
`deepc_ros.core.resample.Series` of float arrays. Time is the **bag receive timestamp** (the
recorder's ROS time when the message arrived, i.e. sim time in simulation), in seconds from the
start of the first bag (its earliest message). Several bags are sorted by start time and
concatenated; a bag whose clock overlaps the previous one (separate simulator runs all start
near t = 0) is placed right after it ends, so t always increases. `Series.bag_start` gives each
bag's start on that axis, for windows given in "seconds from bag start" (`Series.window`).
A split container (``OUT/OUT_0000/``, ...) reads as its parts in order; a bag left by a killed
recording is repaired first (`deepc_ros.bagio.repair`).
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader

from deepc_ros.bagio.common import BagError, is_bag, lock_held, split_parts, typestore
from deepc_ros.bagio.repair import needs_recovery, recover_bag
from deepc_ros.core.channels import JOINT_NAMES, POINT_NAMES
from deepc_ros.core.resample import DEFAULT_TOPICS, Series

#: Channel names of the imu role.
IMU_NAMES: tuple[str, ...] = ("pitch", "pitch_rate", "ax", "az")


def expand_bags(bag_paths: Iterable[str | Path]) -> list[Path]:
    """Bag directories of `bag_paths` (a split container expands to its parts, in order)."""
    if isinstance(bag_paths, (str, Path)):
        bag_paths = [bag_paths]
    out = []
    for p in bag_paths:
        p = Path(p)
        if not p.exists():
            raise BagError(f"bag '{p}' does not exist")
        if p.is_file():
            raise BagError(f"'{p}' is a file; give the bag directory (the one with metadata.yaml)")
        if is_bag(p):
            out.append(p)
            continue
        parts = split_parts(p)
        if not parts:
            raise BagError(f"'{p}' is not a rosbag2 bag (no metadata.yaml or storage file)")
        out.extend(parts)
    if not out:
        raise BagError("no bag given")
    return out


@dataclass(frozen=True)
class BagInfo:
    """Where a bag sits on the common time axis of `read_series`."""

    path: str
    start_ns: int  # earliest message (bag time)
    end_ns: int  # latest message
    offset: float  # start of the bag on the t axis [s]
    topics: dict[str, tuple[str, int]]  # topic -> (type, message count)

    @property
    def duration(self) -> float:
        """Seconds from the first to the last message."""
        return (self.end_ns - self.start_ns) / 1e9


def _norm(topic: str) -> str:
    return "/" + topic.lstrip("/")


def _pitch(q) -> float:
    """Rotation about the y axis of a quaternion (x, y, z, w)."""
    s = 2.0 * (q.w * q.y - q.z * q.x)
    return math.asin(max(-1.0, min(1.0, s)))


def _converter(role: str, msgtype: str, topic: str, command_joints: Sequence[str]):
    """(names, function msg -> row) for a role, or BagError for a type it cannot read."""
    nan = math.nan

    def by_name(names_attr: str):
        def conv(msg):
            values = getattr(msg, names_attr)
            idx = {n: i for i, n in enumerate(msg.name)}
            return [
                float(values[idx[n]]) if n in idx and idx[n] < len(values) else nan
                for n in JOINT_NAMES
            ]

        return conv

    if role == "joint_states" and msgtype == "sensor_msgs/msg/JointState":
        return JOINT_NAMES, by_name("position")
    if role == "commands" and msgtype == "sensor_msgs/msg/JointState":
        return JOINT_NAMES, by_name("velocity")
    if role == "commands" and msgtype == "std_msgs/msg/Float64MultiArray":
        order = [JOINT_NAMES.index(n) for n in command_joints]

        def conv_array(msg):
            row = [nan] * len(JOINT_NAMES)
            for k, v in zip(order, msg.data, strict=False):
                row[k] = float(v)
            return row

        return JOINT_NAMES, conv_array
    if role in ("shovel_position", "reference_point") and msgtype in (
        "geometry_msgs/msg/PointStamped",
        "geometry_msgs/msg/Point",
    ):

        def conv_point(msg):
            p = msg.point if hasattr(msg, "point") else msg
            return [float(p.x), float(p.z)]

        return POINT_NAMES, conv_point
    if role == "imu" and msgtype == "sensor_msgs/msg/Imu":

        def conv_imu(msg):
            return [
                _pitch(msg.orientation),
                float(msg.angular_velocity.y),
                float(msg.linear_acceleration.x),
                float(msg.linear_acceleration.z),
            ]

        return IMU_NAMES, conv_imu
    raise BagError(f"topic '{topic}' ({role}) has type {msgtype}, which this reader cannot use")


def _open_bag(bag: Path) -> AnyReader:
    if lock_held(bag) or (bag.parent != bag and lock_held(bag.parent)):
        raise BagError(f"bag '{bag}' is still being recorded; stop the recorder first")
    if needs_recovery(bag):
        try:
            recover_bag(bag)
        except BagError:
            raise
        except Exception as err:
            raise BagError(
                f"bag '{bag}' is incomplete and could not be recovered: {err}"
            ) from None
    reader = AnyReader([bag], default_typestore=typestore())
    try:
        reader.open()
    except Exception as err:
        raise BagError(f"cannot read bag '{bag}': {err}") from None
    return reader


def bag_infos(bag_paths: Iterable[str | Path]) -> list[BagInfo]:
    """Start, end and topics of each bag, in the order `read_series` concatenates them."""
    raw = []
    for bag in expand_bags(bag_paths):
        reader = _open_bag(bag)
        try:
            topics = {
                c.topic: (
                    c.msgtype,
                    sum(x.msgcount for x in reader.connections if x.topic == c.topic),
                )
                for c in reader.connections
            }
            if reader.message_count:
                raw.append((bag, reader.start_time, reader.end_time - 1, topics))
            else:
                raw.append((bag, None, None, topics))
        finally:
            reader.close()
    nonempty = sorted((r for r in raw if r[1] is not None), key=lambda r: r[1])
    out: list[BagInfo] = []
    for bag, start, end, topics in nonempty:
        if not out:
            offset = 0.0
        else:
            prev = out[-1]
            if start > prev.end_ns:  # same clock, later: keep the real gap
                offset = prev.offset + (start - prev.start_ns) / 1e9
            else:  # clocks overlap (separate sim runs): place it right after the previous bag
                offset = prev.offset + prev.duration + 1e-3
        out.append(BagInfo(str(bag), start, end, offset, topics))
    out.extend(BagInfo(str(b), 0, 0, math.nan, t) for b, s, _, t in raw if s is None)
    return out


def read_series(
    bag_paths: Iterable[str | Path] | str | Path,
    topics: Mapping[str, str] | None = None,
    required: Iterable[str] = (),
    command_joints: Sequence[str] = JOINT_NAMES,
) -> dict[str, Series]:
    """Read bags into one `Series` per role whose topic is present.

    topics: role -> topic name (merged over DEFAULT_TOPICS; leading '/' optional).
    required: roles that must be present (BagError naming the topic otherwise).
    command_joints: joint order of Float64MultiArray commands.
    A bag left by a killed recording is recovered first (see `recover_bag`).
    """
    roles = dict(DEFAULT_TOPICS)
    if topics:
        unknown = set(topics) - set(DEFAULT_TOPICS)
        if unknown:
            raise BagError(
                f"unknown role '{sorted(unknown)[0]}' (roles: {', '.join(DEFAULT_TOPICS)})"
            )
        roles.update(topics)
    for n in command_joints:
        if n not in JOINT_NAMES:
            raise BagError(f"unknown joint '{n}' in command_joints")
    infos = [i for i in bag_infos(bag_paths) if not math.isnan(i.offset)]
    bags = tuple(i.path for i in infos)
    bag_start = np.array([i.offset for i in infos])
    wanted = {_norm(t): role for role, t in roles.items()}
    rows: dict[str, list] = defaultdict(list)
    meta: dict[str, tuple] = {}
    for b, info in enumerate(infos):
        reader = _open_bag(Path(info.path))
        try:
            conns, convs = [], {}
            for c in reader.connections:
                role = wanted.get(_norm(c.topic))
                if role is None:
                    continue
                names, conv = _converter(role, c.msgtype, c.topic, command_joints)
                if role in meta and meta[role][1] != c.msgtype:
                    raise BagError(
                        f"topic '{c.topic}' is {c.msgtype} in '{info.path}' but "
                        f"{meta[role][1]} in an earlier bag"
                    )
                meta[role] = (c.topic, c.msgtype, names)
                conns.append(c)
                convs[c.id] = (role, conv)
            for conn, ts, raw in reader.messages(connections=conns) if conns else ():
                role, conv = convs[conn.id]
                msg = reader.deserialize(raw, conn.msgtype)
                t = (ts - info.start_ns) / 1e9 + info.offset
                rows[role].append((t, b, conv(msg)))
        except BagError:
            raise
        except Exception as err:
            raise BagError(f"cannot read bag '{info.path}': {err}") from None
        finally:
            reader.close()
    for role in required:
        if role not in roles:
            raise BagError(f"unknown role '{role}' (roles: {', '.join(DEFAULT_TOPICS)})")
        if not rows.get(role):
            where = ", ".join(bags) if bags else ", ".join(str(p) for p in expand_bags(bag_paths))
            raise BagError(f"topic '{roles[role]}' ({role}) has no messages in {where}")
    out = {}
    for role, items in rows.items():
        topic, msgtype, names = meta[role]
        items.sort(key=lambda r: r[0])
        out[role] = Series(
            role=role,
            topic=topic,
            msgtype=msgtype,
            names=tuple(names),
            t=np.array([r[0] for r in items], dtype=float),
            values=np.array([r[2] for r in items], dtype=float).reshape(len(items), len(names)),
            bags=bags,
            bag_index=np.array([r[1] for r in items], dtype=int),
            bag_start=bag_start,
        )
    return out


def read_bags(
    bag_paths: Iterable[str | Path], topics: Mapping[str, str] | None = None
) -> list[dict[str, Series]]:
    """`read_series` of every bag on its own (one mapping role -> Series per bag, in order):
    what `deepc_ros.core.artifact.build` takes. BagError "cannot read bag B: ..." naming it."""
    out = []
    for bag in bag_paths:
        try:
            out.append(read_series([bag], topics=topics))
        except (BagError, OSError) as exc:
            raise BagError(f"cannot read bag {bag}: {exc}") from None
    return out
