"""comma2k19 segments: comma.ai's arrays of raw CAN, GNSS and camera frame times, read as a log.

A segment folder (`processed_log/CAN/raw_can/{t,address,src,data}`, `processed_log/GNSS/
live_gnss_ublox/{t,value}`, `global_pose/frame_times`, and `video.hevc` where the download kept
it; every array a NumPy file without extension) is presented as topics of the ROS types whose
fields its arrays fill, so that a profile names them as it would a bag's (docs/comma2k19.md):

    /can/N          can_msgs/msg/Frame       one topic per bus (comma's `src`)
    /gnss           sensor_msgs/msg/NavSatFix  u-blox fixes: latitude, longitude, altitude
    /camera/front   sensor_msgs/msg/Image    the road camera's frames at their frame times
                                             (only where the segment has video.hevc)

Times are comma's: seconds since the device booted, as nanoseconds of log time; nothing has a
header stamp. Raw CAN data is stored with its trailing zero bytes stripped (NumPy `|S8`): each
frame's data is padded back to 8 bytes. The video is decoded with PyAV (`pip install -e
'.[lerobot]'`) from its start: a segment with video has no time index, and is read in one pass.
"""

from __future__ import annotations

import heapq
import itertools
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from drivelog.errors import LogError
from drivelog.logs.base import Closeable, LogMessage, TopicInfo

RAW_CAN = Path("processed_log/CAN/raw_can")
GNSS = Path("processed_log/GNSS/live_gnss_ublox")
FRAME_TIMES = Path("global_pose/frame_times")
VIDEO = "video.hevc"
CAMERA_TOPIC, GNSS_TOPIC = "/camera/front", "/gnss"
TYPES = {CAMERA_TOPIC: "sensor_msgs/msg/Image", GNSS_TOPIC: "sensor_msgs/msg/NavSatFix"}
CAN_TYPE = "can_msgs/msg/Frame"
CAN_BYTES = 8


def is_segment(path: Path) -> bool:
    """Whether a folder is laid out as a comma2k19 segment (it has raw CAN)."""
    return (path / RAW_CAN / "t").is_file()


@dataclass(frozen=True)
class CanFrame:
    """A raw CAN frame, with the fields of can_msgs/msg/Frame that drivelog reads."""

    id: int
    dlc: int
    data: bytes
    is_extended: bool = False


@dataclass(frozen=True)
class NavSatFix:
    """A GNSS fix, with the fields of sensor_msgs/msg/NavSatFix that comma's arrays fill."""

    latitude: float
    longitude: float
    altitude: float


@dataclass(frozen=True)
class Image:
    """A decoded video frame, with the fields of sensor_msgs/msg/Image."""

    width: int
    height: int
    encoding: str
    step: int
    data: bytes


def _ns(seconds: NDArray[np.float64]) -> NDArray[np.int64]:
    return np.round(np.asarray(seconds, np.float64) * 1e9).astype(np.int64)


