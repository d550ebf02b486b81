"""MCAP files: ROS 2 CDR, protobuf and JSON encodings, indexed or not, whole or truncated."""

from __future__ import annotations

import json
import logging
import struct
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import IO, Any

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.summary import Summary

from drivelog.errors import LogError
from drivelog.logs.base import Closeable, LogMessage, TopicInfo, header_stamp_ns

log = logging.getLogger(__name__)

MCAP_MAGIC = b"\x89MCAP0\r\n"

#: What a damaged file raises from inside the mcap library: bad records, bad lengths, bad
#: compression. Any of them ends the salvage at the damage.
_DAMAGE_ERRORS: tuple[type[Exception], ...] = (McapError, struct.error, ValueError, EOFError)


def _json_decoder(data: bytes) -> Any:
    return json.loads(data)


def _decoder_factories() -> list[Any]:
    # Imported here: each pulls in a schema compiler that only some logs need.
    from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory
    from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory

    return [Ros2DecoderFactory(), ProtobufDecoderFactory()]


def _indexed_summary(summary: Summary | None) -> Summary | None:
    """The summary, if the seeking reader can use it to read every message in time order.

    A chunk index with channels or schemas missing from the summary makes `SeekingReader` fail
    on a message of an unknown channel; such files are read as a stream instead.
    """
    if summary is None or not summary.chunk_indexes or not summary.channels:
        return None
    used: set[int] = set()
    for chunk_index in summary.chunk_indexes:
        used.update(chunk_index.message_index_offsets)
    if summary.statistics is not None:
        used.update(summary.statistics.channel_message_counts)
    schemas = {c.schema_id for c in summary.channels.values()} - {0}
    complete = used <= set(summary.channels) and schemas <= set(summary.schemas)
    return summary if complete else None


