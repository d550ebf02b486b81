"""Closed-loop speed: the environment's ticks per second, and simulated seconds per wall second
for the demo's model and camera size.

First the environment alone: the expert's plan through drivelog.sim.env.DrivingEnv without
cameras under the referee (drivelog.drive.referee), route A of the test town, in 100 Hz ticks
per wall second; the bar: 1,000 per core. Then SV, MV and MVF at the demo's channel scale (0.25)
and camera size (160x90), asked for a plan at every frame of route A, on one core (torch and OpenCV
on one thread, as `drivelog drive` runs them: drivelog.drive.policies.one_thread), while the
expert's plan drives the car (so that the whole route is driven with the policy's full cost
paid at every frame, whatever the model's weights). Prints the split of the wall time between
rendering the cameras, the model and the rest (the car, the referee, the pace car), the SV ratio
last; the bar: at least 5x real time.
"""

from __future__ import annotations

import sys
import time
from typing import Any

import torch
from table import report_figure

from drivelog.drive.policies import ExpertPolicy, RunPolicy, one_thread
from drivelog.drive.referee import Referee
from drivelog.model import DrivingPolicy, ModelConfig
from drivelog.sim.car import Plan
from drivelog.sim.env import DrivingEnv
from drivelog.sim.town import town_attempts
from pipelines.config import DemoConfig

REQUIRED_TICKS = 1000.0
REQUIRED_REAL_TIME = 5.0


def drive(env: DrivingEnv, policy: Any) -> tuple[float, float]:
    """Simulated seconds and wall seconds of route A driven by `policy`."""
    referee = Referee(env)
    start = time.perf_counter()
    observation, info = referee.reset(seed=0, options={"attempt": town_attempts()[0]})
    done = False
    while not done:
        action = policy.plan(observation, info).action()
        observation, _, terminated, truncated, info = referee.step(action)
        done = terminated or truncated
    wall = time.perf_counter() - start
    assert referee.result.completed and not referee.result.interventions
    return env.t, wall


class Shadow:
    """Pays a run's full cost at every frame, drives with the expert's plan."""

    def __init__(self, run: RunPolicy) -> None:
        self.run = run

    def plan(self, observation: dict[str, Any], info: dict[str, Any]) -> Plan:
        self.run.plan(observation, info)
        plan: Plan = info["expert"]
        return plan


def measure(kind: str) -> tuple[float, dict[str, float]]:
    demo = DemoConfig()
    model = DrivingPolicy(ModelConfig(kind=kind, channel_scale=demo.channel_scale))
    env = DrivingEnv(cameras=model.cfg.cameras, size=demo.camera_size)
    run = RunPolicy(model, torch.device("cpu"))
    with one_thread():
        simulated, wall = drive(env, Shadow(run))
    assert env.sensor is not None
    split = {"render": env.sensor.seconds, "model": run.seconds}
    split["rest"] = wall - sum(split.values())
    return simulated / wall, split


def main() -> int:
    env = DrivingEnv(cameras=())
    simulated, wall = drive(env, ExpertPolicy())
    ticks = simulated * 100 / wall
    print(f"environment without cameras: {ticks:,.0f} ticks per wall s (100 Hz ticks)")
    ratios = {}
    for kind in ("mv", "mvf", "sv"):
        ratio, split = measure(kind)
        ratios[kind] = ratio
        shares = ", ".join(f"{name} {seconds:.1f} s" for name, seconds in split.items())
        print(f"{kind.upper():3s}: {ratio:5.2f} simulated s per wall s ({shares})")
    print(f"ticks per s without cameras / {REQUIRED_TICKS:g}: {ticks / REQUIRED_TICKS:.1f}")
    print(
        f"ratio (SV, 160x90, one core): {ratios['sv']:.2f} (required: at least "
        f"{REQUIRED_REAL_TIME:g})"
    )
    met = report_figure(
        "env ticks per wall s, no cameras", ticks, "100 Hz real time", at_least=REQUIRED_TICKS
    )
    met &= report_figure(
        "SV closed loop, simulated s per wall s (160x90)",
        ratios["sv"],
        "real time",
        at_least=REQUIRED_REAL_TIME,
    )
    return 0 if met else 1


if __name__ == "__main__":
    sys.exit(main())
