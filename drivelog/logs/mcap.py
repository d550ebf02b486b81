"""MCAP files: ROS 2 CDR, protobuf and JSON encodings, indexed or not, whole or truncated."""

from __future__ import annotations

import heapq
import io
import json
import struct
import zlib
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import IO, Any

import lz4.frame
import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, DataEnd, Footer, Message, MessageIndex, Schema
from mcap.stream_reader import CRCValidationError, StreamReader
from mcap.summary import Summary

from drivelog.errors import LogError
from drivelog.logs.base import Closeable, LogMessage, TopicInfo, header_stamp_ns
from drivelog.logs.can_frame import can_frame_decoder, is_can_frame

MCAP_MAGIC = b"\x89MCAP0\r\n"

# Damage: every read of the container catches Exception. Besides the mcap library's own errors
# and a chunk or data section that fails its CRC (CRCValidationError, checked on every read),
# damaged bytes surface as whatever the parser meets first: a short struct, a zstd or lz4 frame
# that fails its own check (zstandard.ZstdError, RuntimeError), a length too large to allocate
# (OverflowError, MemoryError), a record on a channel never declared (KeyError). Any of them
# ends the salvage at the damage. Decoding a message is not reading the container: its errors
# are LogErrors that name the topic (McapLog._decode).


def _json_decoder(data: bytes) -> Any:
    return json.loads(data)


def _is_can_frame(schema: Schema | None, channel: Channel) -> bool:
    """Whether a channel's messages are the CDR CAN frames that drivelog reads itself."""
    if schema is None or channel.message_encoding != "cdr" or schema.encoding != "ros2msg":
        return False
    return is_can_frame(schema.name, schema.data.decode(errors="replace"))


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
        self._losses = _Losses(path)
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
                summary = SeekingReader(stream).get_summary()
            except Exception:  # no footer or summary: truncated, still being written, or damaged
                summary = None
            if summary is not None and not _summary_intact(stream):
                self._losses.note("its summary fails its CRC, so the file was read as a stream")
                summary = None
            self._summary = _indexed_summary(summary)

    @property
    def damage(self) -> str | None:
        return self._losses.text()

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
                self._scan = _StreamScan(stream, self._losses)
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
        """Read chunk by chunk through the index, merging chunks that overlap in time.

        A chunk is read only when the merge reaches its first log time, so memory holds the
        chunks that overlap, not the file. A damaged chunk is skipped: its messages are lost,
        those of every other chunk are read.
        """
        summary = self._summary
        assert summary is not None
        # (log time, 0 for a chunk / 1 for a message, chunk, place in chunk, item): a chunk sorts
        # before the messages of its first time, and ties keep file order, as mcap orders them.
        queue: list[tuple[int, int, int, int, Any]] = []
        for n, chunk_index in enumerate(summary.chunk_indexes):
            if start_ns is not None and chunk_index.message_end_time < start_ns:
                continue
            if end_ns is not None and chunk_index.message_start_time >= end_ns:
                continue
            topics = {summary.channels[c].topic for c in chunk_index.message_index_offsets}
            if wanted is not None and topics and not topics & wanted:
                continue
            queue.append((chunk_index.message_start_time, 0, n, -1, chunk_index))
        heapq.heapify(queue)
        with self._open() as stream:
            while queue:
                _, kind, n, _, item = heapq.heappop(queue)
                if kind == 1:
                    yield item
                    continue
                try:
                    stream.seek(item.chunk_start_offset + 1 + 8, io.SEEK_SET)
                    chunk = Chunk.read(ReadDataStream(stream))
                    _check_against_index(chunk, item)
                    records = _chunk_messages(chunk, summary.channels, summary.schemas)
                except Exception as err:  # damage (see the top of this module)
                    self._losses.skip(item.chunk_start_offset, item, err)
                    continue
                for k, (schema, channel, message) in enumerate(records):
                    if wanted is not None and channel.topic not in wanted:
                        continue
                    if start_ns is not None and message.log_time < start_ns:
                        continue
                    if end_ns is not None and message.log_time >= end_ns:
                        continue
                    heapq.heappush(queue, (message.log_time, 1, n, k, (schema, channel, message)))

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
            if decoder is not None and _is_can_frame(schema, channel):
                return can_frame_decoder(decoder)
            if decoder is not None:
                return decoder  # type: ignore[no-any-return]  # mcap's factories are untyped
        schema_note = f"schema encoding '{schema.encoding}'" if schema else "no schema"
        raise LogError(
            f"{self.path}: topic {channel.topic}: cannot decode message encoding "
            f"'{channel.message_encoding}' with {schema_note}; drivelog decodes cdr (ros2msg), "
            "protobuf and json"
        )

    def close(self) -> None:
        self._closed = True


