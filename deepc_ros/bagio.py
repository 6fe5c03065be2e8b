"""rosbag2 bags with rosbags: crash-safe recording, recovery and reading into arrays (no ROS).

Recording (`BagRecorder`, used by the `data_collector` node): a rosbags `Writer` (format version
9, MCAP by default, sqlite3 as option) fed with already-serialized CDR messages. rosbags' MCAP
writer buffers up to 1 MiB per chunk and writes the index and metadata.yaml only on close, so a
killed recorder would lose minutes of 20 Hz data and leave a file no reader opens. The recorder
therefore closes the pending chunk and flushes (and fsyncs) the file every `flush_period`
(0.5 s by default, wall time, and whenever the pending chunk spans that much bag time); sqlite3
commits at the same pace. After `kill -9` at most the last flush period is missing.

Recovery (`recover_bag`, also ``python -m deepc_ros.bagio recover BAG``): a bag without
metadata.yaml (or with an MCAP file lacking its footer) is what a killed recording leaves. The
MCAP file is rewritten from its valid prefix (every complete chunk whose checksum holds, with
fresh message indexes, a summary section and a footer) and metadata.yaml is written, so rosbags'
`AnyReader`, ros2 bag and any MCAP reader open it. `read_series` does this automatically. A bag
still being recorded (its writer holds the lock file `.recording.lock`) is never touched.

Layout: one bag directory ``OUT/`` with ``OUT/OUT.mcap`` (or ``.db3``) and metadata.yaml. With
`split_duration` > 0, ``OUT/`` holds consecutive complete bags ``OUT/OUT_0000/``, ...; every
reader here accepts ``OUT/`` and reads the parts in order.

Reading (`read_series`): topics by role (DESIGN.md section 5 names by default) into `Series`
of float arrays. Time is the **bag receive timestamp** (the recorder's ROS time when the message
arrived, i.e. sim time in simulation), in seconds from the start of the first bag (its earliest
message). Several bags are sorted by start time and concatenated; a bag whose clock overlaps the
previous one (separate simulator runs all start near t = 0) is placed right after it ends, so t
always increases. `Series.bag_start` gives each bag's start on that axis, for windows given in
"seconds from bag start" (`Series.window`).
"""

from __future__ import annotations

import argparse
import errno
import fcntl
import math
import os
import sqlite3
import struct
import sys
import time
from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from io import BytesIO, StringIO
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
from rosbags.rosbag2.metadata import dump_qos_v9
from rosbags.rosbag2.storage_mcap import decompress, get_qos
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from ruamel.yaml import YAML

from deepc_ros.core.channels import JOINT_NAMES, POINT_NAMES

#: Default topic of each role read by `read_series` (DESIGN.md section 5).
DEFAULT_TOPICS: dict[str, str] = {
    "joint_states": "joint_states",
    "shovel_position": "shovel_position",
    "commands": "joint_velocity_commands",
    "imu": "imu",
    "reference_point": "reference_point",
}
#: Topics the data_collector records by default (missing ones are simply not recorded).
RECORD_TOPICS: tuple[str, ...] = (
    "joint_states",
    "shovel_position",
    "imu",
    "joint_velocity_commands",
    "reference_point",
    "/diagnostics",
)
#: Channel names of the imu role.
IMU_NAMES: tuple[str, ...] = ("pitch", "pitch_rate", "ax", "az")
STORAGES: tuple[str, ...] = ("mcap", "sqlite3")
LOCK_NAME = ".recording.lock"
BAG_VERSION = 9
_STORAGE_PLUGIN = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
_SUFFIX = {"mcap": ".mcap", "sqlite3": ".db3"}
_MAGIC = b"\x89MCAP0\r\n"


class BagError(ValueError):
    """A bag that cannot be written or read: one message naming the bag and the problem."""


_TYPESTORE = None


def typestore():
    """The ROS 2 Jazzy typestore (message definitions and hashes of the standard types)."""
    global _TYPESTORE
    if _TYPESTORE is None:
        _TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
    return _TYPESTORE


