"""`drivelog stats DATASET [--out DIR]`: a dataset at a glance, as an HTML page of pictures."""

from __future__ import annotations

import argparse
from typing import Any

from cli.argtypes import OutputPath


def register(commands: Any) -> None:
    parser = commands.add_parser(
        "stats",
        help="a dataset at a glance: an HTML page with counts and pictures (no server)",
        description="Write DIR/index.html (default DATASET/stats/) with PNGs beside it: frames per "
        "episode and per route command, each signal's histogram (weighted too, once balanced), "
        "the GNSS or odometry track coloured by command, frames kept and dropped by reason, and "
        "the balance's effective sample size. Open it in any browser. DIR/stats.json keeps the "
        "numbers; a DIR that is not a stats page of drivelog's is refused.",
    )
    parser.add_argument(
        "dataset",
        type=OutputPath("folder", url=True, in_place=True),
        metavar="DATASET",
        help="an ingested dataset",
    )
    parser.add_argument(
        "--out",
        type=OutputPath("folder", within_inputs=True),
        metavar="DIR",
        help="where the page goes (default DATASET/stats)",
    )
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from drivelog.progress import counted
    from pipelines.stats import FOLDER, run_stats

    numbers = run_stats(args.dataset, args.out)
    where = args.out if args.out is not None else f"{args.dataset}/{FOLDER}"
    counts = numbers["counts"]
    print(
        f"{where}/index.html: {counted(counts['kept_frames'], 'frame')}, "
        f"{counted(len(numbers['episodes']), 'episode')}"
    )
    return 0
