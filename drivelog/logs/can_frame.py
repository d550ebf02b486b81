"""can_msgs/msg/Frame in little-endian CDR, read and written with two `struct` calls.

A drive log holds a hundred or more CAN frames for every camera image, and mcap_ros2's decoder
reads each field through generic Python: on the ingest benchmark's log, decoding its 22,500
frames took more time than the MCAP records' reading (docs/dataset.md). This reads the one
layout that ros_canopen defines, where a schema says exactly that layout (`is_can_frame`),
into the same fields and types that mcap_ros2 gives; any other encapsulation of a message is
left to the generic decoder (`can_frame_decoder`). Writing is the same in reverse, for the
synthetic logs, where building and serialising each frame through rosbags' types cost more
than the frame's share of the drive's rendering (`write_can_frame`: rosbags' bytes).
"""

from __future__ import annotations

import re
import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

#: can_msgs/msg/Frame (ros-drivers/ros_canopen) and its dependencies, as a ros2msg schema's
#: lines give them, comments, blank lines and the separators aside.
CAN_FRAME_SCHEMA = (
    "std_msgs/Header header",
    "uint32 id",
    "bool is_rtr",
    "bool is_extended",
    "bool is_error",
    "uint8 dlc",
    "uint8[8] data",
    "MSG: std_msgs/Header",
    "builtin_interfaces/Time stamp",
    "string frame_id",
    "MSG: builtin_interfaces/Time",
    "int32 sec",
    "uint32 nanosec",
)
CDR_LITTLE_ENDIAN = b"\x00\x01"  # the encapsulation header's kind (its options follow)
_STAMP_AND_LENGTH = struct.Struct("<iII")  # header.stamp, then frame_id's length (with its NUL)
_BODY = struct.Struct("<I???B8s")  # id, is_rtr, is_extended, is_error, dlc, data


@dataclass(slots=True)
class Time:
    sec: int
    nanosec: int


@dataclass(slots=True)
class Header:
    stamp: Time
    frame_id: str


@dataclass(slots=True)
class CanFrame:
    header: Header
    id: int
    is_rtr: bool
    is_extended: bool
    is_error: bool
    dlc: int
    data: bytes


def is_can_frame(name: str, schema_text: str) -> bool:
    """Whether a ros2msg schema is can_msgs/msg/Frame with exactly the layout read here."""
    lines = []
    for line in schema_text.splitlines():
        line = re.sub(r"\s+", " ", line.split("#", 1)[0]).strip()
        if line and not line.startswith("==="):
            lines.append(line)
    return name == "can_msgs/msg/Frame" and tuple(lines) == CAN_FRAME_SCHEMA


def read_can_frame(data: bytes) -> CanFrame:
    """One little-endian CDR can_msgs/msg/Frame (its 4-byte encapsulation header first).

    Raises:
        struct.error: the message is shorter than its layout.
        UnicodeDecodeError: its frame_id is not UTF-8.
    """
    sec, nanosec, length = _STAMP_AND_LENGTH.unpack_from(data, 4)
    end = 16 + length
    if length < 1 or end > len(data):
        raise struct.error(f"a frame_id of {length} bytes in a message of {len(data)}")
    frame_id = data[16 : end - 1].decode()
    # CDR aligns each field to its size from the start of the body (after the 4-byte header).
    at = end + (-(end - 4) % 4)
    can_id, rtr, extended, error, dlc, payload = _BODY.unpack_from(data, at)
    return CanFrame(
        Header(Time(sec, nanosec), frame_id), can_id, rtr, extended, error, dlc, payload
    )


def write_can_frame(stamp_ns: int, frame_id: str, can_id: int, payload: bytes) -> bytes:
    """An 8-byte data frame (extended if its id needs more than 11 bits) as rosbags' CDR
    serialiser writes it, encapsulation header first: `read_can_frame` in reverse."""
    name = frame_id.encode() + b"\0"
    end = 16 + len(name)
    return b"".join(
        (
            CDR_LITTLE_ENDIAN + b"\0\0",
            _STAMP_AND_LENGTH.pack(stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000, len(name)),
            name,
            b"\0" * (-(end - 4) % 4),
            _BODY.pack(can_id, False, can_id > 0x7FF, False, 8, payload),
        )
    )


def can_frame_decoder(generic: Callable[[bytes], Any]) -> Callable[[bytes], Any]:
    """A decoder that reads little-endian CDR frames itself and hands any other to `generic`."""

    def decode(data: bytes) -> Any:
        if data[:2] == CDR_LITTLE_ENDIAN:
            return read_can_frame(data)
        return generic(data)

    return decode
