"""Records and the reader protocol shared by every log container."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from pathlib import Path
from types import TracebackType
from typing import Any, NamedTuple, Protocol, TypeVar

_Self = TypeVar("_Self", bound="Closeable")


class Closeable:
    """A context manager that calls `close()` on exit."""

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self: _Self) -> _Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


class LogMessage(NamedTuple):
    """One message of a log, in log-time order.

    `message` is the decoded message (attribute access for ROS and protobuf, a dict for JSON),
    or the raw bytes when read with ``decode=False``; `header_stamp_ns` is then None.
    """

    topic: str
    msgtype: str
    log_time_ns: int
    header_stamp_ns: int | None
    message: Any


class TopicInfo(NamedTuple):
    """A topic as the container declares it."""

    topic: str
    msgtype: str
    encoding: str


class LogReader(Protocol):
    """What every container reader offers; open one with `drivelog.open_log`."""

    path: Path

    @property
    def damage(self) -> str | None:
        """Set once a read skipped or stopped at damage in the file: what was lost, in words.

        Readers only record it; whoever reads a log for a user reports it (info, ingest, view).
        """
        ...

    def topics(self) -> dict[str, TopicInfo]:
        """Map each topic to its type and encoding."""
        ...

    @property
    def indexed(self) -> bool:
        """Whether a log-time range can be read without reading what comes before it."""
        ...

    def messages(
        self,
        topics: Iterable[str] | None = None,
        *,
        decode: bool = True,
        start_ns: int | None = None,
        end_ns: int | None = None,
    ) -> Iterator[LogMessage]:
        """Yield the messages of `topics` (all when None) in log-time order.

        `start_ns` and `end_ns` bound the log time to [start_ns, end_ns).
        """
        ...

    def time_span_ns(self) -> tuple[int, int] | None:
        """First and last log time of the log's messages; None if it has none."""
        ...

    def close(self) -> None:
        """Release the files."""
        ...

    def __enter__(self) -> LogReader: ...

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None: ...


def stamp_to_ns(stamp: Any) -> int | None:
    """Read a ROS time (sec/nanosec, secs/nsecs), protobuf Timestamp or JSON {sec, nsec}."""
    for sec_name, nsec_name in (("sec", "nanosec"), ("secs", "nsecs"), ("seconds", "nanos")):
        if isinstance(stamp, dict):
            sec, nsec = stamp.get(sec_name), stamp.get(nsec_name, stamp.get("nsec"))
        else:
            sec, nsec = getattr(stamp, sec_name, None), getattr(stamp, nsec_name, None)
        if sec is not None and nsec is not None:
            return int(sec) * 1_000_000_000 + int(nsec)
    return None


def header_stamp_ns(message: Any) -> int | None:
    """The header stamp of a decoded message, when it has one.

    ROS messages carry ``header.stamp``; Foxglove schemas carry ``timestamp``. A zero stamp is
    treated as absent: recorders write it when the publisher never set one.
    """
    for name in ("header", "timestamp"):
        value = message.get(name) if isinstance(message, dict) else getattr(message, name, None)
        if value is None:
            continue
        if name == "header":
            value = value.get("stamp") if isinstance(value, dict) else getattr(value, "stamp", None)
        stamp = stamp_to_ns(value) if value is not None else None
        if stamp:
            return stamp
    return None


def get_field(message: Any, path: str) -> Any:
    """Follow a dotted field path (``twist.twist.linear.x``) into a decoded message."""
    value = message
    for part in path.split("."):
        value = value[part] if isinstance(value, dict) else getattr(value, part)
    return value


def number_fields(message: Any, prefix: str = "", depth: int = 5) -> list[str]:
    """The dotted paths of a decoded message's number fields (what a profile's `field` may
    name), nested messages followed `depth` deep; arrays and strings left out."""
    if isinstance(message, dict):
        items = list(message.items())
    elif hasattr(message, "__dataclass_fields__"):
        items = [(name, getattr(message, name)) for name in message.__dataclass_fields__]
    elif hasattr(message, "__slots__"):
        items = [(name, getattr(message, name, None)) for name in message.__slots__]
    else:
        return []
    paths = []
    for name, value in items:
        path = f"{prefix}{name}"
        if isinstance(value, bool | int | float) and not isinstance(value, str):
            paths.append(path)
        elif depth > 1 and not isinstance(value, str | bytes | list | tuple):
            paths += number_fields(value, f"{path}.", depth - 1)
    return paths


def log_size_bytes(path: Path) -> int:
    """Bytes on disk of a log file or bag folder."""
    if path.is_dir():
        return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
    return path.stat().st_size
