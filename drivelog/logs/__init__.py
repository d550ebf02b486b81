"""Every log container behind one reader: `open_log(path)`."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from drivelog.errors import LogError
from drivelog.logs.base import LogMessage, LogReader, TopicInfo, get_field, log_size_bytes
from drivelog.logs.comma2k19 import Comma2k19Log, is_segment
from drivelog.logs.mcap import McapLog
from drivelog.logs.rosbag import RosbagLog


def _folder(path: Path) -> LogReader:
    """A folder: a comma2k19 segment (its raw CAN arrays), else a ROS 2 bag."""
    return Comma2k19Log(path) if is_segment(path) else RosbagLog(path)


#: Container kind, by file suffix ("/" for a folder), to the reader class that reads it.
READERS: dict[str, Callable[[Path], LogReader]] = {
    ".mcap": McapLog,
    ".bag": RosbagLog,
    ".db3": RosbagLog,
    "/": _folder,
}


def open_log(path: str | Path) -> LogReader:
    """Open an `.mcap` file, a ROS 1 `.bag`, a ROS 2 bag (folder or `.db3` file), or a
    comma2k19 segment folder (`drivelog.logs.comma2k19`).

    Raises:
        LogError: the path is missing, of an unknown kind, or not a readable log.
    """
    path = Path(path)
    if not path.exists():
        raise LogError(f"{path}: no such file or folder")
    kind = "/" if path.is_dir() else path.suffix.lower()
    reader = READERS.get(kind)
    if reader is None:
        known = ", ".join(k for k in READERS if k != "/")
        raise LogError(
            f"{path}: unknown log kind '{kind}'; drivelog reads {known}, bag folders and "
            "comma2k19 segments"
        )
    if path.is_file() and path.stat().st_size == 0:
        raise LogError(f"{path}: the file is empty")
    return reader(path)


__all__ = [
    "READERS",
    "LogMessage",
    "LogReader",
    "TopicInfo",
    "get_field",
    "log_size_bytes",
    "open_log",
]
