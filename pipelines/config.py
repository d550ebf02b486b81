"""The settings of the stages that pipelines/ adds, and the names the command line shows.

Standard library only, like drivelog.config: `drivelog COMMAND --help` loads no heavy module.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from drivelog.config import INGEST_UNIT_S, MINUTES, SPEED_BINS, STEERING_BINS
from drivelog.settings import (
    BATCH,
    BINS,
    CHANNEL_SCALE,
    COUNT,
    CPU_IMAGE_SIZE,
    IMAGE_SIDE,
    LEARNING_RATE,
    SEED,
    WORKERS,
    Range,
    choice,
    number,
    switch,
)
from pipelines.executor import ExecutorConfig

#: The balance report's file name in a dataset.
REPORT = "balance.png"
#: The bundled experiment plans (`drivelog experiment`).
PLANS = Path(__file__).parent / "plans"
#: The name of the constant predictor beside the evaluated runs.
BASELINE = "constant"
#: The synth driver's plan as a policy: `drivelog drive expert` (privileged, the referee's best).
EXPERT = "expert"
#: What `drivelog view` adds to a folder it shows (a run's, a dataset's): its Rerun recording.
RECORDING = "view.rrd"


@dataclass(frozen=True)
class BalanceConfig:
    """The bin counts and what is balanced together; see docs/balance.md for why these
    defaults."""

    steering_bins: int = number(STEERING_BINS, BINS, "steering bins K (default {default})")
    speed_bins: int = number(SPEED_BINS, BINS, "speed bins K2 per steering bin (default {default})")
    # "all": the paper's rule over every frame; "command": the same rule inside each route
    # command's frames on its own, each command keeping its frame count (needs annotate-routes).
    within: Literal["all", "command"] = choice(
        "all",
        "balance all frames together (the paper's rule; the default), or each route "
        "command's frames on their own, each command keeping its frame count (needs "
        "annotate-routes first; docs/balance.md)",
    )


@dataclass(frozen=True)
class PretrainConfig:
    steps: int = number(5000, COUNT, "default {default}")
    batch_size: int = number(32, BATCH, "default {default}")
    # AdamW: reconstruction trains faster with it than with SGD.
    lr: float = number(1e-3, LEARNING_RATE, "AdamW (default {default:g})")
    # Must match the policy's: the encoder's channels are the policy's.
    channel_scale: float = number(1.0, CHANNEL_SCALE, "the policy's --channel-scale", metavar="S")
    workers: int = number(2, WORKERS, "loader workers ({default})")
    seed: int = number(0, SEED, "random seed (default {default})")


@dataclass(frozen=True)
class DemoConfig:
    # Each of the three training drives (the held-out drive is 1 minute), and training steps
    # of batch 32: the least data and training measured to drive five times farther per
    # intervention than the constant predictor (docs/drive.md).
    minutes: float = number(2.0, MINUTES, "each training drive ({default:g})")
    steps: int = number(2400, COUNT, "training steps ({default})")
    pretrain_steps: int = number(300, COUNT, "perception pretraining steps ({default})")
    channel_scale: float = number(0.25, CHANNEL_SCALE)  # the model's channel multiplier
    camera_size: tuple[int, int] = number(CPU_IMAGE_SIZE, IMAGE_SIDE)  # width, height


@dataclass(frozen=True)
class IngestConfig:
    """How `drivelog ingest` runs."""

    # Units at once: local worker processes (default one per core), or Ray tasks (default the
    # cluster's CPUs). The same count gives the same units, so the same bytes, on either executor.
    workers: int | None = number(
        None,
        Range(1, 256),
        "units at once: worker processes (default: one per core), or with --executor ray, "
        "Ray tasks (default: the cluster's CPUs)",
    )
    # Front-camera seconds per unit of work.
    unit_s: float = number(INGEST_UNIT_S, Range(0, 3600, above=True))
    force: bool = switch("redo logs that are already ingested")  # even those whose record matches
    executor: str = "local"  # "local" or "ray" (pipelines.executor)
    ray_address: str | None = None
    retries: int = number(
        3, Range(0, 100), "extra tries for a unit whose worker process dies (default: {default})"
    )

    def executor_config(self) -> ExecutorConfig:
        return ExecutorConfig(self.executor, self.workers, self.ray_address, self.retries)
