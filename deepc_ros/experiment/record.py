"""Simulator runs into rosbag2 bags and `Series`, without ROS.

`SimRecording` takes what a simulated tick produced (the measurement, the command sent in
answer to it, the reference point in use) and keeps it two ways: as `Series` per role, the
form a bag reader returns (so the artifact is built from them exactly as from a bag), and,
with a directory, as a bag with the topics and message types the nodes would have recorded
(joint_states, shovel_position, imu, joint_velocity_commands, reference_point), stamped with
simulated time.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from deepc_ros.bagio import BagRecorder, typestore
from deepc_ros.core.channels import JOINT_NAMES, POINT_NAMES
from deepc_ros.core.resample import Series

#: Topic, ROS type and role of what a simulated run records (the nodes' default names).
TOPICS = (
    ("/joint_states", "sensor_msgs/msg/JointState", "joint_states"),
    ("/shovel_position", "geometry_msgs/msg/PointStamped", "shovel_position"),
    ("/imu", "sensor_msgs/msg/Imu", "imu"),
    ("/joint_velocity_commands", "sensor_msgs/msg/JointState", "commands"),
    ("/reference_point", "geometry_msgs/msg/PointStamped", "reference_point"),
)
IMU_NAMES = ("pitch", "pitch_rate", "acc_x", "acc_z")


class SimRecording:
    """Rows of a simulated run per role; a bag too when `bag_dir` is given."""

    def __init__(self, joints, bag_dir: str | Path | None = None, frame_id: str = "cabin"):
        self.joints = tuple(joints)
        self.frame_id = frame_id
        self._rows: dict[str, list] = {role: [] for _, _, role in TOPICS}
        self._rec = None
        if bag_dir is not None:
            self._rec = BagRecorder(bag_dir)
            self._rec.open()
            for topic, msgtype, _ in TOPICS:
                self._rec.add_topic(topic, msgtype)
            self._ts = typestore()

    @property
    def path(self) -> Path | None:
        return None if self._rec is None else self._rec.path

    def add(self, meas, u=None, r0=None) -> None:
        """One tick at meas.t: the measurement, the command (active joints) and r_0."""
        t = float(meas.t)
        self._rows["joint_states"].append((t, np.asarray(meas.joint_positions, float)))
        self._rows["shovel_position"].append((t, np.asarray(meas.shovel_xz, float)))
        acc = meas.chassis_linear_acceleration
        imu = np.array([meas.chassis_pitch, meas.chassis_pitch_rate, acc[0], acc[1]])
        self._rows["imu"].append((t, imu))
        if u is not None:
            full = np.full(len(JOINT_NAMES), np.nan)
            for j, name in enumerate(self.joints):
                full[JOINT_NAMES.index(name)] = float(u[j])
            self._rows["commands"].append((t, full))
        if r0 is not None:
            self._rows["reference_point"].append((t, np.asarray(r0, float)))
        if self._rec is not None:
            self._write(meas, u, r0)

    def series(self, source: str = "simulation") -> dict[str, Series]:
        """{role: Series} as `deepc_ros.bagio.read.read_series` would return for the bag."""
        names = {"joint_states": JOINT_NAMES, "shovel_position": POINT_NAMES, "imu": IMU_NAMES,
                 "commands": JOINT_NAMES, "reference_point": POINT_NAMES}  # fmt: skip
        out = {}
        for topic, msgtype, role in TOPICS:
            rows = self._rows[role]
            if not rows:
                continue
            out[role] = Series(
                role=role,
                topic=topic,
                msgtype=msgtype,
                names=tuple(names[role]),
                t=np.array([r[0] for r in rows]),
                values=np.array([r[1] for r in rows]).reshape(len(rows), len(names[role])),
                bags=(source,),
                bag_index=np.zeros(len(rows), dtype=int),
                bag_start=np.zeros(1),
            )
        return out

    def close(self) -> None:
        if self._rec is not None:
            self._rec.close()

    # --- bag messages (rosbags types, CDR) ----------------------------------------------------
    def _header(self, t: float):
        T = self._ts.types
        sec, nsec = divmod(int(round(t * 1e9)), 1_000_000_000)
        return T["std_msgs/msg/Header"](
            stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id=self.frame_id
        )

    def _point(self, t, xz):
        T = self._ts.types
        p = T["geometry_msgs/msg/Point"](x=float(xz[0]), y=0.0, z=float(xz[1]))
        return T["geometry_msgs/msg/PointStamped"](header=self._header(t), point=p)

    def _write(self, meas, u, r0) -> None:
        T, ts = self._ts.types, self._ts
        t = float(meas.t)
        ns = int(round(t * 1e9))
        empty = np.zeros(0)
        js = T["sensor_msgs/msg/JointState"](
            header=self._header(t), name=list(JOINT_NAMES),
            position=np.asarray(meas.joint_positions, float),
            velocity=np.asarray(meas.joint_velocities, float), effort=empty,
        )  # fmt: skip
        msgs = [("/joint_states", js), ("/shovel_position", self._point(t, meas.shovel_xz))]
        half = 0.5 * float(meas.chassis_pitch)
        V3, Q = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
        acc = meas.chassis_linear_acceleration
        imu = T["sensor_msgs/msg/Imu"](
            header=self._header(t),
            orientation=Q(x=0.0, y=math.sin(half), z=0.0, w=math.cos(half)),
            orientation_covariance=np.zeros(9),
            angular_velocity=V3(x=0.0, y=float(meas.chassis_pitch_rate), z=0.0),
            angular_velocity_covariance=np.zeros(9),
            linear_acceleration=V3(x=float(acc[0]), y=0.0, z=float(acc[1])),
            linear_acceleration_covariance=np.zeros(9),
        )
        msgs.append(("/imu", imu))
        if u is not None:
            cmd = T["sensor_msgs/msg/JointState"](
                header=self._header(t), name=list(self.joints), position=empty,
                velocity=np.asarray(u, float), effort=empty,
            )  # fmt: skip
            msgs.append(("/joint_velocity_commands", cmd))
        if r0 is not None:
            msgs.append(("/reference_point", self._point(t, r0)))
        types = {topic: msgtype for topic, msgtype, _ in TOPICS}
        for topic, msg in msgs:
            self._rec.write(topic, ns, ts.serialize_cdr(msg, types[topic]))
        self._rec.flush_if_due()
