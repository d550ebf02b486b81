"""An attempt's log: what the car did closed loop, as `drivelog synth` logs a drive.

The cameras (the synth rig at the policy's image size), raw CAN at 100 Hz and GNSS at 10 Hz come
from drivelog.synth's own writer, fed the attempt's 100 Hz trace instead of the synth driver's,
so that `drivelog ingest` reads the log with the synth profile at that size. Two more topics
(std_msgs/Float32, at every front-camera frame): ENGAGED_TOPIC, 1 while the policy drove and 0
while the safety driver did (from a takeover's frame on); INTERVENTION_TOPIC, at the first frame
at or after a takeover its type's code (drivelog.sim.safety's INTERVENTIONS, numbered from
0), else -1. And the expert's plan from each frame's state, whoever drove (DAgger's labels):
EXPERT_STEERING_TOPIC (the profile's steering unit) and EXPERT_ACCEL_TOPIC (m/s², the slope
of its speed plan, whose value is the car's speed).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from drivelog.config import SynthConfig
from drivelog.drive.referee import TRACED, AttemptResult
from drivelog.sim.driver import DriveTrace
from drivelog.sim.parked import ParkedCar
from drivelog.sim.town import Attempt
from drivelog.synth.log import SyntheticDrive, write_log

ENGAGED_TOPIC = "/drive/engaged"
INTERVENTION_TOPIC = "/drive/intervention"
EXPERT_STEERING_TOPIC = "/drive/expert_steering"
EXPERT_ACCEL_TOPIC = "/drive/expert_accel"
#: What the synth profile adds to read them (drive.profile.toml): the frames' `engaged` and
#: `intervention` columns.
SIGNALS_TOML = f"""
[signals.engaged]            # 1 while the policy drove, 0 while the safety driver did
topic = "{ENGAGED_TOPIC}"
field = "data"

[signals.intervention]       # a takeover's type code at its first frame, else -1
topic = "{INTERVENTION_TOPIC}"
field = "data"

[signals.expert_steering]    # the expert's steering from this frame's state
topic = "{EXPERT_STEERING_TOPIC}"
field = "data"

[signals.expert_accel]       # the expert's acceleration from this frame's state, m/s²
topic = "{EXPERT_ACCEL_TOPIC}"
field = "data"
"""


def attempt_drive(
    result: AttemptResult, attempt: Attempt, town: int, size: tuple[int, int]
) -> SyntheticDrive:
    """The attempt as a synth drive in its town, at the policy's image size."""
    trace = DriveTrace(**{name: np.asarray(result.trace[name]) for name in TRACED})
    cfg = SynthConfig(minutes=float(trace.t[-1]) / 60, seed=town, camera_size=size)
    parked = [ParkedCar(s) for s in result.parked_m]
    return SyntheticDrive(cfg, driven=(attempt.path, trace), parked=parked)


def first_seconds(result: AttemptResult, seconds: float) -> AttemptResult:
    """The attempt as far as `seconds` into it: its trace, the expert's plans and the
    interventions up to then (the scores stay the whole attempt's)."""
    t = np.asarray(result.trace["t"])
    n = max(int(np.searchsorted(t, seconds, side="right")), 2)  # a log needs two ticks
    asked = int(np.searchsorted(np.asarray(result.expert["t"]), t[n - 1], side="right"))
    return replace(
        result,
        trace={name: list(values[:n]) for name, values in result.trace.items()},
        expert={name: list(values[:asked]) for name, values in result.expert.items()},
        interventions=[i for i in result.interventions if i.t <= t[n - 1]],
    )


def write_attempt_log(
    result: AttemptResult,
    attempt: Attempt,
    town: int,
    size: tuple[int, int],
    path: Path,
    seconds: float | None = None,
) -> int:
    """Write the attempt's MCAP log to `path`, or with `seconds` its first that many seconds
    (as long as another driver drove it: DAgger's control); returns the number of messages."""
    if seconds is not None:
        result = first_seconds(result, seconds)
    drive = attempt_drive(result, attempt, town, size)
    t = np.asarray(result.trace["t"])
    frames = drive.front_t
    at = np.clip(np.searchsorted(t, frames, side="right") - 1, 0, len(t) - 1)
    engaged = np.asarray(result.trace["engaged"])[at]
    taken = np.full(frames.size, -1.0)
    for intervention in result.interventions:  # at the first frame at or after it
        k = min(int(np.searchsorted(frames, intervention.t)), frames.size - 1)
        taken[k] = intervention.kind
        engaged[k] = 0.0  # the safety driver drives from that frame on, even at its very tick
    # The expert's plan at the loop's last frame tick at or before each of the log's frames.
    expert = {name: np.asarray(v) for name, v in result.expert.items()}
    asked = np.clip(np.searchsorted(expert["t"], frames, side="right") - 1, 0, expert["t"].size - 1)
    floats = {
        ENGAGED_TOPIC: (frames, engaged),
        INTERVENTION_TOPIC: (frames, taken),
        EXPERT_STEERING_TOPIC: (frames, expert["steering"][asked]),
        EXPERT_ACCEL_TOPIC: (frames, expert["speed_slope"][asked]),
    }
    return write_log(drive, path, "mcap", floats=floats)
