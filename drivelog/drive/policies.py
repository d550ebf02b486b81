"""The policies `drivelog drive` puts in the loop: a trained run, and the two baselines.

A trained run sees what training showed it: its cameras' images (the environment's sensor at
the run's image size), the route command one-hot; for MVF the front frame before, for its flow
model (the first frame after a takeover has none and is paired with itself, as an episode's
first frame is in training).
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import cv2
import numpy as np
import torch
from numpy.typing import NDArray

from drivelog.model import DrivingPolicy
from drivelog.sim.car import Plan


class ConstantPolicy:
    """The `constant` baseline: the training split's mean speed and steering, held."""

    def __init__(self, speed: float, steering: float) -> None:
        self.fixed = Plan(speed, 0.0, steering, 0.0)

    def plan(self, observation: dict[str, Any], info: dict[str, Any]) -> Plan:
        return self.fixed


class ExpertPolicy:
    """The `expert` baseline: the synth driver's plan from each frame's state (privileged: it
    reads the route and the pace car, through `info`)."""

    def plan(self, observation: dict[str, Any], info: dict[str, Any]) -> Plan:
        expert: Plan = info["expert"]
        return expert


class RunPolicy:
    """A trained run's model in the loop, on CPU or CUDA."""

    def __init__(self, model: DrivingPolicy, device: torch.device) -> None:
        self.model, self.device = model.to(device).eval(), device
        self.previous: NDArray[np.uint8] | None = None  # the front image of the frame before
        self.seconds = 0.0  # wall time spent in the model, for the benchmark

    @torch.inference_mode()
    def plan(self, observation: dict[str, Any], info: dict[str, Any]) -> Plan:
        start = time.perf_counter()
        images: NDArray[np.uint8] = observation["cameras"]
        cameras = torch.from_numpy(images)[None].to(self.device)
        command = torch.zeros(1, 3, device=self.device)
        command[0, observation["command"]] = 1.0
        previous = None
        if self.model.cfg.flow:
            front = images[0]
            fresh = self.previous is not None and not info["resumed"]
            before = self.previous if fresh and self.previous is not None else front
            previous = torch.from_numpy(before)[None].to(self.device)
            self.previous = front
        plan = self.model.denormalise(self.model(cameras, command, previous))[0].cpu().numpy()
        (speed, speed_slope), (steering, steering_slope) = plan.astype(float)
        self.seconds += time.perf_counter() - start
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
    *,
    model: DrivingPolicy | None = None,
    means: tuple[float, float] = (0.0, 0.0),
) -> ExpertPolicy | ConstantPolicy | RunPolicy:
    """The policy that drives: `expert` (the synth driver's plan), `constant`, or a run's
    `model` (which sees the cameras of model.cfg.cameras)."""
    if name == "expert":
        return ExpertPolicy()
    if name == "constant":
        return ConstantPolicy(*means)
    assert model is not None, name
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return RunPolicy(model, device)
