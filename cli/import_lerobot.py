"""`drivelog import LEROBOT --out DATASET`: a LeRobot v3 dataset as a drivelog dataset."""

from __future__ import annotations

import argparse
from typing import Any

from cli.argtypes import LOCAL, OutputPath, add_settings
from drivelog.config import ImportConfig
from drivelog.progress import Progress, counted


def _mapping(text: str) -> tuple[str, str]:
    name, sep, value = text.partition("=")
    if not sep or not name or not value:
        raise argparse.ArgumentTypeError(f"{text!r}: give NAME=VALUE")
    return name, value


def register(commands: Any) -> None:
    parser = commands.add_parser(
        "import",
        help="read a LeRobot v3 dataset (a Hub download, or drivelog's export) as a dataset",
        description="Read a LeRobot v3 dataset into a new drivelog dataset: its episodes, "
        "frames and times, the signals in its state features, its camera videos (as JPEGs), "
        "and, where it has them, route commands, balance weights and raw signal windows. The "
        "dataset can then be route-annotated, balanced, exported and trained on. Features are "
        "found by drivelog's names; --camera and --signal name others. See docs/lerobot.md.",
    )
    parser.add_argument("source", type=LOCAL, metavar="LEROBOT", help="the LeRobot dataset folder")
    parser.add_argument(
        "--out",
        type=OutputPath("folder"),
        required=True,
        metavar="DATASET",
        help="the dataset folder to write",
    )
    parser.add_argument(
        "--camera",
        type=_mapping,
        action="append",
        default=[],
        metavar="ROLE=KEY",
        help="a camera's video feature (front=observation.images.cam_high); repeat per camera",
    )
    parser.add_argument(
        "--signal",
        type=_mapping,
        action="append",
        default=[],
        metavar="NAME=FEATURE[:INDEX]",
        help="where a signal is (speed=observation.state:0, or :NAME of the feature's names)",
    )
    parser.add_argument(
        "--profile", metavar="PROFILE", help="a vehicle profile for its [vehicle] geometry"
    )
    add_settings(parser, ImportConfig, "jpeg_quality")
    parser.add_argument("--force", action="store_true", help="replace DATASET if it exists")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from drivelog import atomic
    from pipelines.lerobot_import import run_import

    atomic.refuse_existing(args.out, "import", args.force, inputs=[args.source])
    cfg = ImportConfig(
        cameras=dict(args.camera),
        signals=dict(args.signal),
        profile=args.profile,
        jpeg_quality=args.jpeg_quality,
    )
    record = run_import(args.source, args.out, cfg, Progress(unit="frames"))
    counts = record["counts"]
    print(
        f"{args.out}: {counts['kept_frames']} frames in {counted(counts['episodes'], 'episode')},"
        f" cameras {', '.join(record['cameras'])}, columns {', '.join(record['columns'])}"
    )
    return 0
