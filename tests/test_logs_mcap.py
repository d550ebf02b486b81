"""The MCAP reading layer against the 416 conformance files of foxglove/mcap."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from drivelog import LogError, open_log
from drivelog.logs.mcap import McapLog, _chunk_messages
from tests.conftest import SHARED_DATA

CONFORMANCE = SHARED_DATA / "mcap-conformance"
CASES = sorted(CONFORMANCE.glob("*/*.mcap")) if CONFORMANCE.is_dir() else []

pytestmark = pytest.mark.shared_data


def expected_messages(case: Path) -> list[tuple[int, int, int, int, bytes]]:
    """The .json's Message records, in the order a time-ordered reader yields them."""
    records = json.loads(case.with_suffix(".json").read_text())["records"]
    out = []
    for record in records:
        if record["type"] != "Message":
            continue
        f = dict(record["fields"])
        out.append(
            (
                int(f["channel_id"]),
                int(f["sequence"]),
                int(f["log_time"]),
                int(f["publish_time"]),
                bytes(int(b) for b in f["data"]),
            )
        )
    return sorted(out, key=lambda m: m[2])  # stable: file order among equal log times


def test_every_conformance_file_is_there() -> None:
    assert len(CASES) == 416


@pytest.mark.parametrize("case", CASES, ids=[c.stem for c in CASES])
def test_conformance_file_reads_its_messages_exactly(case: Path) -> None:
    with McapLog(case) as log:
        got = [
            (c.id, m.sequence, m.log_time, m.publish_time, bytes(m.data))
            for _, c, m in log.records()
        ]
        assert log.damage is None
    assert got == expected_messages(case)


def test_messages_come_in_log_time_order_when_the_file_is_not() -> None:
    case = CONFORMANCE / "TenMessages" / "TenMessages.mcap"
    records = json.loads(case.with_suffix(".json").read_text())["records"]
    file_order = [int(dict(r["fields"])["log_time"]) for r in records if r["type"] == "Message"]
    assert file_order != sorted(file_order)
    with open_log(case) as log:
        times = [m.log_time_ns for m in log.messages(decode=False)]
    assert times == sorted(file_order)


def test_topic_filter_keeps_only_those_topics(synth_logs: dict) -> None:
    with open_log(synth_logs["mcap"].log) as log:
        topics = {m.topic for m in log.messages(["/gnss/fix"], decode=False)}
    assert topics == {"/gnss/fix"}


def test_truncated_mcap_is_salvaged_up_to_the_damage(synth_logs: dict, tmp_path: Path) -> None:
    whole = synth_logs["mcap"].log
    cut = tmp_path / "cut.mcap"
    data = whole.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    with open_log(whole) as log:
        total = sum(1 for _ in log.messages(decode=False))
    with open_log(cut) as log:
        salvaged = [m.log_time_ns for m in log.messages()]
        damage = log.damage
    assert 0 < len(salvaged) < total
    assert salvaged == sorted(salvaged)
    assert damage is not None and "truncated" in damage and "salvaged" in damage


def test_a_file_that_is_not_mcap_fails_with_one_line(tmp_path: Path) -> None:
    bogus = tmp_path / "bogus.mcap"
    bogus.write_bytes(b"this is not an mcap file at all")
    with pytest.raises(LogError, match="not a readable MCAP file"):
        open_log(bogus)


def test_unknown_encoding_fails_with_the_topic_named(tmp_path: Path) -> None:
    case = CONFORMANCE / "OneMessage" / "OneMessage.mcap"
    shutil.copy(case, tmp_path / "one.mcap")
    with (
        open_log(tmp_path / "one.mcap") as log,
        pytest.raises(LogError, match="topic example: cannot decode message encoding 'a'"),
    ):
        list(log.messages())


