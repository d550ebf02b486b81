"""`drivelog export DATASET... --out SHARDS`: train/val/test shards for the trainer."""

from __future__ import annotations

import argparse
from typing import Any

from cli.argtypes import ANYWHERE, OutputPath, add_settings
from drivelog.config import RELABELS, ExportConfig, LeRobotConfig
from drivelog.errors import DrivelogError
from drivelog.progress import Progress, counted
from drivelog.settings import from_args


def register(commands: Any) -> None:
    defaults = ExportConfig()
    parser = commands.add_parser(
        "export",
        help="write training shards (Parquet) with motion-plan targets, or a LeRobot dataset",
        description="Split the datasets' episodes into train and validation (by episode, never "
        "by frame; seeded), take test from --test datasets (e.g. a held-out driver), give every "
        "frame its targets (speed and steering over the horizon, from its own episode), and "
        "write SHARDS/{train,val,test}/shard-NNNNN.parquet with the cameras' JPEGs, command, "
        "weight and targets, plus SHARDS/manifest.json (docs/shards.md). With --format "
        "lerobot, write a LeRobot v3 dataset instead: one MP4 per camera, every frame with "
        "its state, action, task, weight, times and raw signal window (docs/lerobot.md).",
    )
    parser.add_argument(
        "datasets",
        nargs="+",
        type=ANYWHERE,
        metavar="DATASET",
        help="training datasets (folders or URLs)",
    )
    parser.add_argument(
        "--out",
        type=OutputPath("folder", url=True),
        required=True,
        metavar="SHARDS",
        help="the shards folder or URL to write (with --format lerobot: the dataset folder)",
    )
    parser.add_argument(
        "--format",
        choices=("shards", "lerobot"),
        default="shards",
        help="drivelog's training shards (default), or a LeRobot v3 dataset",
    )
    parser.add_argument(
        "--test",
        nargs="+",
        type=ANYWHERE,
        default=[],
        metavar="DATASET",
        help="held-out datasets for the test split",
    )
    add_settings(
        parser,
        ExportConfig,
        "val_fraction",
        "shard_mb",
        "horizon_s",
        "data_fraction",
        flags={"horizon_s": "--horizon"},
    )
    _add_frame_options(parser, defaults)
    add_settings(parser, LeRobotConfig, "signal_window", "crf")
    add_settings(parser, ExportConfig, "seed")
    parser.add_argument("--force", action="store_true", help="replace SHARDS if it exists")
    parser.set_defaults(run=run)


def _add_frame_options(parser: argparse.ArgumentParser, defaults: ExportConfig) -> None:
    """What a frame carries (the previous image), and which frames go and at what weight."""
    parser.add_argument(
        "--flow",
        action="store_true",
        help="also store each frame's previous front image, for the MVF model's optical flow",
    )
    parser.add_argument(
        "--allow-unannotated",
        action="store_true",
        help="export a dataset without current route commands or balance weights (never made, "
        "or made before its last ingest) with its frames straight, of weight 1",
    )
    parser.add_argument(
        "--relabel",
        choices=RELABELS,
        default=defaults.relabel,
        help="frames a policy drove (engaged): none leaves them out, expert gives them the "
        "expert's plan from their state as targets (drivelog drive's logs; docs/dagger.md)",
    )
    add_settings(
        parser,
        ExportConfig,
        "takeover_weight",
        "takeover_window_s",
        flags={"takeover_window_s": "--takeover-window"},
    )


#: The options that only the shards have (flag: ExportConfig's field; the destination is the
#: flag's name): refused with --format lerobot.
SHARDS_ONLY = {
    "--shard-mb": "shard_mb",
    "--horizon": "horizon_s",
    "--flow": "flow",
    "--relabel": "relabel",
    "--takeover-weight": "takeover_weight",
    "--takeover-window": "takeover_window_s",
}


def run(args: argparse.Namespace) -> int:
    from drivelog import atomic

    inputs = [args.datasets, args.test or []]
    atomic.refuse_existing(args.out, "export", args.force, inputs=inputs)
    if args.format == "lerobot":
        return _run_lerobot(args)
    if args.signal_window != LeRobotConfig.signal_window or args.crf != LeRobotConfig.crf:
        raise DrivelogError("--signal-window and --crf are for --format lerobot")
    from drivelog.shards import MANIFEST
    from pipelines.export import run_export

    cfg = from_args(ExportConfig, args, horizon_s="horizon", takeover_window_s="takeover_window")
    manifest = run_export(args.datasets, args.out, args.test, cfg, Progress(unit="rows"))
    for split, info in manifest.splits.items():
        print(
            f"{split:5s}: {info.rows:7d} rows, {counted(info.episodes, 'episode')}, "
            f"{counted(len(info.shards), 'shard')}"
        )
    print(f"manifest: {args.out / MANIFEST} (horizon {manifest.horizon_frames} frames)")
    return 0


def _run_lerobot(args: argparse.Namespace) -> int:
    from pipelines.lerobot import run_export_lerobot

    defaults = ExportConfig()
    given = [
        flag
        for flag, field in SHARDS_ONLY.items()
        if getattr(args, flag[2:].replace("-", "_")) != getattr(defaults, field)
    ]
    if given:
        raise DrivelogError(f"{', '.join(given)}: for the shards, not --format lerobot")
    cfg = from_args(LeRobotConfig, args)
    info = run_export_lerobot(args.datasets, args.out, args.test, cfg, Progress(unit="frames"))
    for split, bounds in info["splits"].items():
        first, end = (int(b) for b in bounds.split(":"))
        print(f"{split:5s}: episodes {first} to {end - 1}")
    window = info["drivelog"]["signal_window"]
    print(
        f"{args.out}: LeRobot {info['codebase_version']}, {info['total_frames']} frames at "
        f"{info['fps']} fps in {counted(info['total_episodes'], 'episode')}, "
        f"{len(info['drivelog']['cameras'])} cameras ({info['drivelog']['video_codec']})"
        + (f", {window['samples']} raw samples per signal and frame" if window["samples"] else "")
    )
    return 0