class _Losses:
    """What reads of one file skipped or stopped at: the `damage` of its log, in words."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.chunks: dict[int, tuple[float, str]] = {}  # chunk offset: (seconds lost, reason)
        self.notes: list[str] = []

    def skip(self, offset: int, chunk: Any, err: Exception) -> None:
        """A damaged chunk (a Chunk or ChunkIndex record) whose messages are lost."""
        span = (chunk.message_end_time - chunk.message_start_time) / 1e9
        self.chunks.setdefault(offset, (span, _reason(err)))

    def note(self, text: str) -> None:
        if text not in self.notes:
            self.notes.append(text)

    def text(self) -> str | None:
        parts = list(self.notes)
        if self.chunks:
            lost = sum(span for span, _ in self.chunks.values())
            reasons = sorted({reason for _, reason in self.chunks.values()})
            parts.append(
                f"{len(self.chunks)} damaged chunk{'s' if len(self.chunks) > 1 else ''} "
                f"skipped ({'; '.join(reasons[:2])}): {lost:.1f} s of log lost"
            )
        return f"{self.path}: " + "; ".join(parts) if parts else None


def _reason(err: BaseException) -> str:
    return str(err).splitlines()[0] if str(err) else type(err).__name__


def _summary_intact(stream: IO[bytes]) -> bool:
    """Whether the summary section matches its CRC in the footer (0: none was written).

    The CRC covers the summary and the footer up to the CRC field: a flipped bit in the chunk
    index would otherwise send the reader to the wrong bytes or skip a chunk silently.
    """
    footer_at = stream.seek(0, io.SEEK_END) - len(MCAP_MAGIC) - (1 + 8 + 8 + 8 + 4)
    stream.seek(footer_at + 1 + 8)
    footer = Footer.read(ReadDataStream(stream))
    if footer.summary_crc == 0 or not 0 < footer.summary_start < footer_at:
        return bool(footer.summary_crc == 0)
    stream.seek(footer.summary_start)
    covered = stream.read(footer_at + 1 + 8 + 8 + 8 - footer.summary_start)
    return bool(zlib.crc32(covered) == footer.summary_crc)


def _check_against_index(chunk: Chunk, index: Any) -> None:
    """Raise if a chunk's header differs from its entry in the chunk index.

    A zeroed header also zeroes the chunk's CRC, which then reads as "none written": the
    chunk would parse as empty, and its messages would be lost without a word.
    """
    header = (
        chunk.message_start_time,
        chunk.message_end_time,
        chunk.compression,
        len(chunk.data),
        chunk.uncompressed_size,
    )
    indexed = (
        index.message_start_time,
        index.message_end_time,
        index.compression,
        index.compressed_size,
        index.uncompressed_size,
    )
    if header != indexed:
        raise McapError("the chunk's header does not match its chunk index entry")


_RECORD_HEAD = struct.Struct("<BQ")  # opcode, content length
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time


def _chunk_messages(
    chunk: Chunk, channels: dict[int, Channel], schemas: dict[int, Schema]
) -> list[tuple[Schema | None, Channel, Message]]:
    """A chunk's messages, after its CRC is checked; Schema and Channel records in it are added
    to `channels` and `schemas`. Raises on damage (the caller skips the chunk).

    The records are framed here with struct over the chunk's bytes, not by mcap's
    breakup_chunk, whose reading field by field through a stream was an eighth of ingest's
    work; a record that runs past the chunk's end is damage here (mcap returns it cut short).
    """
    data = _chunk_bytes(chunk)
    out = []
    at, end = 0, len(data)
    while at < end:
        if end - at < _RECORD_HEAD.size:
            raise McapError("a record's header runs past the end of its chunk")
        opcode, length = _RECORD_HEAD.unpack_from(data, at)
        at += _RECORD_HEAD.size
        if length > end - at:
            raise McapError("a record runs past the end of its chunk")
        if opcode == Opcode.MESSAGE:
            if length < _MESSAGE_HEAD.size:
                raise McapError("a message record shorter than its fields")
            channel_id, sequence, log_time, publish_time = _MESSAGE_HEAD.unpack_from(data, at)
            channel = channels.get(channel_id)
            if channel is None:
                raise McapError(f"message on unknown channel {channel_id}")
            body = data[at + _MESSAGE_HEAD.size : at + length]
            message = Message(channel_id, log_time, body, publish_time, sequence)
            out.append((schemas.get(channel.schema_id), channel, message))
        elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
            fields = ReadDataStream(io.BytesIO(data[at : at + length]))
            if opcode == Opcode.SCHEMA:
                schema = Schema.read(fields)
                schemas[schema.id] = schema
            else:
                channel = Channel.read(fields)
                channels[channel.id] = channel
        at += length  # any other record a chunk may hold is passed over, as mcap does
    return out


def _chunk_bytes(chunk: Chunk) -> bytes:
    """A chunk's records, decompressed, after their CRC is checked (0: none was written)."""
    if chunk.compression == "zstd":
        data = zstandard.decompress(chunk.data, chunk.uncompressed_size)
    elif chunk.compression == "lz4":
        data = lz4.frame.decompress(chunk.data)
    elif chunk.compression == "":
        data = chunk.data
    else:
        raise McapError(f"chunk compression {chunk.compression!r} is not supported")
    if chunk.uncompressed_crc != 0:
        crc = zlib.crc32(data)
        if crc != chunk.uncompressed_crc:
            raise CRCValidationError(chunk.uncompressed_crc, crc, chunk)
    return bytes(data)