def test_protobuf_foxglove_messages_decode_with_their_timestamp(tmp_path: Path) -> None:
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from mcap_protobuf.writer import Writer

    path = tmp_path / "foxglove.mcap"
    with path.open("wb") as f, Writer(f) as writer:
        for k in range(3):
            image = CompressedImage(format="jpeg", data=bytes([k]), frame_id="front")
            image.timestamp.seconds, image.timestamp.nanos = 100 + k, 5
            writer.write_message("/front", image, log_time=(200 + k) * 10**9)
    with open_log(path) as log:
        got = list(log.messages())
    assert [m.msgtype for m in got] == ["foxglove.CompressedImage"] * 3
    assert [m.header_stamp_ns for m in got] == [(100 + k) * 10**9 + 5 for k in range(3)]
    assert got[2].message.data == b"\x02"


def test_json_messages_decode_to_dicts(tmp_path: Path) -> None:
    from mcap.writer import Writer

    path = tmp_path / "json.mcap"
    with path.open("wb") as f:
        writer = Writer(f)
        writer.start()
        schema = writer.register_schema("Speed", "jsonschema", b"{}")
        channel = writer.register_channel("/speed", "json", schema)
        for k in range(2):
            body = {"timestamp": {"sec": 7, "nsec": k}, "data": 1.5 * k}
            writer.add_message(channel, log_time=k, publish_time=k, data=json.dumps(body).encode())
        writer.finish()
    with open_log(path) as log:
        got = list(log.messages())
    assert [m.message["data"] for m in got] == [0.0, 1.5]
    assert [m.header_stamp_ns for m in got] == [7 * 10**9, 7 * 10**9 + 1]


def _chunks(path: Path) -> list:
    """The chunk index of an MCAP file, as mcap itself reads it."""
    from mcap.reader import make_reader

    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    return list(summary.chunk_indexes)


def _with_damaged_chunk(clean: Path, out: Path, which: int) -> tuple[int, int]:
    """Copy `clean` to `out` with 64 bytes in the middle of one chunk's data zeroed; return
    that chunk's log-time span, [start, end]."""
    chunk = _chunks(clean)[which]
    data = bytearray(clean.read_bytes())
    middle = chunk.chunk_start_offset + chunk.chunk_length // 2
    data[middle : middle + 64] = bytes(64)
    out.write_bytes(bytes(data))
    return chunk.message_start_time, chunk.message_end_time


def _stream_chunks(path: Path) -> list:
    """The chunk records of an MCAP file in file order, as mcap's stream reader gives them."""
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    with path.open("rb") as f:
        return [r for r in StreamReader(f, emit_chunks=True).records if isinstance(r, Chunk)]


def _times(path: Path) -> tuple[list[tuple[str, int]], str | None]:
    with open_log(path) as log:
        return [(m.topic, m.log_time_ns) for m in log.messages(decode=False)], log.damage


@pytest.mark.parametrize("index", ["indexed", "streamed"])
def test_a_damaged_chunk_costs_only_its_own_messages(
    synth_logs: dict, tmp_path: Path, index: str
) -> None:
    """A chunk that fails its CRC (or its zstd frame) is skipped and said so; every message of
    every other chunk is read, in order. Streamed: the same file without its summary."""
    clean = synth_logs["mcap"].log
    assert len(_chunks(clean)) >= 4
    damaged = tmp_path / "damaged.mcap"
    start, end = _with_damaged_chunk(clean, damaged, which=1)
    if index == "streamed":  # cut the footer: no summary, read as a stream
        damaged.write_bytes(damaged.read_bytes()[:-40])
    expected, _ = _times(clean)
    got, damage = _times(damaged)
    assert damage is not None and "1 damaged chunk skipped" in damage
    assert f"{(end - start) / 1e9:.1f} s of log lost" in damage
    kept = set(got)
    lost = [m for m in expected if m not in kept]
    assert lost and all(start <= t <= end for _, t in lost)
    assert got == [m for m in expected if m in kept]  # the rest, in the same order
    assert len(got) > 0.5 * len(expected)


