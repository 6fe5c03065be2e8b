"""Crash-safe recording of rosbag2 bags (`BagRecorder`, used by the `data_collector` node).

A rosbags `Writer` (format version 9, MCAP by default, sqlite3 as option) fed with
already-serialized CDR messages. rosbags' MCAP writer buffers up to 1 MiB per chunk and writes
the index and metadata.yaml only on close, so a killed recorder would lose minutes of 20 Hz data
and leave a file no reader opens. The recorder therefore closes the pending chunk and flushes
(and fsyncs) the file every `flush_period` (0.5 s by default, wall time, and whenever the
pending chunk spans that much bag time); sqlite3 commits at the same pace. After `kill -9` at
most the last flush period is missing, and `deepc_ros.bagio.repair` makes the rest readable.
While recording, the writer holds the lock file `LOCK_NAME`, so nobody repairs a live bag.

Layout: one bag directory ``OUT/`` with ``OUT/OUT.mcap`` (or ``.db3``) and metadata.yaml. With
`split_duration` > 0, ``OUT/`` holds consecutive complete bags ``OUT/OUT_0000/``, ...
"""

from __future__ import annotations

import fcntl
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

from deepc_ros.bagio.common import BAG_VERSION, LOCK_NAME, BagError, os_reason, typestore
from deepc_ros.bagio.repair import recover_bag

#: Topics the data_collector records by default (missing ones are simply not recorded).
RECORD_TOPICS: tuple[str, ...] = (
    "joint_states",
    "shovel_position",
    "imu",
    "joint_velocity_commands",
    "reference_point",
    "/diagnostics",
)
STORAGES: tuple[str, ...] = ("mcap", "sqlite3")
_STORAGE_PLUGIN = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}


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
                raise BagError(f"cannot create bag '{path}': {os_reason(err)}") from None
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
            raise BagError(f"cannot lock bag '{directory}': {os_reason(err)}") from None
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
            self._failed = f"cannot {what} bag '{bag}': {os_reason(err)}"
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
