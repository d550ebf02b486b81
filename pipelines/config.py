"""The settings of the stages that pipelines/ adds, and the names the command line shows.

Standard library only, like drivelog.config: `drivelog COMMAND --help` loads no heavy module.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from drivelog.settings import POSITIVE, number

#: The balance report's file name in a dataset.
REPORT = "balance.png"
#: The bundled experiment plans (`drivelog experiment`).
PLANS = Path(__file__).parent / "plans"
#: The name of the constant predictor beside the evaluated runs.
BASELINE = "constant"
#: What later stages add to a folder: evaluations of a run, and a Rerun recording.
EVAL = "eval"
EVAL_FILES = (".json", "-predictions.parquet")  # RUN/eval/SPLIT.json, SPLIT-predictions.parquet
RECORDING = "view.rrd"


@dataclass(frozen=True)
class BalanceConfig:
    """The bin counts and what is balanced together; see docs/balance.md for why these
    defaults."""

    steering_bins: int = number(10, POSITIVE)
    speed_bins: int = number(5, POSITIVE)
    # "all": the paper's rule over every frame; "command": the same rule inside each route
    # command's frames on its own, each command keeping its frame count (needs annotate-routes).
    within: Literal["all", "command"] = "all"


@dataclass(frozen=True)
class PretrainConfig:
    steps: int = 5000
    batch_size: int = 32
    lr: float = 1e-3  # AdamW: reconstruction trains faster with it than with SGD
    width: float = 1.0  # must match the policy's --width
    workers: int = 2
    seed: int = 0


@dataclass(frozen=True)
class DemoConfig:
    # Each of the three training drives (the held-out drive is 1 minute), and training steps
    # of batch 32: the least data and training measured to drive five times farther per
    # intervention than the constant predictor (docs/drive.md).
    minutes: float = 2.0
    steps: int = 2400
    pretrain_steps: int = 300
    width: float = 0.25  # the model's channel multiplier
    camera_width: int = 160
    camera_height: int = 90