def test_a_summary_that_fails_its_crc_is_not_trusted(synth_logs: dict, tmp_path: Path) -> None:
    """A flipped bit in the chunk index would send the reader to wrong offsets or times: the
    file is read as a stream instead, every message exactly."""
    clean = synth_logs["mcap"].log
    data = bytearray(clean.read_bytes())
    chunk = _chunks(clean)[2]
    at = data.rindex(chunk.chunk_start_offset.to_bytes(8, "little"))  # in its chunk index record
    data[at] ^= 0x10
    flipped = tmp_path / "flipped.mcap"
    flipped.write_bytes(bytes(data))
    with McapLog(flipped) as log:
        assert not log.indexed
        got = [(c.topic, m.log_time, bytes(m.data)) for _, c, m in log.records()]
        damage = log.damage
    with McapLog(clean) as log:
        expected = [(c.topic, m.log_time, bytes(m.data)) for _, c, m in log.records()]
    assert got == expected
    assert damage is not None and "summary fails its CRC" in damage


@pytest.mark.parametrize("index", ["indexed", "streamed"])
def test_a_chunk_whose_header_is_zeroed_is_not_lost_silently(
    synth_logs: dict, tmp_path: Path, index: str
) -> None:
    """Zeroing a chunk's header zeroes its CRC too ("none written"): it parsed as an empty
    chunk. Indexed, its header differs from its index entry; streamed, from its message
    indexes, which list the messages it no longer holds."""
    clean = synth_logs["mcap"].log
    chunk = _chunks(clean)[1]
    data = bytearray(clean.read_bytes())
    header = chunk.chunk_start_offset + 1 + 8  # after the record's opcode and length
    data[header : header + 48] = bytes(48)
    if index == "streamed":
        data = data[:-40]
    damaged = tmp_path / "zeroed.mcap"
    damaged.write_bytes(bytes(data))
    got, damage = _times(damaged)
    expected, _ = _times(clean)
    assert len(got) < len(expected)
    assert damage is not None
    assert (
        "does not match its chunk index" if index == "indexed" else "where its index lists"
    ) in (damage)


def test_a_chunk_is_framed_as_mcap_frames_it_and_a_record_past_its_end_is_damage(
    tmp_path: Path,
) -> None:
    """The reader frames a chunk's records itself (mcap's breakup_chunk was an eighth of
    ingest's work): on an uncompressed chunk without a CRC, the one case where nothing else
    catches a cut record, the same messages as mcap's, and a length that runs past the chunk's
    end is damage (mcap gives the record cut short), the chunk skipped and said so."""
    from mcap.stream_reader import breakup_chunk
    from mcap.writer import CompressionType, Writer

    path = tmp_path / "plain.mcap"
    with path.open("wb") as f:
        writer = Writer(f, compression=CompressionType.NONE, enable_crcs=False, chunk_size=200)
        writer.start()
        channel = writer.register_channel("/n", "json", schema_id=0)
        for k in range(12):
            writer.add_message(channel, log_time=k, publish_time=k, data=b'{"k": %d}' % k)
        writer.finish()
    chunks = _stream_chunks(path)
    assert len(chunks) > 2 and all(c.uncompressed_crc == 0 for c in chunks)
    channels: dict = {}
    for chunk in chunks:
        ours = [
            (m.channel_id, m.log_time, m.publish_time, m.sequence, m.data)
            for _, _, m in _chunk_messages(chunk, channels, {})
        ]
        theirs = [
            (m.channel_id, m.log_time, m.publish_time, m.sequence, m.data)
            for m in breakup_chunk(chunk)
            if type(m).__name__ == "Message"
        ]
        assert ours == theirs and ours
    data = bytearray(path.read_bytes())
    # The second chunk's records begin after its opcode, length, times, size, CRC, an empty
    # compression name and the records' length; the first message's length is made too long.
    at = _chunks(path)[1].chunk_start_offset + 1 + 8 + 8 + 8 + 8 + 4 + 4 + 8
    while data[at] != 0x05:
        at += 1 + 8 + int.from_bytes(data[at + 1 : at + 9], "little")
    data[at + 1 : at + 9] = (10**6).to_bytes(8, "little")
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(bytes(data))
    got, damage = _times(cut)
    assert damage is not None and "1 damaged chunk skipped" in damage
    expected, _ = _times(path)
    assert 0 < len(got) < len(expected) and set(got) < set(expected)
