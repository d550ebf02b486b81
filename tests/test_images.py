"""Image transcoding: every supported image message to a JPEG of the stored size."""

from __future__ import annotations

from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from drivelog.images import ImageError, Transcoder, jpeg_size, raw_to_bgr, reduction_flag


def jpeg(width: int, height: int) -> bytes:
    image = np.zeros((height, width, 3), np.uint8)
    image[:, : width // 2] = (255, 0, 0)  # left half blue (BGR)
    return cv2.imencode(".jpg", image)[1].tobytes()


def test_jpeg_size_reads_the_frame_header_without_decoding() -> None:
    assert jpeg_size(jpeg(1280, 720)) == (1280, 720)
    assert jpeg_size(b"\x89PNG\r\n") is None


@pytest.mark.parametrize(
    ("size", "target", "factor"),
    [
        ((1280, 720), (320, 180), 4),
        ((1280, 720), (640, 360), 2),
        ((1280, 720), (400, 300), 2),
        ((1280, 720), (1280, 720), 1),
        ((2560, 1440), (320, 180), 8),
    ],
)
def test_the_largest_reduction_that_keeps_the_target_size(
    size: tuple[int, int], target: tuple[int, int], factor: int
) -> None:
    assert reduction_flag(size, target)[0] == factor


def test_a_jpeg_of_the_target_size_passes_through_byte_for_byte() -> None:
    data = jpeg(320, 180)
    assert Transcoder(320, 180).compressed(data) is data


def test_a_large_jpeg_is_stored_at_the_target_size_with_its_content() -> None:
    out = Transcoder(320, 180).compressed(jpeg(1280, 720))
    image = cv2.imdecode(np.frombuffer(out, np.uint8), cv2.IMREAD_COLOR)
    assert image.shape == (180, 320, 3)
    assert image[90, 40, 0] > 200 and image[90, 280, 0] < 50  # blue left, black right


def test_a_png_is_transcoded_to_jpeg() -> None:
    png = cv2.imencode(".png", np.full((60, 80, 3), 128, np.uint8))[1].tobytes()
    out = Transcoder(40, 30).compressed(png)
    assert out[:2] == b"\xff\xd8" and jpeg_size(out) == (40, 30)


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "rgba8", "bgra8", "mono8", "mono16"])
def test_raw_images_of_each_encoding_become_bgr(encoding: str) -> None:
    height, width = 4, 6
    channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "mono16": 1}[encoding]
    dtype = np.uint16 if encoding == "mono16" else np.uint8
    array = np.zeros((height, width, channels), dtype)
    if encoding in ("rgb8", "rgba8"):
        array[..., 0] = 200  # red
    elif encoding in ("bgr8", "bgra8"):
        array[..., 2] = 200  # red
    else:
        array[...] = 200 * (256 if encoding == "mono16" else 1)
    step = width * channels * array.itemsize
    bgr = raw_to_bgr(encoding, width, height, step, array.tobytes())
    assert bgr.shape == (height, width, 3)
    assert bgr[0, 0, 2] == 200  # red channel, whichever order came in


def test_raw_image_messages_go_through_the_transcoder() -> None:
    array = np.full((36, 64, 3), 90, np.uint8)
    message = SimpleNamespace(encoding="rgb8", width=64, height=36, step=192, data=array.tobytes())
    out = Transcoder(32, 18).message(message)
    assert jpeg_size(out) == (32, 18)


def test_unknown_raw_encoding_and_undecodable_data_are_image_errors() -> None:
    with pytest.raises(ImageError, match="raw image encoding 'yuv422' is not supported"):
        raw_to_bgr("yuv422", 2, 2, 4, bytes(8))
    with pytest.raises(ImageError, match="does not decode"):
        Transcoder(32, 18).compressed(b"\xff\xd8 not really a jpeg")