def _os_reason(err: OSError) -> str:
    return err.strerror or str(err)


# --------------------------------------------------------------------------------------------
# Recording
# --------------------------------------------------------------------------------------------


def free_output_path(path: str | Path, append_suffix: bool = False) -> Path:
    """`path` if it does not exist; else the first free ``path_1``, ``path_2``, ... when
    `append_suffix`, else BagError (a recording never overwrites or mixes into old data)."""
    path = Path(path)
    if not path.exists():
        return path
    if not append_suffix:
        raise BagError(
            f"output '{path}' exists already; choose another output or set append_suffix"
        )
    for i in range(1, 10000):
        cand = path.with_name(f"{path.name}_{i}")
        if not cand.exists():
            return cand
    raise BagError(f"no free output name next to '{path}'")


@dataclass
class _Topic:
    name: str
    msgtype: str
    count: int = 0
    first_ns: int | None = None
    last_ns: int | None = None


class BagRecorder:
    """rosbag2 writer that loses at most `flush_period` of data when the process is killed.

    Use: ``rec = BagRecorder(path); rec.open(); rec.add_topic(t, type); rec.write(t, ns, raw);
    ...; rec.close()``. `write` takes CDR bytes as a ROS subscription with ``raw=True`` hands
    them over, and a bag timestamp in ns. Every error is a BagError naming the bag; after a
    write error (full disk, ...) the bag is left in the recoverable state and the recorder
    refuses further writes.
    """

    def __init__(
        self,
        path: str | Path,
        storage: str = "mcap",
        compress: bool = True,
        flush_period: float = 0.5,
        split_duration: float = 0.0,
        fsync: bool = True,
        append_suffix: bool = False,
    ):
        if storage not in STORAGES:
            raise BagError(f"unknown storage '{storage}' (use one of {', '.join(STORAGES)})")
        if not (flush_period > 0 and math.isfinite(flush_period)):
            raise BagError(f"flush_period must be > 0 s, got {flush_period}")
        if not (split_duration >= 0 and math.isfinite(split_duration)):
            raise BagError(f"split_duration must be >= 0 s (0: no split), got {split_duration}")
        self.requested_path = Path(path)
        self.storage = storage
        self.compress = bool(compress) and storage == "mcap"
        self.flush_period = float(flush_period)
        self.split_duration = float(split_duration)
        self.fsync = bool(fsync)
        self.append_suffix = bool(append_suffix)
        self.path: Path | None = None  # the bag (or split container) directory in use
        self.topics: dict[str, _Topic] = {}
        self.parts: list[Path] = []
        self._writer: Writer | None = None
        self._conns: dict[str, object] = {}
        self._lock_fd: int | None = None
        self._part_start_ns: int | None = None
        self._last_flush = time.monotonic()
        self._unflushed_ns: int | None = None  # bag time of the oldest unflushed message
        self._latest_ns = 0
        self._failed: str | None = None
        self._closed = False

    # -- lifecycle ------------------------------------------------------------------------

    @property
    def is_open(self) -> bool:
        """True between `open` and `close`/failure."""
        return self._writer is not None

    def open(self) -> Path:
        """Create the output directory (never an existing one) and the first bag part."""
        path = free_output_path(self.requested_path, self.append_suffix)
        parent = path.parent if str(path.parent) else Path(".")
        if not parent.is_dir():
            raise BagError(f"cannot create bag '{path}': directory '{parent}' does not exist")
        if not os.access(parent, os.W_OK | os.X_OK):
            raise BagError(f"cannot create bag '{path}': no write permission in '{parent}'")
        self.path = path
        if self.split_duration > 0:
            try:
                path.mkdir()
            except OSError as err:
                raise BagError(f"cannot create bag '{path}': {_os_reason(err)}") from None
            self._lock(path)
        self._open_part()
        return path

    def _lock(self, directory: Path) -> None:
        """Hold an exclusive flock on the directory's lock file while recording (released by
        the kernel even on kill -9, so recovery can tell a dead recording from a live one)."""
        try:
            fd = os.open(directory / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()}\n".encode())
        except OSError as err:
            raise BagError(f"cannot lock bag '{directory}': {_os_reason(err)}") from None
        self._lock_fd = fd

    def _unlock(self, directory: Path | None) -> None:
        if self._lock_fd is not None:
            try:
                os.close(self._lock_fd)
            except OSError:
                pass
            self._lock_fd = None
        if directory is not None:
            try:
                (directory / LOCK_NAME).unlink()
            except OSError:
                pass

    def _part_path(self) -> Path:
        assert self.path is not None
        if self.split_duration > 0:
            return self.path / f"{self.path.name}_{len(self.parts):04d}"
        return self.path

    def _open_part(self) -> None:
        part = self._part_path()
        writer = Writer(part, version=BAG_VERSION, storage_plugin=_STORAGE_PLUGIN[self.storage])
        if self.compress:
            writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        try:
            writer.open()
        except Exception as err:  # WriterError, OSError
            raise BagError(f"cannot create bag '{part}': {err}") from None
        if self.split_duration == 0:
            self._lock(part)
        self._writer = writer
        self.parts.append(part)
        self._conns = {}
        self._part_start_ns = None
        for topic in self.topics.values():
            self._connect(topic)
        self._last_flush = time.monotonic()

    def _connect(self, topic: _Topic) -> None:
        assert self._writer is not None
        try:
            conn = self._writer.add_connection(topic.name, topic.msgtype, typestore=typestore())
        except Exception as err:  # unknown type, bad name
            raise BagError(
                f"cannot record topic '{topic.name}' of type '{topic.msgtype}': {err}"
            ) from None
        self._conns[topic.name] = conn

    def add_topic(self, name: str, msgtype: str) -> None:
        """Register a topic (ROS 2 type name such as 'sensor_msgs/msg/JointState')."""
        self._check_writable()
        if name in self.topics:
            if self.topics[name].msgtype != msgtype:
                raise BagError(
                    f"topic '{name}' is recorded as {self.topics[name].msgtype}, not {msgtype}"
                )
            return
        topic = _Topic(name, msgtype)
        self._connect(topic)
        self.topics[name] = topic

    def _check_writable(self) -> None:
        if self._failed:
            raise BagError(self._failed)
        if self._writer is None:
            raise BagError("bag recorder is not open")

    def write(self, name: str, timestamp_ns: int, data: bytes) -> None:
        """Append one serialized message of a registered topic at bag time `timestamp_ns`."""
        self._check_writable()
        if name not in self.topics:
            raise BagError(f"topic '{name}' was not added to the bag")
        ts = int(timestamp_ns)
        if self.split_duration > 0:
            if self._part_start_ns is None:
                self._part_start_ns = ts
            elif ts - self._part_start_ns >= self.split_duration * 1e9:
                self._guard(self._close_part, "close a split part of")
                self._guard(self._open_part, "start a split part of")
                self._part_start_ns = ts
        self._guard(lambda: self._writer.write(self._conns[name], ts, data), "write")
        topic = self.topics[name]
        topic.count += 1
        topic.first_ns = ts if topic.first_ns is None else topic.first_ns
        topic.last_ns = ts
        if self._unflushed_ns is None:
            self._unflushed_ns = ts
        self._latest_ns = max(self._latest_ns, ts)
        self.flush_if_due()

    def flush_if_due(self) -> None:
        """Flush if a flush period of wall time has passed or the pending chunk spans one."""
        if self._writer is None or self._failed:
            return
        if (
            time.monotonic() - self._last_flush >= self.flush_period
            or self._unflushed_ns is not None
            and self._latest_ns - self._unflushed_ns >= self.flush_period * 1e9
        ):
            self.flush()

    def flush(self) -> None:
        """Make everything written so far durable and readable after a crash."""
        self._check_writable()
        self._guard(self._flush_storage, "flush")
        self._last_flush = time.monotonic()
        self._unflushed_ns = None

    def _flush_storage(self) -> None:
        storage = self._writer.storage
        if self.storage == "mcap":
            if storage.chunk.msgs:
                storage.close_chunk()
            storage.bio.flush()
            if self.fsync:
                os.fsync(storage.bio.fileno())
        else:
            storage.conn.commit()

    def _guard(self, fn, what: str):
        """Run a storage operation; on OSError leave the bag recoverable and raise BagError."""
        try:
            return fn()
        except OSError as err:
            bag = self.parts[-1] if self.parts else self.requested_path
            self._failed = f"cannot {what} bag '{bag}': {_os_reason(err)}"
            self._abandon()
            raise BagError(self._failed) from None

    def _abandon(self) -> None:
        """After a write error: drop the open file and try to make the written part readable."""
        writer, self._writer = self._writer, None
        if writer is not None:
            try:
                writer.abort()
            except Exception:
                pass
        self._unlock(self.path if self.split_duration > 0 else self.parts[-1])
        try:
            recover_bag(self.path)
        except Exception:
            pass  # e.g. the disk is still full; read_series recovers later

    def _close_part(self) -> None:
        writer, self._writer = self._writer, None
        if writer is None:
            return
        writer.close()
        if self.split_duration == 0:
            self._unlock(self.parts[-1])

    def close(self) -> None:
        """Finish the bag: index, footer, metadata.yaml. Safe to call twice."""
        if self._closed:
            return
        self._closed = True
        if self._failed or self._writer is None:
            return
        self._guard(self._close_part, "close")
        if self.split_duration > 0:
            self._unlock(self.path)

    def stats(self) -> dict[str, int]:
        """Messages written per topic."""
        return {name: t.count for name, t in self.topics.items()}


