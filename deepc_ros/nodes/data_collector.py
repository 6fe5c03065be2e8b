"""`data_collector` node: records the DeePC topics to a crash-safe rosbag2 bag.

Thin wrapper of `deepc_ros.bagio.record.BagRecorder`: raw (serialized) subscriptions, so nothing is
deserialized on the hot path; bag time is the node's ROS time when a message arrives (sim time
with use_sim_time:=true). Topics are found by polling the ROS graph (their type comes from the
publishers), so a topic that appears later is recorded from then on and an absent one (e.g.
`reference_point` during data collection) is simply not in the bag. `~/record` (std_srvs/SetBool)
pauses and resumes. SIGINT/SIGTERM close the bag cleanly; after kill -9 at most `flush_period`
is lost and `python -m deepc_ros.bagio recover BAG` (or any `read_series`) repairs the bag.
"""

from __future__ import annotations

import importlib
import math
import sys
import time
from pathlib import Path

import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_srvs.srv import SetBool

from deepc_ros.bagio.record import RECORD_TOPICS, STORAGES, BagError, BagRecorder
from deepc_ros.nodes.common import (
    declare_all,
    help_rows,
    help_text,
    spin_until_stopped,
    start_process,
)

NODE_NAME = "data_collector"
#: (name, default, description)
PARAMETERS = (
    ("output", "", "bag directory to create; '' = rosbag2_YYYY_MM_DD-HH_MM_SS here"),
    ("storage", "mcap", "mcap (crash-safe, compressed) or sqlite3"),
    ("topics", list(RECORD_TOPICS), "topics to record; relative names use the node namespace"),
    ("compress", True, "zstd compression of the MCAP chunks (ignored for sqlite3)"),
    ("split_duration", 0.0, "bag seconds per part (OUT/OUT_0000, ...); 0 = one bag"),
    ("flush_period", 0.5, "seconds between flushes = the most a kill -9 can lose"),
    ("fsync", True, "fsync at every flush (also survives power loss)"),
    ("append_suffix", False, "if output exists record to output_1, _2, ... instead of failing"),
    ("record_on_start", True, "record at once (else wait for ~/record true)"),
    ("discovery_period", 0.5, "seconds between looks for publishers of the listed topics"),
)


def message_class(type_name: str):
    """Python class of a ROS 2 type name such as 'sensor_msgs/msg/JointState'."""
    try:
        package, kind, name = type_name.split("/")
        return getattr(importlib.import_module(f"{package}.{kind}"), name)
    except (ValueError, ImportError, AttributeError):
        raise BagError(f"message type '{type_name}' is not available in this Python") from None


