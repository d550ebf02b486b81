"""Camera images: decode any supported message, resize to the stored size, encode as JPEG.

JPEGs are decoded at reduced size when the target allows it (libjpeg's DCT scaling by 1/2, 1/4
or 1/8, far cheaper than a full decode), and passed through untouched when they already have the
target size.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import simplejpeg
from numpy.typing import NDArray

from drivelog.errors import DrivelogError


class ImageError(DrivelogError):
    """An image message cannot be decoded."""


_REDUCED = (
    (8, cv2.IMREAD_REDUCED_COLOR_8),
    (4, cv2.IMREAD_REDUCED_COLOR_4),
    (2, cv2.IMREAD_REDUCED_COLOR_2),
)
_SOF_MARKERS = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a JPEG's frame header, without decoding; None if not a JPEG."""
    if data[:2] != b"\xff\xd8":
        return None
    i = 2
    while i + 9 < len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker in _SOF_MARKERS:
            height = int.from_bytes(data[i + 5 : i + 7], "big")
            width = int.from_bytes(data[i + 7 : i + 9], "big")
            return width, height
        if marker == 0xD8 or 0xD0 <= marker <= 0xD7 or marker == 0x01:
            i += 2
            continue
        i += 2 + int.from_bytes(data[i + 2 : i + 4], "big")
    return None


def _is_raw(message: Any) -> bool:
    """Whether an image message is raw pixels (Image, RawImage), not compressed."""
    return hasattr(message, "encoding") and hasattr(message, "step")


def image_size(message: Any) -> tuple[int, int] | None:
    """(width, height) of an image message without decoding its pixels: a raw image's fields,
    a JPEG's frame header or a PNG's IHDR; None where it cannot be told."""
    if _is_raw(message):
        return int(message.width), int(message.height)
    data = bytes(getattr(message, "data", b"")[:4096])
    if data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) >= 24:
        return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    return jpeg_size(data)


def reduction_flag(size: tuple[int, int], target: tuple[int, int]) -> tuple[int, int]:
    """The largest DCT reduction (factor, imdecode flag) that keeps the image >= the target."""
    width, height = size
    for factor, flag in _REDUCED:
        if -(-width // factor) >= target[0] and -(-height // factor) >= target[1]:
            return factor, flag
    return 1, cv2.IMREAD_COLOR


_RAW_CONVERSIONS: dict[str, tuple[int, int | None]] = {
    # encoding: (channels, cv2 conversion to BGR or None)
    "bgr8": (3, None),
    "rgb8": (3, cv2.COLOR_RGB2BGR),
    "bgra8": (4, cv2.COLOR_BGRA2BGR),
    "rgba8": (4, cv2.COLOR_RGBA2BGR),
    "mono8": (1, cv2.COLOR_GRAY2BGR),
    "8UC1": (1, cv2.COLOR_GRAY2BGR),
    "8UC3": (3, None),
}


def raw_to_bgr(encoding: str, width: int, height: int, step: int, data: Any) -> NDArray[np.uint8]:
    """A raw image (sensor_msgs/Image, foxglove.RawImage) as a BGR array."""
    buf = np.frombuffer(bytes(data), dtype=np.uint8)
    if encoding in ("mono16", "16UC1"):
        rows = buf[: height * step].reshape(height, step)[:, : width * 2]
        wide = rows.copy().view("<u2").reshape(height, width)
        gray = (wide >> 8).astype(np.uint8)
        return np.asarray(cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR), dtype=np.uint8)
    if encoding not in _RAW_CONVERSIONS:
        raise ImageError(
            f"raw image encoding '{encoding}' is not supported; drivelog reads "
            + ", ".join([*_RAW_CONVERSIONS, "mono16", "16UC1"])
        )
    channels, conversion = _RAW_CONVERSIONS[encoding]
    if len(buf) < height * step or step < width * channels:
        raise ImageError(f"raw {encoding} image of {width}x{height} has too few bytes")
    image = buf[: height * step].reshape(height, step)[:, : width * channels]
    image = image.reshape(height, width, channels)
    if conversion is None:
        return np.ascontiguousarray(image)
    return np.asarray(cv2.cvtColor(image, conversion), dtype=np.uint8)


@dataclass(frozen=True)
class Transcoder:
    """Turns image messages into JPEGs of one size and quality."""

    width: int
    height: int
    quality: int = 90
    reduced_decoding: bool = True  # off only to measure what it gains

    @property
    def target(self) -> tuple[int, int]:
        return self.width, self.height

    def _encode(self, bgr: NDArray[np.uint8]) -> bytes:
        if (bgr.shape[1], bgr.shape[0]) != self.target:
            bgr = np.asarray(cv2.resize(bgr, self.target, interpolation=cv2.INTER_AREA))
        ok, encoded = cv2.imencode(".jpg", bgr, [int(cv2.IMWRITE_JPEG_QUALITY), self.quality])
        if not ok:
            raise ImageError("JPEG encoding failed")
        return bytes(encoded.tobytes())

    def compressed(self, data: bytes) -> bytes:
        """A JPEG or PNG image, as a JPEG of the target size."""
        size = jpeg_size(data)
        if size == self.target:
            return data
        flag = cv2.IMREAD_COLOR
        if size is not None and self.reduced_decoding:
            _, flag = reduction_flag(size, self.target)
        bgr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flag)
        if bgr is None:
            raise ImageError("the compressed image does not decode (neither JPEG nor PNG?)")
        return self._encode(np.asarray(bgr, dtype=np.uint8))

    def message(self, message: Any) -> bytes:
        """Any supported image message: CompressedImage (ROS or Foxglove), Image, RawImage."""
        if _is_raw(message):
            return self._encode(
                raw_to_bgr(
                    str(message.encoding),
                    int(message.width),
                    int(message.height),
                    int(message.step),
                    message.data,
                )
            )
        data = message.data
        return self.compressed(data if isinstance(data, bytes) else bytes(data))