# --------------------------------------------------------------------------------------------
# Recovery
# --------------------------------------------------------------------------------------------

_u16 = struct.Struct("<H")
_u32 = struct.Struct("<I")
_u64 = struct.Struct("<Q")


def _string(buf: bytes, pos: int) -> tuple[str, int]:
    (n,) = _u32.unpack_from(buf, pos)
    return buf[pos + 4 : pos + 4 + n].decode(), pos + 4 + n


def _bytes(buf: bytes, pos: int) -> tuple[bytes, int]:
    (n,) = _u32.unpack_from(buf, pos)
    return buf[pos + 4 : pos + 4 + n], pos + 4 + n


def _rec(op: int, body: bytes) -> bytes:
    return bytes([op]) + _u64.pack(len(body)) + body


def _wstr(s: str) -> bytes:
    b = s.encode()
    return _u32.pack(len(b)) + b


@dataclass
class _McapScan:
    """What the valid prefix of an MCAP file holds."""

    schemas: dict[int, tuple[str, str, str]] = field(default_factory=dict)  # name, enc, data
    channels: dict[int, tuple[int, str, str, bytes]] = field(default_factory=dict)
    counts: dict[int, int] = field(default_factory=lambda: defaultdict(int))
    start: int = 2**63 - 1
    end: int = 0
    chunks: int = 0
    complete: bool = False  # the data section ended with DataEnd (file was closed)
    dropped_bytes: int = 0