class DataCollector(Node):
    """Records the listed topics; the bag is created at construction."""

    def __init__(self, node_name: str = NODE_NAME, **kwargs):
        super().__init__(node_name, **kwargs)
        declare_all(self, PARAMETERS)
        p = {name: self.get_parameter(name).value for name, _, _ in PARAMETERS}
        if p["storage"] not in STORAGES:
            raise BagError(
                f"parameter 'storage' is '{p['storage']}' (use one of {', '.join(STORAGES)})"
            )
        period = p["discovery_period"]
        if not (period > 0 and math.isfinite(period)):
            raise BagError(f"parameter 'discovery_period' must be > 0 s, got {period}")
        topics = [t for t in (p["topics"] or []) if t]
        if not topics:
            raise BagError("parameter 'topics' is empty: nothing to record")
        self.wanted = []
        for t in topics:
            try:
                self.wanted.append(self.resolve_topic_name(t))
            except Exception:
                raise BagError(f"parameter 'topics': invalid topic name '{t}'") from None
        output = p["output"] or time.strftime("rosbag2_%Y_%m_%d-%H_%M_%S")
        self.recorder = BagRecorder(
            output,
            storage=p["storage"],
            compress=p["compress"],
            flush_period=p["flush_period"],
            split_duration=p["split_duration"],
            fsync=p["fsync"],
            append_suffix=p["append_suffix"],
        )
        self.path: Path = self.recorder.open()
        self.recording = bool(p["record_on_start"])
        self.subscribed: dict[str, str] = {}  # topic -> type
        self._skipped: set[str] = set()
        self._waiting_clock_logged = False
        self._closed = False
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(period, self.discover, clock=steady)
        self.create_timer(
            min(p["flush_period"], 0.5) / 2, self.recorder.flush_if_due, clock=steady
        )
        self.create_service(SetBool, "~/record", self._on_record)
        self.get_logger().info(
            f"recording to {self.path} ({p['storage']}): {', '.join(self.wanted)}"
            + ("" if self.recording else " (paused: call ~/record true)")
        )
        self.discover()

    # -- topics ---------------------------------------------------------------------------

    def discover(self) -> None:
        """Subscribe to listed topics that have publishers now."""
        if self._closed:
            return
        types = dict(self.get_topic_names_and_types())
        for topic in self.wanted:
            if topic in self.subscribed or topic in self._skipped or topic not in types:
                continue
            names = types[topic]
            if len(names) > 1:
                self.get_logger().warning(
                    f"topic {topic} has several types {names}: recording {names[0]}"
                )
            self.subscribe(topic, names[0])

    def _qos(self, topic: str) -> QoSProfile:
        """A subscription QoS that matches every current publisher of `topic`."""
        pubs = self.get_publishers_info_by_topic(topic)
        best_effort = any(i.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT for i in pubs)
        latched = bool(pubs) and all(
            i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for i in pubs
        )
        return QoSProfile(
            history=HistoryPolicy.KEEP_LAST,
            depth=100,
            reliability=ReliabilityPolicy.BEST_EFFORT
            if best_effort
            else ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
        )

    def subscribe(self, topic: str, type_name: str) -> bool:
        """Record `topic` (resolved name) of ROS type `type_name` from now on.

        Public so a caller that knows the type can subscribe before the first publisher
        exists (no message lost to discovery). An unusable type is logged and skipped.
        """
        if topic in self.subscribed:
            return True
        try:
            cls = message_class(type_name)
            self.recorder.add_topic(topic, type_name)
        except BagError as err:
            self.get_logger().error(f"not recording {topic}: {err}")
            self._skipped.add(topic)
            return False
        self.create_subscription(
            cls,
            topic,
            lambda data, name=topic: self._on_message(name, data),
            self._qos(topic),
            raw=True,
        )
        self.subscribed[topic] = type_name
        self.get_logger().info(f"recording {topic} ({type_name})")
        return True

    def _on_message(self, topic: str, data: bytes) -> None:
        if not self.recording or self._closed:
            return
        now = self.get_clock().now().nanoseconds
        if now == 0:  # use_sim_time and no /clock yet: there is no bag time to give
            if not self._waiting_clock_logged:
                self.get_logger().warning("ROS time is 0 (no /clock yet): dropping messages")
                self._waiting_clock_logged = True
            return
        self.recorder.write(topic, now, data)  # BagError ends spin(): main reports it

    # -- control --------------------------------------------------------------------------

    def _on_record(self, request, response):
        self.recording = bool(request.data)
        if not self.recording and self.recorder.is_open:
            self.recorder.flush()
        response.success = True
        response.message = f"{'recording' if self.recording else 'paused'}: {self.path}"
        self.get_logger().info(response.message)
        return response

    def close(self) -> None:
        """Finish the bag (index, footer, metadata.yaml); idempotent."""
        if self._closed:
            return
        self._closed = True
        self.recorder.close()
        counts = ", ".join(f"{t} {n}" for t, n in self.recorder.stats().items()) or "nothing"
        if self.context.ok():
            self.get_logger().info(f"closed {self.path}: {counts}")
        else:  # after SIGINT/SIGTERM the context is gone and rosout with it
            print(f"[{self.get_name()}] closed {self.path}: {counts}", file=sys.stderr)

    def destroy_node(self):
        """Close the bag, then destroy."""
        try:
            self.close()
        finally:
            super().destroy_node()


def usage() -> str:
    """--help: the parameters with their descriptions and defaults."""
    return help_text(
        NODE_NAME,
        "Records the DeePC topics to a crash-safe rosbag2 bag (MCAP default) until "
        "SIGINT/SIGTERM; ~/record (std_srvs/SetBool) pauses and resumes.",
        help_rows(PARAMETERS),
        "example: data_collector --ros-args --params-file config/data_collector.yaml "
        "-p output:=my_bag -p use_sim_time:=true",
    )


def main(argv=None) -> int:
    """Record until SIGINT/SIGTERM (also when SIGINT was inherited ignored); exit 1 with one
    line on a bag or parameter error."""
    stop = start_process(argv, usage)
    if stop is None:  # --help
        return 0
    node = None
    rc = 0
    try:
        node = DataCollector()
        spin_until_stopped(node, stop)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ValueError, ParameterException) as err:  # BagError is a ValueError
        print(f"{NODE_NAME}: {' '.join(str(err).split())}", file=sys.stderr)
        rc = 1
    finally:
        if node is not None:
            try:
                node.destroy_node()
            except BagError as err:
                print(f"{NODE_NAME}: {err}", file=sys.stderr)
                rc = 1
        rclpy.try_shutdown()
    return rc


if __name__ == "__main__":
    sys.exit(main())
