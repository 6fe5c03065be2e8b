"""Repair of bags a killed recording left (`recover_bag`, `needs_recovery`).

A bag without metadata.yaml (or with an MCAP file lacking its footer) is what a killed
recording leaves. The MCAP file is rewritten from its valid prefix (every complete chunk whose
checksum holds, with fresh message indexes, a summary section and a footer) and metadata.yaml
is written, so rosbags' `AnyReader`, ros2 bag and any MCAP reader open it; a sqlite3 bag gets
its half-done transaction rolled back and a metadata.yaml. Every reader of this package does
this automatically; by hand: ``python -m deepc_ros.bagio recover BAG``. A bag still being
recorded (its writer holds the lock file) is never touched.
"""

from __future__ import annotations

import os
import sqlite3
import struct
from collections import defaultdict
from dataclasses import dataclass, field
from io import BytesIO, StringIO
from pathlib import Path

from rosbags.rosbag2.metadata import dump_qos_v9
from rosbags.rosbag2.storage_mcap import decompress, get_qos
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from ruamel.yaml import YAML

from deepc_ros.bagio.common import (
    BAG_VERSION,
    LOCK_NAME,
    BagError,
    lock_held,
    os_reason,
    split_parts,
    storage_files,
)

_MAGIC = b"\x89MCAP0\r\n"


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
        "custom_data": {"recovered_by": "deepc_ros.bagio.repair.recover_bag"},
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
    files = storage_files(bag)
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
    if lock_held(path):
        raise BagError(f"bag '{path}' is still being recorded; stop the recorder first")
    repaired = []
    parts = split_parts(path)
    for bag in parts if parts else [path]:
        if bag != path and lock_held(bag):
            raise BagError(f"bag '{bag}' is still being recorded; stop the recorder first")
        if not needs_recovery(bag):
            continue
        files = storage_files(bag)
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
            raise BagError(f"cannot recover bag '{bag}': {os_reason(err)}") from None
        repaired.append(bag)
    for bag in [path, *parts]:
        lock = bag / LOCK_NAME
        if lock.exists():
            try:
                lock.unlink()
            except OSError:
                pass
    return repaired