def _parse_schema(body: bytes) -> tuple[int, tuple[str, str, str]]:
    (sid,) = _u16.unpack_from(body, 0)
    name, pos = _string(body, 2)
    enc, pos = _string(body, pos)
    data, pos = _bytes(body, pos)
    return sid, (name, enc, data.decode())


def _parse_channel(body: bytes) -> tuple[int, tuple[int, str, str, bytes]]:
    cid, sid = struct.unpack_from("<HH", body, 0)
    topic, pos = _string(body, 4)
    enc, pos = _string(body, pos)
    meta, pos = _bytes(body, pos)
    return cid, (sid, topic, enc, meta)


def _repair_mcap(path: Path) -> _McapScan:
    """Rewrite `path` from its valid prefix with message indexes, summary and footer."""
    data = path.read_bytes()
    if not data.startswith(_MAGIC) or len(data) < 17 or data[8] != 0x01:
        raise BagError(f"'{path}' is not an MCAP file (bad magic or header)")
    (hsize,) = _u64.unpack_from(data, 9)
    pos = 17 + hsize
    if pos > len(data):
        raise BagError(f"'{path}' is truncated inside its MCAP header")
    scan = _McapScan()
    out = BytesIO()
    out.write(data[:pos])
    chunk_index: list[bytes] = []
    while pos + 9 <= len(data):
        op = data[pos]
        (size,) = _u64.unpack_from(data, pos + 1)
        end = pos + 9 + size
        if end > len(data):
            break  # record cut off by the crash
        body = data[pos + 9 : end]
        if op == 0x06:
            try:
                entry = _copy_chunk(body, data[pos:end], out, scan)
            except Exception:
                break  # corrupt chunk: keep what precedes it
            chunk_index.append(entry)
        elif op == 0x03:
            sid, schema = _parse_schema(body)
            scan.schemas[sid] = schema
            out.write(data[pos:end])
        elif op == 0x04:
            cid, chan = _parse_channel(body)
            scan.channels[cid] = chan
            out.write(data[pos:end])
        elif op == 0x05:
            cid, _, ts = struct.unpack_from("<HIQ", body, 0)
            scan.counts[cid] += 1
            scan.start, scan.end = min(scan.start, ts), max(scan.end, ts)
            out.write(data[pos:end])
        elif op == 0x0F:
            scan.complete = True
            break
        pos = end  # message indexes (0x07) are regenerated; other records are dropped
    scan.dropped_bytes = len(data) - pos if not scan.complete else 0
    _write_summary(out, scan, chunk_index)
    tmp = path.with_name(path.name + ".recovering")
    with open(tmp, "wb") as fh:
        fh.write(out.getbuffer())
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    return scan


