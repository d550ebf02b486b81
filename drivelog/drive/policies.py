"""The policies `drivelog drive` puts in the loop: a trained run, and the two baselines.

A trained run sees what training showed it: its cameras (the synth rig's front, left and right),
rendered at the car's pose at each frame, at the run's image size, JPEG-encoded at the synth
logs' quality and decoded by the loader's own decoder; the route command one-hot; for MVF the
front frame before, for its flow model (the first frame after a takeover has none and is paired
with itself, as an episode's first frame is in training).
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager

import cv2
import numpy as np
import torch
from numpy.typing import NDArray

from drivelog.drive.loop import Expert, Plan, View
from drivelog.drive.town import Attempt
from drivelog.images import decode_jpeg
from drivelog.model import DrivingPolicy
from drivelog.synth.log import daylight
from drivelog.synth.render import RIG, CameraRenderer, render_size, to_size
from drivelog.synth.world import StreetGrid

JPEG_QUALITY = 90  # drivelog synth's default, which the training images went through


class ConstantPolicy:
    """The `constant` baseline: the training split's mean speed and steering, held."""

    def __init__(self, speed: float, steering: float) -> None:
        self.fixed = Plan(speed, 0.0, steering, 0.0)

    def plan(self, view: View) -> Plan:
        return self.fixed


class Cameras:
    """The synth rig's views from the car, as training images are made."""

    def __init__(self, town: int, names: tuple[str, ...], size: tuple[int, int]) -> None:
        grid = StreetGrid(seed=town)
        rendered = render_size(*size)
        rig = {camera.name: camera for camera in RIG}
        self.renderers = {name: CameraRenderer(grid, rig[name], *rendered) for name in names}
        self.size, self.brightness = size, daylight(town)
        self.params = [int(cv2.IMWRITE_JPEG_QUALITY), JPEG_QUALITY]

    def images(self, view: View) -> list[NDArray[np.uint8]]:
        """Each camera's RGB image at the view's pose."""
        out = []
        for renderer in self.renderers.values():
            frame = renderer.render(
                view.car.x, view.car.y, view.car.yaw, view.lead_pose, self.brightness
            )
            ok, jpeg = cv2.imencode(".jpg", to_size(frame, *self.size).bgr, self.params)
            assert ok, "OpenCV failed to encode a JPEG"
            out.append(decode_jpeg(jpeg.tobytes()))
        return out


class RunPolicy:
    """A trained run's model in the loop, on CPU or CUDA."""

    def __init__(self, model: DrivingPolicy, cameras: Cameras, device: torch.device) -> None:
        self.model, self.cameras, self.device = model.to(device).eval(), cameras, device
        self.previous: tuple[float, NDArray[np.uint8]] | None = None  # (t, front RGB)
        self.seconds = {"render": 0.0, "policy": 0.0}  # wall time spent, for the benchmark

    @torch.inference_mode()
    def plan(self, view: View) -> Plan:
        start = time.perf_counter()
        images = self.cameras.images(view)
        rendered = time.perf_counter()
        cameras = torch.from_numpy(np.stack(images))[None].to(self.device)
        command = torch.zeros(1, 3, device=self.device)
        command[0, view.command] = 1.0
        previous = None
        if self.model.cfg.flow:
            front = images[0]
            fresh = self.previous is not None and view.t - self.previous[0] < 0.1
            before = self.previous[1] if fresh and self.previous is not None else front
            previous = torch.from_numpy(before)[None].to(self.device)
            self.previous = (view.t, front)
        plan = self.model.denormalise(self.model(cameras, command, previous))[0].cpu().numpy()
        (speed, speed_slope), (steering, steering_slope) = plan.astype(float)
        self.seconds["render"] += rendered - start
        self.seconds["policy"] += time.perf_counter() - rendered
        return Plan(float(speed), float(speed_slope), float(steering), float(steering_slope))


@contextmanager
def one_thread() -> Iterator[None]:
    """Torch and OpenCV on one thread while a policy drives. A plan is one sample: more threads
    gain nothing (an attempt of a micro SV took 1.36 s on one thread, 1.57 s on two), and when
    other processes share the cores torch's spinning threads slow it fourteenfold (31 s against
    2.2 s beside two busy loops on this 2-core machine)."""
    threads = torch.get_num_threads(), cv2.getNumThreads()
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads[0])
        cv2.setNumThreads(threads[1])


def policy_for(
    name: str,
    attempt: Attempt,
    town: int,
    seed: int,
    *,
    model: DrivingPolicy | None = None,
    size: tuple[int, int] = (320, 180),
    means: tuple[float, float] = (0.0, 0.0),
) -> Expert | ConstantPolicy | RunPolicy:
    """The policy that drives one attempt: `expert` (the synth driver's plan for the attempt's
    route), `constant`, or a run's `model`."""
    if name == "expert":
        return Expert(attempt.path, seed)
    if name == "constant":
        return ConstantPolicy(*means)
    assert model is not None, name
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return RunPolicy(model, Cameras(town, model.cfg.cameras, size), device)
