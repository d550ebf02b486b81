"""The settings of the library's stages, as frozen dataclasses with commented defaults.

This module imports nothing but the standard library, so that the command line can show every
default (`drivelog train --help`) without loading torch, OpenCV or pandas.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Literal

#: The paper's policies: single view, multi-view, multi-view with optical flow.
MODELS = ("sv", "mv", "mvf")
#: The containers drivelog writes (`drivelog synth`).
LogFormat = Literal["mcap", "ros1", "ros2"]
FORMATS: tuple[LogFormat, ...] = ("mcap", "ros1", "ros2")
#: How `drivelog features` stores each value (docs/features.md).
FEATURE_DTYPES = ("float16", "float32")
#: Where a trajectory comes from (`drivelog annotate-routes --source`).
Source = Literal["gnss", "odometry", "dead-reckoning"]
SOURCES: tuple[Source, ...] = ("gnss", "odometry", "dead-reckoning")
#: What `drivelog export` does with the frames a policy drove (docs/dagger.md).
Relabel = Literal["none", "expert"]
RELABELS: tuple[Relabel, ...] = ("none", "expert")


@dataclass(frozen=True)
class SynthConfig:
    """What `drivelog synth` makes."""

    minutes: float = 2.0
    seed: int = 0
    camera_width: int = 320
    camera_height: int = 180
    jpeg_quality: int = 90
    command_lookahead_m: float = 20.0  # a turn's command starts this far before its arc
    frame_drop_share: float = 0.004
    camera_jitter_ms: float = 1.5
    side_offset_ms: float = 3.0
    gnss_noise_m: float = 0.5  # white noise per fix
    gnss_bias_m: float = 1.0  # slowly wandering bias (20 s correlation)
    labels: bool = False  # also write the front camera's depth and segmentation


@dataclass(frozen=True)
class RouteConfig:
    """Thresholds of turn detection; docs/routes.md justifies the defaults."""

    turn_angle_deg: float = 45.0  # a manoeuvre turning less than this is not a turn
    curvature_per_m: float = 1 / 30  # path curvature that marks a manoeuvre (radius < 30 m)
    lookahead_m: float = 20.0  # the command starts this far before the turn
    smoothing_m: float = 8.0  # positions are fitted over +- this much path
    heading_pad_m: float = 8.0  # heading change is measured this far beyond each end
    merge_gap_m: float = 6.0  # high-curvature stretches closer than this are one manoeuvre
    outlier_m: float = 15.0  # a fix this far from the fitted path is rejected
    grid_m: float = 1.0  # the distance step of the heading profile
    fusion_m: float = 30.0  # GNSS corrects dead reckoning's heading over +- this much path
    fusion_max_disagreement_deg: float = 8.0  # beyond this spread, dead reckoning is not used
    start_fraction: float = 0.1  # a turn starts where 10 % of its heading change is done
    end_fraction: float = 0.8  # and ends where 80 % is (the car lags the road: docs/routes.md)


@dataclass(frozen=True)
class ExportConfig:
    """What `drivelog export` makes."""

    horizon_s: float = 1.0  # the motion plan's horizon (the paper: 1 s)
    val_fraction: float = 0.1  # of the training datasets' episodes
    shard_mb: float = 256.0  # target shard size
    rows_per_group: int = 256  # Parquet row group: the unit a loader streams
    seed: int = 0
    data_fraction: float = 1.0  # keep only the earliest share of the training frames
    flow: bool = False  # also store each row's previous front frame (for MVF's optical flow)
    # Frames the policy drove (`engaged` 1): "none" leaves them out, "expert" gives them the
    # expert's plan from their state as targets (drive logs only; docs/dagger.md).
    relabel: Relabel = "none"
    takeover_weight: float = 3.0  # multiplies the weight of frames near a takeover,
    takeover_window_s: float = 3.0  # within this many seconds of it


@dataclass(frozen=True)
class LeRobotConfig:
    """What `drivelog export --format lerobot` makes (docs/lerobot.md)."""

    val_fraction: float = 0.1  # of the training datasets' episodes, as in the shards
    seed: int = 0
    data_fraction: float = 1.0  # keep only the earliest share of the training episodes
    # Raw signal samples per frame and signal: 0 takes the fewest that hold every sample of
    # every episode (7 for 100 Hz CAN at 15 Hz frames, 14 across a dropped frame); fewer
    # leave some out, counted.
    signal_window: int = 0
    crf: int = 30  # the video encoder's constant rate factor (LeRobot's default: 30)


@dataclass(frozen=True)
class ImportConfig:
    """What `drivelog import` reads from a LeRobot dataset where its names are not drivelog's
    (docs/lerobot.md)."""

    cameras: dict[str, str] = field(default_factory=dict)  # role: video feature key
    signals: dict[str, str] = field(default_factory=dict)  # name: FEATURE or FEATURE:INDEX
    profile: str | None = None  # a vehicle profile for its [vehicle] (routes' dead reckoning)
    jpeg_quality: int = 90


@dataclass(frozen=True)
class TrainConfig:
    """How `drivelog train` trains; the defaults are the paper's."""

    model: str = "sv"
    steps: int = 200_000
    batch_size: int = 256  # global: divided between distributed ranks
    lr: float = 0.01
    momentum: float = 0.9
    weight_decay: float = 1e-4
    gamma: float = 0.8  # the loss's discount per second of look-ahead (the paper gives none)
    loss_weights: tuple[float, float] = (1.0, 1.0)  # speed, steering (standardised units)
    e2e: bool = False  # train perception too (SVE2E, SVE2EPT, the fine-tune stage of SVE2EFT)
    width: float = 1.0  # the model's channel multiplier (1: Table 2)
    workers: int = 2  # DataLoader workers per process
    seed: int = 0
    checkpoint_every: int = 5000
    val_every: int = 1000
    log_every: int = 50
    epoch_size: int | None = None  # samples per epoch (default: the training rows)
    data_fraction: float = 1.0  # the earliest share of the training data in time (SV75...)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class ClosedLoopConfig:
    """How `drivelog drive` drives (docs/drive.md)."""

    town: int = 1000  # the test town's seed; synth drives use their own seed's town
    attempts: int = 1  # drives of each route direction, each with its own seed
    traffic: bool = False  # also drive every attempt behind a pace car
    camera_size: tuple[int, ...] | None = None  # width, height; default: the run's images
    # How far before a turn its command comes on; default: the run's training data's onset
    # (its shards' `command_onset_m`), else annotate-routes' default.
    command_onset_m: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)