def decode_jpeg(data: bytes, out: NDArray[np.uint8] | None = None) -> NDArray[np.uint8]:
    """A stored JPEG as an RGB array (height, width, 3), channels last.

    With `out` (a C-contiguous uint8 array of the image's shape) the image is decoded straight
    into it, with no copy. libjpeg-turbo through simplejpeg: the same pixels as OpenCV's decoder,
    a fifth faster, and it writes RGB itself.
    """
    try:
        image = simplejpeg.decode_jpeg(data, "RGB", buffer=out)
    except ValueError as err:
        raise ImageError(f"the stored image does not decode: {err}") from None
    if out is not None and image.shape != out.shape:
        raise ImageError(f"the cameras' images differ in size: {image.shape} and {out.shape}")
    return np.asarray(image, dtype=np.uint8)


#: Raw encodings a label image may have: its dtype and channels.
_LABEL_ENCODINGS = {
    "16UC1": ("<u2", 1),
    "mono16": ("<u2", 1),
    "32FC1": ("<f4", 1),
    "mono8": ("u1", 1),
    "8UC1": ("u1", 1),
    "32FC2": ("<f4", 2),
}
#: Which encodings each label kind accepts.
_KIND_ENCODINGS = {
    "depth": ("16UC1", "mono16", "32FC1"),
    "segmentation": ("mono8", "8UC1"),
    "flow": ("32FC2",),
}
#: KITTI's flow PNG: 16-bit (u, v, valid), each vector component as value * 64 + 2^15.
FLOW_PNG_SCALE, FLOW_PNG_ZERO = 64.0, 2.0**15


def label_png(message: Any, kind: str, width: int, height: int) -> bytes:
    """A label image message (sensor_msgs/Image) as a PNG of the dataset size: depth as 16-bit
    millimetres (32FC1 metres are converted), segmentation as 8-bit class ids, optical flow
    (32FC2 pixels, NaN where unknown) in KITTI's 16-bit flow format; resized by nearest
    neighbour (a class, a distance or a vector is never blended with its neighbour), flow
    vectors scaled to the new pixels."""
    encoding = str(message.encoding)
    if encoding not in _KIND_ENCODINGS[kind]:
        raise ImageError(
            f"{kind} image encoding '{encoding}' is not supported; drivelog reads "
            + ", ".join(_KIND_ENCODINGS[kind])
        )
    name, channels = _LABEL_ENCODINGS[encoding]
    dtype = np.dtype(name)
    w, h, step = int(message.width), int(message.height), int(message.step)
    buf = np.frombuffer(bytes(message.data), dtype=np.uint8)
    row = w * channels * dtype.itemsize
    if len(buf) < h * step or step < row:
        raise ImageError(f"{kind} image of {w}x{h} has too few bytes")
    values = buf[: h * step].reshape(h, step)[:, :row].copy().view(dtype)
    if kind == "flow":
        return _flow_png(values.reshape(h, w, 2), width, height)
    if kind == "depth":
        if dtype.kind == "f":
            values = np.nan_to_num(values * 1000.0, nan=0.0, posinf=0.0)
        values = np.clip(values, 0, 65535).astype(np.uint16)
    if (w, h) != (width, height):
        values = cv2.resize(values, (width, height), interpolation=cv2.INTER_NEAREST)
    return _png(values, kind)


def _flow_png(flow: NDArray[np.float32], width: int, height: int) -> bytes:
    h, w = flow.shape[:2]
    if (w, h) != (width, height):
        resized = cv2.resize(flow, (width, height), interpolation=cv2.INTER_NEAREST)
        flow = np.asarray(resized * np.array([width / w, height / h]), dtype=np.float32)
    valid = np.isfinite(flow).all(axis=-1)
    coded = np.clip(np.nan_to_num(flow) * FLOW_PNG_SCALE + FLOW_PNG_ZERO, 0, 65535)
    # OpenCV writes BGR: the file's channels are then (u, v, valid), as KITTI's are.
    bgr = np.stack([valid, coded[..., 1], coded[..., 0]], axis=-1).astype(np.uint16)
    return _png(bgr, "flow")


def _png(values: NDArray[Any], kind: str) -> bytes:
    ok, png = cv2.imencode(".png", np.ascontiguousarray(values))
    if not ok:
        raise ImageError(f"PNG encoding of a {kind} image failed")
    return bytes(png.tobytes())


def decode_flow(data: bytes) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
    """A stored flow PNG as (2, H, W) pixels and (H, W) validity."""
    values = decode_label(data)
    if values.ndim != 3 or values.dtype != np.uint16:
        raise ImageError("the stored flow image is not a 16-bit (u, v, valid) PNG")
    flow = (values[..., [2, 1]].astype(np.float32) - FLOW_PNG_ZERO) / FLOW_PNG_SCALE
    return np.ascontiguousarray(flow.transpose(2, 0, 1)), values[..., 0] > 0


def decode_label(data: bytes) -> NDArray[Any]:
    """A stored label PNG as an array: (H, W) uint16 millimetres or uint8 class ids, or a flow
    PNG's (H, W, 3) uint16 (decode_flow)."""
    values = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if values is None:
        raise ImageError("the stored label image does not decode")
    return np.asarray(values)