class McapLog(Closeable):
    """Reads one `.mcap` file.

    A file with a usable chunk index is read through the index, chunk by chunk in time order.
    Any other file (no summary, partial summary, truncated) is read as a stream in two passes:
    the first finds every message's log time, the second yields them in time order through a
    reorder buffer only as large as the file is out of order.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self.damage: str | None = None
        self._closed = False
        self._decoders: dict[int, Callable[[bytes], Any]] = {}
        self._factories: list[Any] | None = None
        self._summary: Summary | None = None
        self._scan: _StreamScan | None = None
        with self._open() as stream:
            if stream.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                raise LogError(f"{path}: not a readable MCAP file (it does not start as one)")
            stream.seek(0)
            try:
                self._summary = _indexed_summary(SeekingReader(stream).get_summary())
            except _DAMAGE_ERRORS:  # no footer or summary: truncated or still being written
                self._summary = None

    def _open(self) -> IO[bytes]:
        """A handle of its own for each pass, so that two iterations never share a position."""
        if self._closed:
            raise LogError(f"{self.path}: the log is closed")
        return self.path.open("rb")

    def _channels(self) -> tuple[dict[int, Channel], dict[int, Schema]]:
        if self._summary is not None:
            return self._summary.channels, self._summary.schemas
        scan = self._stream_scan()
        return scan.channels, scan.schemas

    def _stream_scan(self) -> _StreamScan:
        if self._scan is None:
            with self._open() as stream:
                self._scan = _StreamScan(self.path, stream)
            self.damage = self._scan.damage
            if self.damage:
                log.warning("%s", self.damage)
        return self._scan

    def topics(self) -> dict[str, TopicInfo]:
        channels, schemas = self._channels()
        out: dict[str, TopicInfo] = {}
        for channel in channels.values():
            schema = schemas.get(channel.schema_id)
            out[channel.topic] = TopicInfo(
                channel.topic, schema.name if schema else "", channel.message_encoding
            )
        return out

    @property
    def indexed(self) -> bool:
        return self._summary is not None

    def time_span_ns(self) -> tuple[int, int] | None:
        stats = self._summary.statistics if self._summary is not None else None
        if stats is not None and stats.message_count:
            return stats.message_start_time, stats.message_end_time
        if self._summary is not None:
            starts = [c.message_start_time for c in self._summary.chunk_indexes]
            ends = [c.message_end_time for c in self._summary.chunk_indexes]
            return (min(starts), max(ends)) if starts else None
        times = self._stream_scan().log_times
        return (int(times.min()), int(times.max())) if len(times) else None

    def messages(
        self,
        topics: Iterable[str] | None = None,
        *,
        decode: bool = True,
        start_ns: int | None = None,
        end_ns: int | None = None,
    ) -> Iterator[LogMessage]:
        for schema, channel, message in self.records(topics, start_ns, end_ns):
            msgtype = schema.name if schema is not None else ""
            if not decode:
                yield LogMessage(channel.topic, msgtype, message.log_time, None, message.data)
                continue
            decoded = self._decode(schema, channel, message)
            yield LogMessage(
                channel.topic, msgtype, message.log_time, header_stamp_ns(decoded), decoded
            )

    def records(
        self,
        topics: Iterable[str] | None = None,
        start_ns: int | None = None,
        end_ns: int | None = None,
    ) -> Iterator[tuple[Schema | None, Channel, Message]]:
        """Yield the raw MCAP records (schema, channel, message) in log-time order."""
        wanted = None if topics is None else set(topics)
        if self._summary is not None:
            return self._indexed(wanted, start_ns, end_ns)
        return self._streamed(wanted, start_ns, end_ns)

    def _indexed(
        self, wanted: set[str] | None, start_ns: int | None, end_ns: int | None
    ) -> Iterator[tuple[Schema | None, Channel, Message]]:
        try:
            with self._open() as stream:
                yield from SeekingReader(stream).iter_messages(
                    topics=wanted, log_time_order=True, starting_at=start_ns, ending_before=end_ns
                )
        except _DAMAGE_ERRORS as err:
            self.damage = f"{self.path}: damaged chunk, reading stopped there ({err})"
            log.warning("%s", self.damage)

    def _streamed(
        self, wanted: set[str] | None, start_ns: int | None, end_ns: int | None
    ) -> Iterator[tuple[Schema | None, Channel, Message]]:
        scan = self._stream_scan()
        keep = np.ones(len(scan.log_times), dtype=bool)
        if wanted is not None:
            ids = [cid for cid, ch in scan.channels.items() if ch.topic in wanted]
            keep = np.isin(scan.channel_ids, ids)
        if start_ns is not None:
            keep &= scan.log_times >= start_ns
        if end_ns is not None:
            keep &= scan.log_times < end_ns
        times = scan.log_times[keep]
        # rank[i]: place of the i-th kept message (file order) in time order (stable on ties).
        rank = np.empty(len(times), dtype=np.int64)
        rank[np.argsort(times, kind="stable")] = np.arange(len(times))
        pending: dict[int, tuple[Schema | None, Channel, Message]] = {}
        next_rank = 0
        index = 0
        with self._open() as stream:
            for position, record in enumerate(scan.records(stream)):
                if not keep[position]:
                    continue
                pending[int(rank[index])] = record
                index += 1
                while next_rank in pending:
                    yield pending.pop(next_rank)
                    next_rank += 1

    def _decode(self, schema: Schema | None, channel: Channel, message: Message) -> Any:
        decoder = self._decoders.get(channel.id)
        if decoder is None:
            decoder = self._decoders[channel.id] = self._make_decoder(schema, channel)
        try:
            return decoder(message.data)
        except Exception as err:  # the decoders raise anything from struct to KeyError
            raise LogError(
                f"{self.path}: topic {channel.topic}: cannot decode a "
                f"{schema.name if schema else 'schemaless'} message ({err})"
            ) from err

    def _make_decoder(self, schema: Schema | None, channel: Channel) -> Callable[[bytes], Any]:
        if channel.message_encoding == "json":
            return _json_decoder
        if self._factories is None:
            self._factories = _decoder_factories()
        for factory in self._factories:
            try:
                decoder = factory.decoder_for(channel.message_encoding, schema)
            except Exception as err:  # a schema the factory cannot compile
                raise LogError(
                    f"{self.path}: topic {channel.topic}: cannot read the schema of "
                    f"{schema.name if schema else '?'} ({err})"
                ) from err
            if decoder is not None:
                return decoder
        schema_note = f"schema encoding '{schema.encoding}'" if schema else "no schema"
        raise LogError(
            f"{self.path}: topic {channel.topic}: cannot decode message encoding "
            f"'{channel.message_encoding}' with {schema_note}; drivelog decodes cdr (ros2msg), "
            "protobuf and json"
        )

    def close(self) -> None:
        self._closed = True


class _StreamScan:
    """One streaming pass over a file: its channels, and each message's time and channel."""

    def __init__(self, path: Path, stream: IO[bytes]) -> None:
        self.channels: dict[int, Channel] = {}
        self.schemas: dict[int, Schema] = {}
        self.damage: str | None = None
        times: list[int] = []
        channel_ids: list[int] = []
        try:
            for record in StreamReader(stream, skip_magic=False).records:
                if isinstance(record, Schema):
                    self.schemas[record.id] = record
                elif isinstance(record, Channel):
                    self.channels[record.id] = record
                elif isinstance(record, Message):
                    if record.channel_id not in self.channels:
                        raise McapError(f"message on unknown channel {record.channel_id}")
                    times.append(record.log_time)
                    channel_ids.append(record.channel_id)
        except _DAMAGE_ERRORS as err:
            reason = str(err) or type(err).__name__
            span = (max(times) - min(times)) / 1e9 if times else 0.0
            self.damage = (
                f"{path}: truncated or damaged ({reason}); salvaged {len(times)} messages "
                f"({span:.1f} s of log), what followed the damage is lost"
            )
        self.log_times = np.asarray(times, dtype=np.int64)
        self.channel_ids = np.asarray(channel_ids, dtype=np.int64)

    def records(self, stream: IO[bytes]) -> Iterator[tuple[Schema | None, Channel, Message]]:
        """Yield the messages the scan found, in file order, stopping where the scan stopped."""
        remaining = len(self.log_times)
        if remaining == 0:
            return
        channels: dict[int, Channel] = {}
        schemas: dict[int, Schema] = {}
        for record in StreamReader(stream, skip_magic=False).records:
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message):
                channel = channels[record.channel_id]
                yield schemas.get(channel.schema_id), channel, record
                remaining -= 1
                if remaining == 0:
                    return