def _copy_chunk(body: bytes, raw: bytes, out: BytesIO, scan: _McapScan) -> bytes:
    """Copy one complete chunk record, add its message indexes, return its chunk index."""
    t0, t1, usize, crc = struct.unpack_from("<QQQI", body, 0)
    comp, p = _string(body, 28)
    (csize,) = _u64.unpack_from(body, p)
    records = decompress(body[p + 8 : p + 8 + csize], comp, usize, crc)
    msgs: dict[int, list[tuple[int, int]]] = defaultdict(list)
    schemas, channels = {}, {}
    i = 0
    while i < len(records):
        op = records[i]
        (size,) = _u64.unpack_from(records, i + 1)
        rbody = records[i + 9 : i + 9 + size]
        if op == 0x05:
            cid, _, ts = struct.unpack_from("<HIQ", rbody, 0)
            msgs[cid].append((ts, i))
        elif op == 0x03:
            sid, schema = _parse_schema(rbody)
            schemas[sid] = schema
        elif op == 0x04:
            cid, chan = _parse_channel(rbody)
            channels[cid] = chan
        i += 9 + size
    scan.schemas.update(schemas)
    scan.channels.update(channels)
    chunk_start = out.tell()
    out.write(raw)
    chunk_len = out.tell() - chunk_start
    offsets = []
    for cid, entries in msgs.items():
        offsets.append((cid, out.tell()))
        out.write(
            _rec(
                0x07,
                _u16.pack(cid)
                + _u32.pack(16 * len(entries))
                + b"".join(_u64.pack(ts) + _u64.pack(off) for ts, off in entries),
            )
        )
        scan.counts[cid] += len(entries)
        for ts, _ in entries:
            scan.start, scan.end = min(scan.start, ts), max(scan.end, ts)
    index_len = out.tell() - chunk_start - chunk_len
    scan.chunks += 1
    return (
        struct.pack("<QQQQ", t0, t1, chunk_start, chunk_len)
        + _u32.pack(10 * len(offsets))
        + b"".join(_u16.pack(c) + _u64.pack(o) for c, o in offsets)
        + _u64.pack(index_len)
        + _wstr(comp)
        + _u64.pack(csize)
        + _u64.pack(usize)
    )


