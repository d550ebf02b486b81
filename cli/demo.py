"""`drivelog demo`: the whole tool on built-in synthetic drives, end to end."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from cli.argtypes import OutputPath, add_settings
from cli.evaluate import format_table
from cli.info import format_summary
from drivelog.settings import from_args
from pipelines.config import DemoConfig


def register(commands: Any) -> None:
    parser = commands.add_parser(
        "demo",
        help="run drivelog end to end on built-in synthetic drives",
        description="Simulate three training drives and a held-out drive in another town "
        "(`drivelog synth`), show what a log holds (`info`), ingest, annotate routes and balance "
        "them, export shards with the held-out drive as the test split, pretrain perception, "
        "train the SV model briefly, evaluate it on the held-out drive beside the constant "
        "predictor, drive it closed loop through a town it never saw (`drive`), and write "
        "Rerun recordings of the dataset and the run (`view`). Prints "
        "where each output is. About 5 minutes on two CPU cores with the defaults.",
    )
    parser.add_argument(
        "--out", type=OutputPath("folder"), default=Path("demo"), help="folder (default ./demo)"
    )
    add_settings(parser, DemoConfig, "minutes", "steps", "pretrain_steps")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from pipelines.demo import run_demo

    run_demo(args.out, from_args(DemoConfig, args), print, format_summary, format_table)
    return 0
