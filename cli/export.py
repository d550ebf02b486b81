"""`drivelog export DATASET... --out SHARDS`: train/val/test shards for the trainer."""

from __future__ import annotations

import argparse
from typing import Any

from cli.argtypes import ANYWHERE, OutputPath, add_settings
from drivelog.config import ExportConfig, LeRobotConfig
from drivelog.errors import DrivelogError
from drivelog.progress import Progress, counted
from drivelog.settings import from_args


def register(commands: Any) -> None:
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
    shards = ("val_fraction", "shard_mb", "horizon_s", "data_fraction", "flow")
    frames = ("allow_unannotated", "relabel", "takeover_weight", "takeover_window_s")
    flags = {"horizon_s": "--horizon", "takeover_window_s": "--takeover-window"}
    add_settings(parser, ExportConfig, *shards, *frames, flags=flags)
    add_settings(parser, LeRobotConfig, "signal_window", "crf")
    add_settings(parser, ExportConfig, "seed")
    parser.add_argument("--force", action="store_true", help="replace SHARDS if it exists")
    parser.set_defaults(run=run)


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
