"""Writing ROS messages to an MCAP file, a ROS 1 bag or a ROS 2 bag, behind one interface.

Messages are built and serialised with `rosbags` type stores; MCAP files get `ros2msg` schemas
and CDR payloads, as `ros2 bag record` writes them, so any MCAP tool can read them.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from drivelog.config import LogFormat
from drivelog.logs.base import Closeable
from drivelog.logs.can_frame import write_can_frame

#: The file name ending each format gets (a ROS 2 bag is a folder).
SUFFIXES: dict[str, str] = {"mcap": ".mcap", "ros1": ".bag", "ros2": ""}

#: can_msgs/msg/Frame as ros-drivers/ros_canopen defines it; not in the rosbags stores.
CAN_FRAME_MSG = """std_msgs/Header header
uint32 id
bool is_rtr
bool is_extended
bool is_error
uint8 dlc
uint8[8] data
"""


def typestore_for(fmt: LogFormat) -> Typestore:
    """The type store for a format, with can_msgs/msg/Frame added."""
    store = get_typestore(Stores.ROS1_NOETIC if fmt == "ros1" else Stores.ROS2_HUMBLE)
    store.register(get_types_from_msg(CAN_FRAME_MSG, "can_msgs/msg/Frame"))
    return store


class MessageFactory:
    """Builds messages of a type store with the fields drivelog writes."""

    def __init__(self, store: Typestore, ros1: bool) -> None:
        self.store, self.ros1 = store, ros1
        self._t = store.types

    def header(self, stamp_ns: int, frame_id: str) -> Any:
        stamp = self._t["builtin_interfaces/msg/Time"](
            sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000
        )
        if self.ros1:
            return self._t["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id=frame_id)
        return self._t["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)

    def compressed_image(self, stamp_ns: int, frame_id: str, fmt: str, data: bytes) -> Any:
        return self._t["sensor_msgs/msg/CompressedImage"](
            header=self.header(stamp_ns, frame_id),
            format=fmt,
            data=np.frombuffer(data, dtype=np.uint8),
        )

    def image(self, stamp_ns: int, frame_id: str, encoding: str, array: np.ndarray) -> Any:
        height, width = array.shape[:2]
        return self._t["sensor_msgs/msg/Image"](
            header=self.header(stamp_ns, frame_id),
            height=height,
            width=width,
            encoding=encoding,
            is_bigendian=0,
            step=array.strides[0],
            data=np.ascontiguousarray(array).view(np.uint8).reshape(-1),
        )

    def can_frame(self, stamp_ns: int, frame_id: str, can_id: int, payload: np.ndarray) -> Any:
        return self._t["can_msgs/msg/Frame"](
            header=self.header(stamp_ns, frame_id),
            id=int(can_id),
            is_rtr=False,
            is_extended=can_id > 0x7FF,
            is_error=False,
            dlc=8,
            data=np.asarray(payload, dtype=np.uint8),
        )

    def nav_sat_fix(
        self, stamp_ns: int, frame_id: str, lat: float, lon: float, alt: float, sigma_m: float
    ) -> Any:
        status = self._t["sensor_msgs/msg/NavSatStatus"](status=0, service=1)
        covariance = np.diag([sigma_m**2, sigma_m**2, (2 * sigma_m) ** 2]).reshape(-1)
        return self._t["sensor_msgs/msg/NavSatFix"](
            header=self.header(stamp_ns, frame_id),
            status=status,
            latitude=lat,
            longitude=lon,
            altitude=alt,
            position_covariance=covariance.astype(np.float64),
            position_covariance_type=2,
        )

    def float32(self, value: float) -> Any:
        return self._t["std_msgs/msg/Float32"](data=float(value))


class RosLogWriter(Closeable):
    """Writes typed ROS messages to one log of the chosen format; use as a context manager.

    Messages must be written in log-time order, as a recorder writes them.
    """

    def __init__(self, path: Path, fmt: LogFormat) -> None:
        self.path, self.format = path, fmt
        self.store = typestore_for(fmt)
        self.messages = MessageFactory(self.store, ros1=fmt == "ros1")
        self._topics: dict[str, tuple[Any, str]] = {}
        self._close: Callable[[], None]
        self._serialize = self.store.serialize_ros1 if fmt == "ros1" else self.store.serialize_cdr
        if fmt == "mcap":
            self._open_mcap()
        elif fmt == "ros1":
            from rosbags.rosbag1 import Writer as Writer1

            self._bag1 = Writer1(path)
            self._bag1.open()
            self._close = self._bag1.close
        else:
            from rosbags.rosbag2 import StoragePlugin
            from rosbags.rosbag2 import Writer as Writer2

            self._bag2 = Writer2(path, version=9, storage_plugin=StoragePlugin.SQLITE3)
            self._bag2.open()
            self._close = self._bag2.close

    def _open_mcap(self) -> None:
        from mcap.writer import CompressionType, Writer

        self._file: BinaryIO = self.path.open("wb")
        self._mcap = Writer(self._file, compression=CompressionType.ZSTD)
        self._mcap.start(profile="ros2", library="drivelog")
        self._schemas: dict[str, int] = {}

        def close() -> None:
            try:
                self._mcap.finish()
            finally:  # a full disk fails the finish: the file is closed all the same
                self._file.close()

        self._close = close

    def add_topic(self, topic: str, msgtype: str) -> None:
        """Declare a topic before writing to it."""
        if self.format == "mcap":
            if msgtype not in self._schemas:
                text, _ = self.store.generate_msgdef(msgtype, ros_version=2)
                self._schemas[msgtype] = self._mcap.register_schema(
                    name=msgtype, encoding="ros2msg", data=text.encode()
                )
            handle: Any = self._mcap.register_channel(
                topic=topic, message_encoding="cdr", schema_id=self._schemas[msgtype]
            )
        elif self.format == "ros1":
            handle = self._bag1.add_connection(topic, msgtype, typestore=self.store)
        else:
            handle = self._bag2.add_connection(topic, msgtype, typestore=self.store)
        self._topics[topic] = (handle, msgtype)

    def write(self, topic: str, log_time_ns: int, message: Any) -> None:
        """Serialise and write one message, received at `log_time_ns`."""
        self.write_serialized(topic, log_time_ns, self._serialize(message, self._topics[topic][1]))

    def write_can_frame(
        self,
        topic: str,
        log_time_ns: int,
        stamp_ns: int,
        frame_id: str,
        can_id: int,
        payload: np.ndarray,
    ) -> None:
        """Write one 8-byte CAN data frame: in CDR straight from its fields (rosbags' bytes,
        without its message objects: a synthetic log has ten of these per camera image), in
        a ROS 1 bag through its message."""
        if self.format == "ros1":
            message = self.messages.can_frame(stamp_ns, frame_id, can_id, payload)
            self.write(topic, log_time_ns, message)
        else:
            data = write_can_frame(
                stamp_ns, frame_id, can_id, np.asarray(payload, np.uint8).tobytes()
            )
            self.write_serialized(topic, log_time_ns, data)

    def write_serialized(self, topic: str, log_time_ns: int, data: bytes | memoryview) -> None:
        """Write one message already serialised for this format (a log rewritten)."""
        handle, _ = self._topics[topic]
        if self.format == "mcap":
            self._mcap.add_message(
                channel_id=handle, log_time=log_time_ns, publish_time=log_time_ns, data=bytes(data)
            )
        elif self.format == "ros1":
            self._bag1.write(handle, log_time_ns, data)
        else:
            self._bag2.write(handle, log_time_ns, data)

    def close(self) -> None:
        self._close()