def _write_summary(out: BytesIO, scan: _McapScan, chunk_index: list[bytes]) -> None:
    """DataEnd, summary section (schemas, channels, chunk indexes, statistics), footer."""
    out.write(_rec(0x0F, _u32.pack(0)))
    summary_start = out.tell()
    groups = []
    for op, items in (
        (
            0x03,
            [
                _u16.pack(sid) + _wstr(n) + _wstr(e) + _wstr(d)
                for sid, (n, e, d) in scan.schemas.items()
            ],
        ),
        (
            0x04,
            [
                struct.pack("<HH", cid, sid) + _wstr(t) + _wstr(e) + _u32.pack(len(m)) + m
                for cid, (sid, t, e, m) in scan.channels.items()
            ],
        ),
        (0x08, chunk_index),
    ):
        if items:
            start = out.tell()
            for body in items:
                out.write(_rec(op, body))
            groups.append((op, start, out.tell() - start))
    total = sum(scan.counts.values())
    stats = (
        struct.pack(
            "<QHIIIIQQ",
            total,
            len(scan.schemas),
            len(scan.channels),
            0,
            0,
            scan.chunks,
            scan.start if total else 0,
            scan.end if total else 0,
        )
        + _u32.pack(10 * len(scan.counts))
        + b"".join(_u16.pack(c) + _u64.pack(n) for c, n in sorted(scan.counts.items()))
    )
    start = out.tell()
    out.write(_rec(0x0B, stats))
    groups.append((0x0B, start, out.tell() - start))
    offsets_start = out.tell()
    for op, start, length in groups:
        out.write(_rec(0x0E, bytes([op]) + _u64.pack(start) + _u64.pack(length)))
    out.write(_rec(0x02, _u64.pack(summary_start) + _u64.pack(offsets_start) + _u32.pack(0)))
    out.write(_MAGIC)


def _digest(msgtype: str, msgdef: str) -> str:
    """RIHS01 hash of a type from its embedded definition ('' if it cannot be computed)."""
    try:
        store = get_typestore(Stores.EMPTY)
        store.register(get_types_from_msg(msgdef, msgtype))
        return store.hash_rihs01(msgtype)
    except Exception:
        return ""


def _write_metadata(bag: Path, storage: str, file: Path, topics: list[dict], start, end) -> None:
    """metadata.yaml in the layout rosbags' Writer produces (version 9)."""
    count = sum(t["message_count"] for t in topics)
    start = int(start) if count else 0
    duration = max(0, int(end) - start) if count else 0
    info = {
        "version": BAG_VERSION,
        "storage_identifier": storage,
        "relative_file_paths": [file.name],
        "duration": {"nanoseconds": duration},
        "starting_time": {"nanoseconds_since_epoch": start},
        "message_count": count,
        "topics_with_message_count": topics,
        "compression_format": "",
        "compression_mode": "",
        "files": [
            {
                "path": file.name,
                "starting_time": {"nanoseconds_since_epoch": start},
                "duration": {"nanoseconds": duration},
                "message_count": count,
            }
        ],
        "custom_data": {"recovered_by": "deepc_ros.bagio.recover_bag"},
        "ros_distro": "rosbags",
    }
    yaml = YAML(typ="safe")
    yaml.default_flow_style = False
    text = StringIO()
    yaml.dump({"rosbag2_bagfile_information": info}, text)
    tmp = bag / "metadata.yaml.tmp"
    tmp.write_text(text.getvalue(), "utf8")
    os.replace(tmp, bag / "metadata.yaml")


def _topic_entry(name, msgtype, fmt, qos, digest, count) -> dict:
    return {
        "topic_metadata": {
            "name": name,
            "type": msgtype,
            "serialization_format": fmt,
            "offered_qos_profiles": qos,
            "type_description_hash": digest,
        },
        "message_count": int(count),
    }


def _recover_mcap(bag: Path, file: Path) -> None:
    scan = _repair_mcap(file)
    topics = []
    for cid, (sid, topic, enc, meta) in sorted(scan.channels.items()):
        name, _, msgdef = scan.schemas.get(sid, ("", "", ""))
        try:
            qos = dump_qos_v9(get_qos(meta))
        except Exception:
            qos = []
        topics.append(
            _topic_entry(topic, name, enc, qos, _digest(name, msgdef), scan.counts.get(cid, 0))
        )
    _write_metadata(bag, "mcap", file, topics, scan.start, scan.end)


