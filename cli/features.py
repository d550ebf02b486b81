"""`drivelog features SHARDS --perception WEIGHTS`: cache the frozen encoder's output once."""

from __future__ import annotations

import argparse
from typing import Any

from cli.argtypes import ANYWHERE, LOCAL, OutputPath, number
from drivelog.config import FEATURE_DTYPES
from drivelog.settings import BATCH, CHANNEL_SCALE


def register(commands: Any) -> None:
    parser = commands.add_parser(
        "features",
        help="run the frozen perception encoder once over the shards, for fast training",
        description="Run the perception encoder (WEIGHTS, as given to drivelog train "
        "--perception-weights) once over every frame and camera (or the --cameras given) of "
        "SHARDS and store its output in FEATURES/<fingerprint>/ (default SHARDS/features), "
        "row for row with the "
        "shards. drivelog train then reads these in place of the images whenever the run's "
        "perception is frozen and is this encoder, which makes each step many times cheaper. "
        "See docs/features.md.",
    )
    parser.add_argument(
        "shards", type=ANYWHERE, metavar="SHARDS", help="made by drivelog export (folder or URL)"
    )
    parser.add_argument(
        "--perception",
        type=LOCAL,
        required=True,
        metavar="WEIGHTS",
        help="encoder weights: drivelog pretrain's output, a checkpoint, or your own file",
    )
    parser.add_argument(
        "--out",
        type=OutputPath("folder", url=True, within_inputs=True),
        metavar="FEATURES",
        help="where to store them (default SHARDS/features; give it to train as --features)",
    )
    parser.add_argument(
        "--channel-scale",
        type=number(float, CHANNEL_SCALE),
        metavar="S",
        help="the encoder's channel multiplier (default: from pretrain's weights, else 1)",
    )
    parser.add_argument(
        "--dtype",
        choices=FEATURE_DTYPES,
        default="float16",
        help="how each value is stored (float16: half the disk, within noise; docs/features.md)",
    )
    parser.add_argument(
        "--batch-size", type=number(int, BATCH), default=16, help="images per encoder pass (16)"
    )
    parser.add_argument(
        "--cameras",
        nargs="+",
        metavar="CAMERA",
        help="the cameras to cache (default: every camera of the shards; SV reads front alone)",
    )
    parser.add_argument(
        "--flow",
        type=LOCAL,
        metavar="FLOW",
        help="also cache MVF's motion features from these optical-flow weights (drivelog "
        "pretrain --flow; the shards exported with --flow), so that MVF trains from the cache",
    )
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from pipelines.features import run_features

    record = run_features(
        args.shards,
        args.perception,
        args.out,
        channel_scale=args.channel_scale,
        dtype=args.dtype,
        batch_size=args.batch_size,
        cameras=args.cameras,
        flow=args.flow,
    )
    rows, cameras = sum(s["rows"] for s in record["splits"].values()), len(record["cameras"])
    motion = record.get("motion")
    print(
        f"features: {record['folder']} ({rows} rows x {cameras} camera{'s' * (cameras != 1)}, "
        f"{record['dtype']} {'x'.join(map(str, record['shape']))}"
        + (f"; motion {'x'.join(map(str, motion['shape']))}" if motion else "")
        + ")"
    )
    return 0
