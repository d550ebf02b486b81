"""`drivelog ingest LOG... --profile P --out DATASET`: synchronised episodes on the front clock."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from cli.argtypes import LOCAL, OutputPath, add_executor, add_settings, check_executor
from drivelog.progress import Progress, counted
from drivelog.settings import from_args
from pipelines.config import IngestConfig


def register(commands: Any) -> None:
    parser = commands.add_parser(
        "ingest",
        help="synchronise logs on the front camera clock into a dataset",
        description="Read each log with the vehicle profile, associate every front-camera frame "
        "with the latest value of each signal at or before it (never a later one) and the side "
        "cameras within the tolerance, drop frames whose sources are missing or too old (counted "
        "by reason), split episodes at front-camera gaps, store images resized as JPEG, and write "
        "DATASET (docs/dataset.md). Logs whose fingerprint and profile are unchanged are skipped.",
    )
    parser.add_argument(
        "logs", nargs="+", type=LOCAL, metavar="LOG", help="log files or bag folders"
    )
    parser.add_argument("--profile", type=LOCAL, required=True, help="vehicle profile (TOML)")
    parser.add_argument(
        "--out",
        type=OutputPath("folder", url=True),
        required=True,
        metavar="DATASET",
        help="dataset folder or URL",
    )
    add_settings(parser, IngestConfig, "workers")
    add_executor(parser, "units")
    add_settings(parser, IngestConfig, "retries", "force")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from pipelines.ingest import run_ingest

    check_executor(args)
    cfg = from_args(IngestConfig, args)
    record = run_ingest(args.logs, args.profile, args.out, cfg, Progress())
    counts = record["counts"]
    print(
        f"{args.out}: {counts['kept_frames']} frames kept of {counts['front_frames']} "
        f"in {counted(counts['episodes'], 'episode')} from {counted(counts['logs'], 'log')}"
    )
    for reason, n in counts["dropped"].items():
        print(f"  dropped {n:6d}  {reason}")
    for key, error in record["failed"].items():
        print(f"drivelog ingest: error: {key}: {error}", file=sys.stderr)
    return 1 if record["failed"] else 0
