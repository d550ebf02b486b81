"""The cameras as a sensor: the synth rig's views from the car, as training images are made.

Each camera renders the town at the car's pose with the other cars in it, at the render size
its output size needs (drivelog.sim.render.render_size), resized to the output size,
JPEG-encoded at the synth logs' quality and decoded by the loader's own decoder, so that a
policy sees in the loop what training showed it.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import cv2
import numpy as np
from numpy.typing import NDArray

from drivelog.images import decode_jpeg
from drivelog.sim.render import RIG, CameraRenderer, render_size, to_size
from drivelog.sim.world import StreetGrid

JPEG_QUALITY = 90  # drivelog synth's default, which the training images went through
Pose = tuple[float, float, float]  # x, y (m) and heading (rad)


class Cameras:
    """The named cameras of the synth rig (front, left, right) at `size` (width, height)."""

    def __init__(
        self, grid: StreetGrid, brightness: float, names: Sequence[str], size: tuple[int, int]
    ) -> None:
        rig = {camera.name: camera for camera in RIG}
        unknown = [name for name in names if name not in rig]
        if unknown or not names:
            raise ValueError(f"cameras must be some of {', '.join(rig)}; got {list(names)}")
        rendered = render_size(*size)
        self.names = tuple(names)
        self.renderers = [CameraRenderer(grid, rig[name], *rendered) for name in names]
        self.size, self.brightness = size, brightness
        self.params = [int(cv2.IMWRITE_JPEG_QUALITY), JPEG_QUALITY]
        self.seconds = 0.0  # wall time spent rendering, for the benchmark

    def images(
        self, car: Pose, lead: Pose | None, parked: Sequence[Pose] = ()
    ) -> list[NDArray[np.uint8]]:
        """Each camera's RGB image from the car at `car`, with the pace car's rear at `lead`
        and parked cars' at `parked`."""
        start = time.perf_counter()
        out = []
        for renderer in self.renderers:
            frame = renderer.render(*car, lead, self.brightness, parked)
            ok, jpeg = cv2.imencode(".jpg", to_size(frame, *self.size).bgr, self.params)
            assert ok, "OpenCV failed to encode a JPEG"
            out.append(decode_jpeg(jpeg.tobytes()))
        self.seconds += time.perf_counter() - start
        return out
