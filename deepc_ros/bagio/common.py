"""What the recorder, the repair and the reader of bags share: the error, the typestore, the
bag layout (a bag directory, or a split container of bag directories) and the recording lock."""

from __future__ import annotations

import errno
import fcntl
import os
from pathlib import Path

from rosbags.typesys import Stores, get_typestore

#: Lock file a live recorder holds (flock) in its bag directory.
LOCK_NAME = ".recording.lock"
#: rosbag2 metadata format version written and repaired.
BAG_VERSION = 9


class BagError(ValueError):
    """A bag that cannot be written or read: one message naming the bag and the problem."""


_TYPESTORE = None


def typestore():
    """The ROS 2 Jazzy typestore (message definitions and hashes of the standard types)."""
    global _TYPESTORE
    if _TYPESTORE is None:
        _TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
    return _TYPESTORE


def os_reason(err: OSError) -> str:
    """The short reason of an OSError ("No space left on device")."""
    return err.strerror or str(err)


def lock_held(directory: Path) -> bool:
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


def storage_files(bag: Path) -> list[Path]:
    """The storage files (.mcap, .db3) of a bag directory, sorted."""
    return sorted(p for p in bag.iterdir() if p.suffix in (".mcap", ".db3") and p.is_file())


def is_bag(path: Path) -> bool:
    """True for a bag directory (metadata.yaml or a storage file in it)."""
    return (path / "metadata.yaml").exists() or bool(storage_files(path))


def split_parts(path: Path) -> list[Path]:
    """Bag directories inside a split container (none if `path` is a bag itself)."""
    if is_bag(path):
        return []
    return sorted(p for p in path.iterdir() if p.is_dir() and is_bag(p))
