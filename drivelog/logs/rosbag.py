"""ROS 1 bags and ROS 2 bags (sqlite3 or MCAP storage, split, with or without metadata.yaml)."""

from __future__ import annotations

import heapq
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

from rosbags.interfaces import Connection, MessageDefinitionFormat
from rosbags.rosbag1 import Reader as Reader1
from rosbags.rosbag2 import Reader as Reader2
from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from drivelog.errors import LogError
from drivelog.logs.base import Closeable, LogMessage, TopicInfo, header_stamp_ns

Reader = Reader1 | Reader2


#: ROS 2 bags store times as sqlite INTEGERs; a bound past them would overflow the query.
INT64_MAX = 2**63 - 1


def _first_line(err: BaseException, limit: int = 160) -> str:
    """The error's first line, cut short: rosbags quotes a damaged metadata.yaml whole."""
    text = " ".join(str(a) for a in err.args) or type(err).__name__
    line = text.strip().splitlines()[0] if text.strip() else type(err).__name__
    return line if len(line) <= limit else line[: limit - 3] + "..."


def _storage_paths(path: Path) -> list[Path]:
    """The storage files of a ROS 2 bag folder that has no metadata.yaml, in name order."""
    files = sorted(path.glob("*.db3")) + sorted(path.glob("*.mcap"))
    if not files:
        raise LogError(f"{path}: a folder with neither metadata.yaml nor .db3/.mcap files")
    return files


class RosbagLog(Closeable):
    """Reads a ROS 1 `.bag`, or a ROS 2 bag folder or storage file, through `rosbags`.

    Type definitions are compiled per message type on first decode, so a bag holding one type
    the decoder rejects still lists its topics and decodes the others.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self.damage: str | None = None
        self.ros1 = path.suffix == ".bag"
        if self.ros1 or path.is_file() or (path / "metadata.yaml").exists():
            paths = [path]
        else:
            paths = _storage_paths(path)
        self._readers: list[Reader] = []
        try:
            for p in paths:
                reader: Reader = Reader1(p) if self.ros1 else Reader2(p)
                reader.open()
                self._readers.append(reader)
        except Exception as err:  # rosbags raises its own errors and OSErrors alike
            self.close()
            raise LogError(f"{path}: cannot open the bag: {_first_line(err)}") from err
        self._typestore = get_typestore(Stores.EMPTY)
        self._fallback = get_typestore(Stores.ROS1_NOETIC if self.ros1 else Stores.ROS2_HUMBLE)
        self._deserializers: dict[str, Callable[[bytes], Any]] = {}

    def _connections(self) -> list[Connection]:
        return [c for r in self._readers for c in r.connections]

    def topics(self) -> dict[str, TopicInfo]:
        out: dict[str, TopicInfo] = {}
        for conn in self._connections():
            encoding = "ros1" if self.ros1 else getattr(conn.ext, "serialization_format", "cdr")
            out[conn.topic] = TopicInfo(conn.topic, conn.msgtype, encoding)
        return out

    indexed = True  # rosbags reads a time range through the bag's index or database

    def time_span_ns(self) -> tuple[int, int] | None:
        spans = [(r.start_time, r.end_time) for r in self._readers if r.message_count]
        if not spans:
            return None
        # rosbags reports the end as one past the last message.
        return min(s for s, _ in spans), max(e for _, e in spans) - 1

    def messages(
        self,
        topics: Iterable[str] | None = None,
        *,
        decode: bool = True,
        start_ns: int | None = None,
        end_ns: int | None = None,
    ) -> Iterator[LogMessage]:
        if not self._readers:
            raise LogError(f"{self.path}: the log is closed")
        wanted = None if topics is None else set(topics)
        if end_ns is not None and end_ns > INT64_MAX:  # past a bag's times: to its end
            end_ns = None
        streams = []
        for reader in self._readers:
            conns = [c for c in reader.connections if wanted is None or c.topic in wanted]
            if conns:
                stream = reader.messages(connections=conns, start=start_ns, stop=end_ns)
                streams.append(self._guarded(stream))
        for conn, time_ns, raw in heapq.merge(*streams, key=lambda item: item[1]):
            if not decode:
                yield LogMessage(conn.topic, conn.msgtype, time_ns, None, bytes(raw))
                continue
            message = self._deserialize(conn, raw)
            yield LogMessage(conn.topic, conn.msgtype, time_ns, header_stamp_ns(message), message)

    def _guarded(
        self, stream: Iterator[tuple[Connection, int, bytes]]
    ) -> Iterator[tuple[Connection, int, bytes]]:
        """Stop a storage stream at damage, keeping what came before it."""
        try:
            yield from stream
        except Exception as err:  # a damaged chunk or database page, from any of the storages
            self.damage = f"{self.path}: damaged, reading stopped there ({_first_line(err)})"

    def _deserialize(self, conn: Connection, raw: bytes) -> Any:
        deserialize = self._deserializers.get(conn.msgtype)
        if deserialize is None:
            deserialize = self._deserializers[conn.msgtype] = self._make_deserializer(conn)
        try:
            return deserialize(raw)
        except Exception as err:  # a message that does not match its definition
            raise LogError(
                f"{self.path}: topic {conn.topic}: cannot decode a {conn.msgtype} message "
                f"({_first_line(err)})"
            ) from err

    def _make_deserializer(self, conn: Connection) -> Callable[[bytes], Any]:
        store = self._typestore
        try:
            if conn.msgdef.format == MessageDefinitionFormat.MSG:
                store.register(get_types_from_msg(conn.msgdef.data, conn.msgtype))
            elif conn.msgdef.format == MessageDefinitionFormat.IDL:
                store.register(get_types_from_idl(conn.msgdef.data))
            elif conn.msgtype in self._fallback.fielddefs:
                store = self._fallback
            else:
                raise LogError(
                    f"{self.path}: topic {conn.topic}: the bag has no definition of "
                    f"{conn.msgtype} and it is not a standard ROS type"
                )
        except LogError:
            raise
        except Exception as err:  # the type-definition parser rejects the definition
            raise LogError(
                f"{self.path}: topic {conn.topic}: cannot read the definition of "
                f"{conn.msgtype}: {_first_line(err)}"
            ) from err
        return _bind(store, conn.msgtype, self.ros1)

    def close(self) -> None:
        for reader in self._readers:
            if getattr(reader, "is_open", True):
                reader.close()
        self._readers = []


def _bind(store: Typestore, msgtype: str, ros1: bool) -> Callable[[bytes], Any]:
    if ros1:
        return lambda raw: store.deserialize_ros1(raw, msgtype)
    return lambda raw: store.deserialize_cdr(raw, msgtype)