class _StreamScan:
    """One streaming pass over a file: its channels, and each message's time and channel.

    A chunk that fails its CRC or cannot be decompressed is skipped (its messages are lost);
    damage to the framing between records ends the scan, keeping what came before.
    """

    def __init__(self, stream: IO[bytes], losses: _Losses) -> None:
        self.channels: dict[int, Channel] = {}
        self.schemas: dict[int, Schema] = {}
        self.skipped: set[int] = set()  # the chunks skipped, by their place among the chunks
        times: list[int] = []
        channel_ids: list[int] = []
        chunks = 0
        in_chunk: Counter[int] | None = None  # the last chunk read: its messages per channel
        try:
            for record in _stream_records(stream, validate_crcs=True):
                if isinstance(record, Chunk):
                    chunks += 1
                    in_chunk = None
                    try:
                        messages = _chunk_messages(record, self.channels, self.schemas)
                    except Exception as err:  # damage (see the top of this module)
                        losses.skip(chunks, record, err)
                        self.skipped.add(chunks)
                        continue
                    times += [m.log_time for _, _, m in messages]
                    channel_ids += [m.channel_id for _, _, m in messages]
                    in_chunk = Counter(m.channel_id for _, _, m in messages)
                elif isinstance(record, MessageIndex):
                    # Each chunk is followed by its message indexes: a chunk whose damaged
                    # header parsed as shorter (or empty) holds fewer messages than they list.
                    if in_chunk is not None and in_chunk[record.channel_id] != len(record.records):
                        losses.note(
                            f"a chunk holds {in_chunk[record.channel_id]} messages of channel "
                            f"{record.channel_id} where its index lists {len(record.records)}"
                        )
                elif isinstance(record, Schema):
                    self.schemas[record.id] = record
                elif isinstance(record, Channel):
                    self.channels[record.id] = record
                elif isinstance(record, Message):
                    if record.channel_id not in self.channels:
                        raise McapError(f"message on unknown channel {record.channel_id}")
                    times.append(record.log_time)
                    channel_ids.append(record.channel_id)
        except CRCValidationError as err:
            if isinstance(err.record, DataEnd) and not self.skipped:  # a skipped chunk fails it too
                losses.note(f"its data section fails its CRC ({err}): a message may be altered")
        except Exception as err:  # damage (see the top of this module)
            span = (max(times) - min(times)) / 1e9 if times else 0.0
            losses.note(
                f"truncated or damaged ({_reason(err)}); salvaged {len(times)} messages "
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
        chunks = 0
        for record in _stream_records(stream, validate_crcs=False):
            if isinstance(record, Chunk):
                chunks += 1
                if chunks in self.skipped:
                    continue
                messages = _chunk_messages(record, channels, schemas)
            elif isinstance(record, Schema):
                schemas[record.id] = record
                continue
            elif isinstance(record, Channel):
                channels[record.id] = record
                continue
            elif isinstance(record, Message):
                channel = channels[record.channel_id]
                messages = [(schemas.get(channel.schema_id), channel, record)]
            else:
                continue
            for item in messages:
                yield item
                remaining -= 1
                if remaining == 0:
                    return


def _stream_records(stream: IO[bytes], *, validate_crcs: bool) -> Iterator[Any]:
    """The file's records in order, chunks whole (each is broken up by the caller)."""
    return StreamReader(
        stream, skip_magic=False, emit_chunks=True, validate_crcs=validate_crcs
    ).records
