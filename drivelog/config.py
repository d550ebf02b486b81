"""The settings of the library's stages, as frozen dataclasses with commented defaults.

This module imports nothing but the standard library, so that the command line can show every
default (`drivelog train --help`) without loading torch, OpenCV or pandas.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Literal, get_args

from drivelog.settings import (
    BATCH,
    CHANNEL_SCALE,
    COUNT,
    IMAGE_SIDE,
    IMAGE_SIZE,
    LEARNING_RATE,
    METRES,
    PERCENT,
    PROPORTION,
    SEED,
    SHARE,
    WORKERS,
    Range,
    choice,
    number,
    switch,
)

MINUTES = Range(0, 600, above=True)  # of driving
MILLISECONDS = Range(0, 1000)
ANGLE = Range(0, 180, above=True)  # degrees
DRIVE_ATTEMPTS = Range(1, 1000)
TAKEOVER_WEIGHT = Range(0, 1000, above=True)
TAKEOVER_WINDOW = Range(0, 60)  # seconds
PARKED_PER_KM = Range(0, 100)  # at most one every 10 m of kerb, more than the spacing allows
#: Front-camera seconds in one unit of ingest's work (drivelog.ingest.plan_units).
INGEST_UNIT_S = 20.0
#: The balancing's default bins (drivelog.balance): K steering bins (3 since 2026-12-24, shown
#: by the turn study; was 10; docs/balance.md says why), then K2 speed bins inside each. Here,
#: not in drivelog.balance, so that the command line's defaults do not import NumPy.
STEERING_BINS, SPEED_BINS = 3, 5

#: The paper's policies: single view, multi-view, multi-view with optical flow.
Model = Literal["sv", "mv", "mvf"]
MODELS: tuple[str, ...] = get_args(Model)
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

    minutes: float = number(2.0, MINUTES, "drive length (default {default:g})")
    seed: int = number(0, SEED, "random seed (default {default})")
    camera_size: tuple[int, int] = number(IMAGE_SIZE, IMAGE_SIDE)  # width, height in pixels
    jpeg_quality: int = number(90, PERCENT)
    # A turn's command starts this far before its arc.
    command_lookahead_m: float = number(20.0, METRES)
    frame_drop_share: float = number(0.004, Range(0, 0.5))
    camera_jitter_ms: float = number(1.5, MILLISECONDS)
    side_offset_ms: float = number(3.0, MILLISECONDS)
    gnss_noise_m: float = number(0.5, METRES)  # white noise per fix
    gnss_bias_m: float = number(1.0, METRES)  # slowly wandering bias (20 s correlation)
    labels: bool = switch(
        "also write the front camera's depth, segmentation and optical flow (for drivelog pretrain)"
    )
    # Parked cars at the kerb, per km of kerb where they may stand (drivelog.sim.parked).
    parked_cars_per_km: float = number(
        0.0,
        PARKED_PER_KM,
        "parked cars at the kerb, on average PER_KM per kilometre of kerb where they may "
        "stand (outside junctions), which the driver swings out around (default 0: none, and "
        "the log is byte for byte what it was before they existed)",
        metavar="PER_KM",
    )
    turn_share: float = number(
        0.5,
        PROPORTION,
        "the share of junctions where the route turns, half of them left (default {default:g}; "
        "the held-out test town's routes turn at 0.6; docs/turns.md)",
        metavar="SHARE",
    )


@dataclass(frozen=True)
class RouteConfig:
    """Thresholds of turn detection; docs/routes.md justifies the defaults."""

    # A manoeuvre turning less than this is not a turn.
    turn_angle_deg: float = number(
        45.0, ANGLE, "smallest heading change that is a turn (default {default:g})", metavar="DEG"
    )
    # Path curvature that marks a manoeuvre (radius < 30 m)
    curvature_per_m: float = number(1 / 30, Range(0, 10, above=True))
    # The command starts this far before the turn.
    lookahead_m: float = number(
        20.0,
        METRES,
        "metres before a turn where its command starts (default {default:g})",
        metavar="M",
    )
    # Positions are fitted over +- this much path.
    smoothing_m: float = number(8.0, Range(0, 1000, above=True))
    # Heading change is measured this far beyond each end.
    heading_pad_m: float = number(8.0, METRES)
    # High-curvature stretches closer than this are one manoeuvre.
    merge_gap_m: float = number(6.0, METRES)
    # A fix this far from the fitted path is rejected.
    outlier_m: float = number(15.0, Range(0, 1000, above=True))
    grid_m: float = number(1.0, Range(0.01, 100))  # the distance step of the heading profile
    # GNSS corrects dead reckoning's heading over +- this much path.
    fusion_m: float = number(30.0, Range(0, 1000, above=True))
    # Beyond this spread, dead reckoning is not used.
    fusion_max_disagreement_deg: float = number(8.0, ANGLE)
    # A turn starts where 10 % of its heading change is done, and ends where 80 % is (the car
    # lags the road: docs/routes.md).
    start_fraction: float = number(0.1, Range(0, 1))
    end_fraction: float = number(0.8, Range(0, 1))


@dataclass(frozen=True)
class ExportConfig:
    """What `drivelog export` makes."""

    # The motion plan's horizon (the paper: 1 s)
    horizon_s: float = number(
        1.0,
        Range(0, 10, above=True),
        "motion-plan horizon in seconds (default {default:g})",
        metavar="S",
    )
    val_fraction: float = number(
        0.1, Range(0, 0.9), "share of training episodes for validation (default {default:g})"
    )
    shard_mb: float = number(
        256.0, Range(0, 65536, above=True), "target shard size in MB (default {default:g})"
    )
    # Parquet row group: the unit a loader streams.
    rows_per_group: int = number(256, Range(1, 65536))
    seed: int = number(0, SEED, "split seed (default {default})")
    data_fraction: float = number(
        1.0, SHARE, "keep only the earliest share of the training frames (SV75: 0.75)", metavar="F"
    )
    flow: bool = switch(
        "also store each frame's previous front image, for the MVF model's optical flow"
    )
    # Frames the policy drove (`engaged` 1): "none" leaves them out, "expert" gives them the
    # expert's plan from their state as targets (drive logs only; docs/dagger.md).
    relabel: Relabel = choice(  # noqa: RUF009 (a field; ruff cannot see through the alias)
        "none",
        "frames a policy drove (engaged): none leaves them out, expert gives them the "
        "expert's plan from their state as targets (drivelog drive's logs; docs/dagger.md)",
    )
    # Export a dataset without current route commands or balance weights (annotate-routes
    # and balance never run, or run before its last ingest): its frames straight, weight 1.
    allow_unannotated: bool = switch(
        "export a dataset without current route commands or balance weights (never made, "
        "or made before its last ingest) with its frames straight, of weight 1"
    )
    # Multiplies the weight of frames within takeover_window_s seconds of a takeover.
    takeover_weight: float = number(
        3.0,
        TAKEOVER_WEIGHT,
        "multiply the weight of frames near a takeover by F (default {default:g})",
        metavar="F",
    )
    takeover_window_s: float = number(
        3.0, TAKEOVER_WINDOW, "near: within S seconds of it (default {default:g})", metavar="S"
    )


@dataclass(frozen=True)
class LeRobotConfig:
    """What `drivelog export --format lerobot` makes (docs/lerobot.md)."""

    # Of the training datasets' episodes, as in the shards.
    val_fraction: float = number(0.1, Range(0, 0.9))
    seed: int = number(0, SEED)
    # Keep only the earliest share of the training episodes.
    data_fraction: float = number(1.0, SHARE)
    # Raw signal samples per frame and signal: 0 takes the fewest that hold every sample of
    # every episode (7 for 100 Hz CAN at 15 Hz frames, 14 across a dropped frame); fewer
    # leave some out, counted.
    signal_window: int = number(
        0,
        Range(0, 1000),
        "lerobot: raw samples per frame and signal (default 0: as many as hold them all)",
        metavar="K",
    )
    allow_unannotated: bool = False  # as ExportConfig's
    # The video encoder's constant rate factor (LeRobot's default: 30)
    crf: int = number(
        30,
        Range(0, 63),
        "lerobot: the video encoder's quality, lower is better (default {default})",
    )


@dataclass(frozen=True)
class ImportConfig:
    """What `drivelog import` reads from a LeRobot dataset where its names are not drivelog's
    (docs/lerobot.md)."""

    cameras: dict[str, str] = field(default_factory=dict)  # role: video feature key
    signals: dict[str, str] = field(default_factory=dict)  # name: FEATURE or FEATURE:INDEX
    profile: str | None = None  # a vehicle profile for its [vehicle] (routes' dead reckoning)
    jpeg_quality: int = number(90, PERCENT, "the stored images' JPEG quality (default {default})")


@dataclass(frozen=True)
class TrainConfig:
    """How `drivelog train` trains; the defaults are the paper's."""

    model: Model = choice("sv", "default {default}")  # noqa: RUF009 (a field, as relabel)
    steps: int = number(200_000, COUNT, "default {default}")
    # Global: divided between distributed ranks.
    batch_size: int = number(256, BATCH, "global (default {default})")
    lr: float = number(0.01, LEARNING_RATE, "initial (default {default:g})")
    momentum: float = number(0.9, Range(0, 1))
    weight_decay: float = number(1e-4, Range(0, 1))
    # The loss's discount per second of look-ahead (the paper gives none)
    gamma: float = number(0.8, Range(0, 1, above=True), "loss discount per second ({default:g})")
    # Speed, steering (standardised units)
    loss_weights: tuple[float, float] = number((1.0, 1.0), Range(0, 1000))
    # Train perception too (SVE2E, SVE2EPT, the fine-tune stage of SVE2EFT).
    e2e: bool = switch("train perception too (end to end; SVE2E, SVE2EPT)")
    # The model's channel multiplier (1: Table 2).
    channel_scale: float = number(
        1.0, CHANNEL_SCALE, "channel multiplier (1: the paper's sizes)", metavar="S"
    )
    # Per process. By default 2 reading images and none reading cached features: a batch of
    # features is read in about a millisecond, and on few cores a worker process takes the CPU
    # the trainer steps with (docs/train.md).
    workers: int | None = number(
        None, WORKERS, "loader workers (default: 2 reading images, 0 reading cached features)"
    )
    seed: int = number(0, SEED, "model initialisation and sampling ({default})")
    checkpoint_every: int = number(
        5000, COUNT, "write a checkpoint every K steps ({default})", metavar="K"
    )
    val_every: int = number(1000, COUNT, "validation MAE every K steps ({default})", metavar="K")
    log_every: int = number(
        50, COUNT, "progress line and metrics row every K steps ({default})", metavar="K"
    )
    # Samples per epoch (default: the training rows)
    epoch_size: int | None = number(None, Range(1, 10**12))
    data_fraction: float = number(
        1.0,
        SHARE,
        "train on the earliest share F of the training data in time (SV75: 0.75)",
        metavar="F",
    )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class ClosedLoopConfig:
    """How `drivelog drive` drives (docs/drive.md)."""

    # The test town's seed; synth drives use their own seed's town.
    town: int = number(1000, SEED, "test town seed ({default})")
    attempts: int = number(
        1,
        DRIVE_ATTEMPTS,
        "drives of each route direction, each with its own seed; without the pace car or "
        "parked cars a later one repeats the first and is not scored (default {default})",
        metavar="N",
    )
    traffic: bool = switch("also drive every attempt behind a pace car that stops now and then")
    # Width, height; default: the run's images.
    camera_size: tuple[int, ...] | None = number(None, IMAGE_SIDE)
    # How far before a turn its command comes on; default: the run's training data's onset
    # (its shards' `command_onset_m`), else annotate-routes' default.
    command_onset_m: float | None = number(
        None,
        METRES,
        "metres before a turn where its command comes on (default: where it came on in the "
        f"run's training data, annotate-routes --lookahead; else {RouteConfig.lookahead_m:g})",
        metavar="M",
    )
    # The share of junctions where the routes turn, half of them left: a training drive's odds
    # (synth's turn_share), for DAgger's rounds in the training towns; None: the test routes'.
    turn_share: float | None = number(None, PROPORTION)
    # Parked cars at the kerb of every attempt's route, per km of kerb where they may stand.
    parked_cars_per_km: float = number(
        0.0,
        PARKED_PER_KM,
        "parked cars at the kerb of every route, on average PER_KM per kilometre of kerb "
        "where they may stand (outside junctions): the paper's obstacles (default 0)",
        metavar="PER_KM",
    )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)