class Comma2k19Log(Closeable):
    """Reads a comma2k19 segment folder (see the module's docstring)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.damage: str | None = None
        try:
            raw = {n: np.load(path / RAW_CAN / n) for n in ("t", "address", "src", "data")}
            gnss_t = np.load(path / GNSS / "t") if (path / GNSS / "t").is_file() else None
            fixes = np.load(path / GNSS / "value") if gnss_t is not None else None
            frames = np.load(path / FRAME_TIMES) if (path / FRAME_TIMES).is_file() else None
        except (OSError, ValueError) as err:
            raise LogError(f"{path}: a comma2k19 array does not load: {err}") from None
        lengths = {len(a) for a in raw.values()}
        if len(lengths) != 1:
            raise LogError(f"{path}: {RAW_CAN}'s t, address, src and data differ in length")
        self._can_t, self._src = _ns(raw["t"]), raw["src"].astype(np.int64)
        self._address, self._data = raw["address"].astype(np.int64), raw["data"]
        self._times: dict[str, NDArray[np.int64]] = {}
        self._rows: dict[str, NDArray[np.int64]] = {}
        for src in np.unique(self._src).tolist():
            rows = np.flatnonzero(self._src == src)
            rows = rows[np.argsort(self._can_t[rows], kind="stable")]
            self._rows[f"/can/{src}"], self._times[f"/can/{src}"] = rows, self._can_t[rows]
        self._fixes = fixes
        if gnss_t is not None and fixes is not None:
            self._times[GNSS_TOPIC] = _ns(gnss_t)
        self._video = path / VIDEO if (path / VIDEO).is_file() and frames is not None else None
        # The arrays are in time order (a time range is a slice of each); the video is not.
        self.indexed = self._video is None
        if self._video is not None and frames is not None:
            self._times[CAMERA_TOPIC] = _ns(frames)

    def topics(self) -> dict[str, TopicInfo]:
        return {topic: TopicInfo(topic, _type(topic), "numpy") for topic in self._times}

    def time_span_ns(self) -> tuple[int, int] | None:
        spans = [(int(t[0]), int(t[-1])) for t in self._times.values() if len(t)]
        if not spans:
            return None
        return min(s[0] for s in spans), max(s[1] for s in spans)

    def messages(
        self,
        topics: Iterable[str] | None = None,
        *,
        decode: bool = True,
        start_ns: int | None = None,
        end_ns: int | None = None,
    ) -> Iterator[LogMessage]:
        chosen = [t for t in self._times if topics is None or t in set(topics)]
        streams = []
        for topic in chosen:
            times = self._times[topic]
            lo = 0 if start_ns is None else int(np.searchsorted(times, start_ns, side="left"))
            hi = len(times) if end_ns is None else int(np.searchsorted(times, end_ns, "left"))
            streams.append(self._stream(topic, lo, hi, decode))
        return heapq.merge(*streams, key=lambda m: m.log_time_ns)

    def _stream(self, topic: str, lo: int, hi: int, decode: bool) -> Iterator[LogMessage]:
        """One topic's messages lo..hi; undecoded, each is its array row's bytes (a video
        frame's are not read: b"")."""
        times, msgtype = self._times[topic], _type(topic)
        if topic == CAMERA_TOPIC and decode:
            yield from self._frames(times, lo, hi)
            return
        for k in range(lo, hi):
            message = self._message(topic, k) if decode else self._raw(topic, k)
            yield LogMessage(topic, msgtype, int(times[k]), None, message)

    def _raw(self, topic: str, k: int) -> bytes:
        if topic == CAMERA_TOPIC:
            return b""
        if topic == GNSS_TOPIC:
            assert self._fixes is not None
            return bytes(self._fixes[k].tobytes())
        return bytes(self._data[int(self._rows[topic][k])])

    def _message(self, topic: str, k: int) -> Any:
        if topic == GNSS_TOPIC:
            assert self._fixes is not None
            lat, lon, _speed, _utc, alt, _bearing = self._fixes[k].tolist()
            return NavSatFix(lat, lon, alt)
        row = int(self._rows[topic][k])
        data = bytes(self._data[row])
        return CanFrame(int(self._address[row]), len(data), data.ljust(CAN_BYTES, b"\0"))

    def _frames(self, times: NDArray[np.int64], lo: int, hi: int) -> Iterator[LogMessage]:
        """The video's frames lo..hi at their frame times, decoded from the video's start."""
        if lo >= hi:
            return
        try:
            import av
        except ImportError:
            raise LogError(
                f"{self.path}: reading {VIDEO} needs PyAV: pip install -e '.[lerobot]'"
            ) from None
        assert self._video is not None
        decoded = 0
        try:
            with av.open(str(self._video)) as container:
                frames = container.decode(video=0)
                for frame in itertools.islice(frames, lo, hi):
                    rgb = frame.to_ndarray(format="rgb24")
                    height, width = rgb.shape[:2]
                    message = Image(width, height, "rgb8", width * 3, rgb.tobytes())
                    yield LogMessage(
                        CAMERA_TOPIC, TYPES[CAMERA_TOPIC], int(times[lo + decoded]), None, message
                    )
                    decoded += 1
        except av.error.FFmpegError as err:
            self.damage = f"{self._video}: the video stops at frame {lo + decoded}: {err}"
            return
        if lo + decoded < hi:
            self.damage = (
                f"{self._video}: {lo + decoded} frames for {len(times)} frame times; "
                "the frames past its end are missing"
            )

    def close(self) -> None:
        """Nothing is held open: the arrays are in memory, the video opened per read."""


def _type(topic: str) -> str:
    return TYPES.get(topic, CAN_TYPE)
