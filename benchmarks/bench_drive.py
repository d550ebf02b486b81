"""Closed-loop speed: simulated seconds per wall second for the demo's model and camera size.

The SV model at the demo's width (0.25) and camera size (160x90) is asked for a plan at every
frame of route A of the test town, on one core (torch and OpenCV on one thread, as `drivelog
drive` runs them: drivelog.drive.policies.one_thread), while the synth
driver's plan drives the car (so that the whole route is driven with the policy's full cost paid
at every frame, whatever the model's weights). Prints the split of the wall time between
rendering the cameras, the policy (model and flow) and the rest (the car, the safety driver,
the pace car), for SV and for MV and MVF, the SV ratio last; the bar: at least 1x real time.
"""

from __future__ import annotations

import sys
import time

import torch

from drivelog.drive.loop import Expert, LoopConfig, Plan, View, drive_attempt
from drivelog.drive.policies import Cameras, RunPolicy, one_thread
from drivelog.drive.town import town_attempts
from drivelog.model import DrivingPolicy, ModelConfig
from pipelines.config import DemoConfig

REQUIRED = 1.0


class Shadow:
    """Pays a run's full cost at every frame, drives with the expert's plan."""

    def __init__(self, run: RunPolicy, expert: Expert) -> None:
        self.run, self.expert = run, expert

    def plan(self, view: View) -> Plan:
        self.run.plan(view)
        return self.expert.plan(view)


def measure(kind: str) -> tuple[float, dict[str, float]]:
    demo = DemoConfig()
    attempt = town_attempts()[0]
    model = DrivingPolicy(ModelConfig(kind=kind, width=demo.width))
    cameras = Cameras(1000, model.cfg.cameras, (demo.camera_width, demo.camera_height))
    run = RunPolicy(model, cameras, torch.device("cpu"))
    start = time.perf_counter()
    with one_thread():
        result = drive_attempt(attempt, Shadow(run, Expert(attempt.path, 0)), LoopConfig())
    wall = time.perf_counter() - start
    assert result.completed and not result.interventions
    split = {**run.seconds, "rest": wall - sum(run.seconds.values())}
    return result.trace["t"][-1] / wall, split


def main() -> int:
    ratios = {}
    for kind in ("mv", "mvf", "sv"):
        ratio, split = measure(kind)
        ratios[kind] = ratio
        shares = ", ".join(f"{name} {seconds:.1f} s" for name, seconds in split.items())
        print(f"{kind.upper():3s}: {ratio:5.2f} simulated s per wall s ({shares})")
    print(f"ratio (SV, 160x90, one core): {ratios['sv']:.2f} (required: at least {REQUIRED})")
    return 0 if ratios["sv"] >= REQUIRED else 1


if __name__ == "__main__":
    sys.exit(main())