def _recover_sqlite(bag: Path, file: Path) -> None:
    try:
        # A read-write open rolls back a transaction the killed writer left half done.
        conn = sqlite3.connect(str(file))
        try:
            rows = conn.execute(
                "SELECT t.id, t.name, t.type, t.serialization_format, t.offered_qos_profiles,"
                " t.type_description_hash, COUNT(m.id) FROM topics t LEFT JOIN messages m"
                " ON m.topic_id = t.id GROUP BY t.id ORDER BY t.id"
            ).fetchall()
            start, end = conn.execute(
                "SELECT MIN(timestamp), MAX(timestamp) FROM messages"
            ).fetchone()
        finally:
            conn.close()
    except sqlite3.Error as err:
        raise BagError(f"cannot recover '{file}': {err}") from None
    journal = file.with_name(file.name + "-journal")
    if journal.exists():
        with open(journal, "rb") as fh:
            hot = fh.read(8) == bytes.fromhex("d9d505f920a163d7")
        if not hot:  # rolled back above: its header is zeroed, the file is garbage now
            journal.unlink()
    yaml = YAML(typ="safe")
    topics = []
    for _, name, msgtype, fmt, qos, digest, count in rows:
        try:
            qos_list = yaml.load(qos) if qos else []
        except Exception:
            qos_list = []
        topics.append(_topic_entry(name, msgtype, fmt, qos_list or [], digest, count))
    _write_metadata(bag, "sqlite3", file, topics, start or 0, end or 0)


