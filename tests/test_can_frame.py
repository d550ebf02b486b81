"""drivelog's own reader of CDR CAN frames gives what mcap_ros2's generic decoder gives."""

from __future__ import annotations

import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.records import Schema
from mcap_ros2.decoder import DecoderFactory

from drivelog.logs import open_log
from drivelog.logs.can_frame import (
    CanFrame,
    can_frame_decoder,
    is_can_frame,
    read_can_frame,
    write_can_frame,
)
from drivelog.logs.write import MessageFactory, typestore_for
from drivelog.synth.log import CAN_TOPIC
from pipelines.synth import SynthOutputs

FIELDS = ("id", "is_rtr", "is_extended", "is_error", "dlc")


def _fields(frame: Any) -> tuple[Any, ...]:
    stamp = frame.header.stamp
    values = tuple(getattr(frame, name) for name in FIELDS)
    return (stamp.sec, stamp.nanosec, frame.header.frame_id, *values, bytes(frame.data))


def _can_schema(path: Path) -> Schema:
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    return next(s for s in summary.schemas.values() if s.name == "can_msgs/msg/Frame")


def test_every_frame_of_a_synth_log_reads_as_mcap_ros2_reads_it(
    synth_logs: dict[str, SynthOutputs],
) -> None:
    log = synth_logs["mcap"].log
    schema = _can_schema(log)
    assert is_can_frame(schema.name, schema.data.decode())
    generic = DecoderFactory().decoder_for("cdr", schema)
    with log.open("rb") as f:
        raw = [m.data for _, _, m in make_reader(f).iter_messages(topics=[CAN_TOPIC])]
    assert len(raw) > 1000
    assert all(_fields(read_can_frame(d)) == _fields(generic(d)) for d in raw)
    with open_log(log) as reader:  # drivelog's MCAP reader takes this path
        first = next(iter(reader.messages([CAN_TOPIC])))
    assert isinstance(first.message, CanFrame) and first.header_stamp_ns is not None


@pytest.mark.parametrize("frame_id", ["", "c", "can", "can0", "vehicle_can_bus"])
def test_frames_serialised_by_rosbags_read_alike_whatever_the_frame_id_s_padding(
    synth_logs: dict[str, SynthOutputs], frame_id: str
) -> None:
    """Another writer (rosbags), and every alignment of the id after the frame_id string."""
    store = typestore_for("ros2")
    types = store.types
    message = types["can_msgs/msg/Frame"](
        header=types["std_msgs/msg/Header"](
            stamp=types["builtin_interfaces/msg/Time"](sec=-5, nanosec=999_999_999),
            frame_id=frame_id,
        ),
        id=0x1FFFFFFF,
        is_rtr=True,
        is_extended=True,
        is_error=False,
        dlc=3,
        data=np.array([1, 2, 3, 0, 0, 0, 0, 255], dtype=np.uint8),
    )
    data = bytes(store.serialize_cdr(message, "can_msgs/msg/Frame"))
    generic = DecoderFactory().decoder_for("cdr", _can_schema(synth_logs["mcap"].log))
    assert _fields(read_can_frame(data)) == _fields(generic(data))
    assert read_can_frame(data).header.frame_id == frame_id


@pytest.mark.parametrize("frame_id", ["", "c", "can", "can0", "vehicle_can_bus"])
@pytest.mark.parametrize("can_id", [0x025, 0x7FF, 0x800, 0x1FFFFFFF])
def test_a_frame_written_from_its_fields_has_rosbags_bytes(frame_id: str, can_id: int) -> None:
    """What synth writes its CAN frames with (without rosbags' message objects)."""
    payload = np.array([0, 1, 2, 127, 128, 200, 254, 255], dtype=np.uint8)
    stamp_ns = 1_780_300_000_123_456_789
    store = typestore_for("ros2")
    message = MessageFactory(store, ros1=False).can_frame(stamp_ns, frame_id, can_id, payload)
    data = write_can_frame(stamp_ns, frame_id, can_id, payload.tobytes())
    assert data == bytes(store.serialize_cdr(message, "can_msgs/msg/Frame"))
    assert _fields(read_can_frame(data)) == (
        *divmod(stamp_ns, 1_000_000_000),
        frame_id,
        *(can_id, False, can_id > 0x7FF, False, 8),
        payload.tobytes(),
    )


def test_other_layouts_and_encodings_are_left_to_the_generic_decoder(
    synth_logs: dict[str, SynthOutputs],
) -> None:
    schema = _can_schema(synth_logs["mcap"].log)
    text = schema.data.decode()
    assert is_can_frame(schema.name, text.replace("uint8 dlc", "uint8 dlc  # length"))
    assert not is_can_frame(schema.name, text.replace("uint8[8] data", "uint8[] data"))
    assert not is_can_frame("my_msgs/msg/Frame", text)
    seen: list[bytes] = []
    decode = can_frame_decoder(lambda data: seen.append(data))
    big_endian = b"\x00\x00\x00\x00" + bytes(40)
    decode(big_endian)
    assert seen == [big_endian]
    with pytest.raises(struct.error):
        read_can_frame(b"\x00\x01\x00\x00" + bytes(10))  # cut short