def _lock_held(directory: Path) -> bool:
    """True while a live recorder holds the directory's lock file."""
    lock = directory / LOCK_NAME
    if not lock.exists():
        return False
    try:
        fd = os.open(lock, os.O_RDONLY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as err:
        if err.errno in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
            return True
        return False
    finally:
        os.close(fd)
    return False


def _storage_files(bag: Path) -> list[Path]:
    return sorted(p for p in bag.iterdir() if p.suffix in (".mcap", ".db3") and p.is_file())


def _mcap_complete(file: Path) -> bool:
    try:
        with open(file, "rb") as fh:
            fh.seek(0, os.SEEK_END)
            if fh.tell() < 8 + 37:
                return False
            fh.seek(-8, os.SEEK_END)
            return fh.read(8) == _MAGIC
    except OSError:
        return False


def needs_recovery(bag: str | Path) -> bool:
    """True for a bag directory a killed recording left (no metadata.yaml or no MCAP footer)."""
    bag = Path(bag)
    files = _storage_files(bag)
    if not files:
        return False
    if not (bag / "metadata.yaml").exists():
        return True
    return any(f.suffix == ".mcap" and not _mcap_complete(f) for f in files)


def recover_bag(path: str | Path) -> list[Path]:
    """Make the bag (or split container) at `path` readable after a crash; returns the bag
    directories that were repaired (empty when nothing was needed).

    Idempotent. Refuses (BagError) while a recorder still holds the bag's lock.
    """
    path = Path(path)
    if not path.is_dir():
        raise BagError(f"bag '{path}' does not exist or is not a directory")
    if _lock_held(path):
        raise BagError(f"bag '{path}' is still being recorded; stop the recorder first")
    repaired = []
    parts = _split_parts(path)
    for bag in parts if parts else [path]:
        if bag != path and _lock_held(bag):
            raise BagError(f"bag '{bag}' is still being recorded; stop the recorder first")
        if not needs_recovery(bag):
            continue
        files = _storage_files(bag)
        if len(files) != 1:
            raise BagError(
                f"cannot recover '{bag}': expected one storage file, found {len(files)}"
            )
        try:
            if files[0].suffix == ".mcap":
                _recover_mcap(bag, files[0])
            else:
                _recover_sqlite(bag, files[0])
        except OSError as err:
            raise BagError(f"cannot recover bag '{bag}': {_os_reason(err)}") from None
        repaired.append(bag)
    for bag in [path, *parts]:
        lock = bag / LOCK_NAME
        if lock.exists():
            try:
                lock.unlink()
            except OSError:
                pass
    return repaired


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------


def _is_bag(path: Path) -> bool:
    return (path / "metadata.yaml").exists() or bool(_storage_files(path))


def _split_parts(path: Path) -> list[Path]:
    """Bag directories inside a split container (none if `path` is a bag itself)."""
    if _is_bag(path):
        return []
    return sorted(p for p in path.iterdir() if p.is_dir() and _is_bag(p))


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
        if _is_bag(p):
            out.append(p)
            continue
        parts = _split_parts(p)
        if not parts:
            raise BagError(f"'{p}' is not a rosbag2 bag (no metadata.yaml or storage file)")
        out.extend(parts)
    if not out:
        raise BagError("no bag given")
    return out


@dataclass(frozen=True)
class Series:
    """One topic of one or more bags as arrays.

    t (k,) seconds on the common axis (bag receive time, 0 = start of the first bag);
    values (k, len(names)); bag_index (k,) which of `bags` each row came from;
    bag_start (len(bags),) where each bag starts on the t axis.
    """

    role: str
    topic: str
    msgtype: str
    names: tuple[str, ...]
    t: np.ndarray
    values: np.ndarray
    bags: tuple[str, ...]
    bag_index: np.ndarray
    bag_start: np.ndarray

    @property
    def bag(self) -> str:
        """The source bag when the series comes from one bag (ValueError otherwise)."""
        if len(self.bags) != 1:
            raise ValueError(f"series spans {len(self.bags)} bags; use bags and bag_index")
        return self.bags[0]

    def column(self, name: str) -> np.ndarray:
        """Values of one channel."""
        if name not in self.names:
            raise KeyError(f"{self.role} has no channel '{name}' (has {', '.join(self.names)})")
        return self.values[:, self.names.index(name)]

    def window(self, start: float, stop: float, bag: int = 0) -> Series:
        """Rows with start <= t - bag_start[bag] < stop from bag number `bag` of `bags`."""
        rel = self.t - self.bag_start[bag]
        keep = (self.bag_index == bag) & (rel >= start) & (rel < stop)
        return Series(
            self.role,
            self.topic,
            self.msgtype,
            self.names,
            self.t[keep],
            self.values[keep],
            self.bags,
            self.bag_index[keep],
            self.bag_start,
        )

    def __len__(self) -> int:
        return int(self.t.size)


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
    if _lock_held(bag) or (bag.parent != bag and _lock_held(bag.parent)):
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


def bag_start_times(bag_paths: Iterable[str | Path]) -> dict[str, float]:
    """Start of each bag on the t axis of `read_series` [s], by bag directory."""
    return {info.path: info.offset for info in bag_infos(bag_paths)}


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


# --------------------------------------------------------------------------------------------
# Command line: python -m deepc_ros.bagio {recover,info} BAG ...
# --------------------------------------------------------------------------------------------


def main(argv=None) -> int:
    """`recover` makes bags left by a killed recording readable; `info` summarises bags."""
    parser = argparse.ArgumentParser(prog="python -m deepc_ros.bagio", description=main.__doc__)
    sub = parser.add_subparsers(dest="cmd", required=True)
    sub.add_parser("recover", help="repair bags a killed recording left").add_argument(
        "bags", nargs="+"
    )
    sub.add_parser("info", help="start, duration and topics of bags").add_argument(
        "bags", nargs="+"
    )
    args = parser.parse_args(argv)
    try:
        if args.cmd == "recover":
            for bag in args.bags:
                fixed = recover_bag(bag)
                print(f"{bag}: " + (f"recovered {len(fixed)} bag(s)" if fixed else "complete"))
        else:
            for info in bag_infos(args.bags):
                print(f"{info.path}: {info.duration:.2f} s from t={info.offset:.2f} s")
                for topic, (msgtype, count) in sorted(info.topics.items()):
                    print(f"  {topic:32s} {msgtype:36s} {count:7d}")
    except BagError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
