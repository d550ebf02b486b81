"""`drivelog balance DATASET`: sample weights that flatten steering, then speed."""

from __future__ import annotations

import argparse
from typing import Any

from cli.argtypes import OutputPath, add_settings
from drivelog.settings import from_args
from pipelines.config import REPORT, BalanceConfig


def register(commands: Any) -> None:
    parser = commands.add_parser(
        "balance",
        help="compute the paper's data-balancing weights for a dataset",
        description="Split the frames into K steering bins whose count x width are equal, weight "
        "each bin's frames so that its total weight is proportional to its width (the total is the "
        "frame count), then do the same for speed inside each steering bin, keeping the bin's "
        "total (Hawke et al. 2020, Section III-C). Writes DATASET/balance.parquet (episode, frame, "
        "weight, steering_bin, speed_bin), balance.json (bins, checks, effective sample size, "
        "distributions) and balance.png (distributions before and after weighting).",
    )
    parser.add_argument(
        "dataset",
        type=OutputPath("folder", url=True, in_place=True),
        metavar="DATASET",
        help="an ingested dataset folder or URL",
    )
    add_settings(
        parser, BalanceConfig, "steering_bins", "speed_bins", flags={"steering_bins": "--bins"}
    )
    add_settings(parser, BalanceConfig, "within")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from pipelines.balance import run_balance

    record = run_balance(args.dataset, from_args(BalanceConfig, args, steering_bins="bins"))
    groups = record.get("commands", {"": record})
    for name, group in groups.items():
        within = f" of command {name}" if name else ""
        print(
            f"{args.dataset}: {group['frames']} frames{within} weighted into "
            f"{len(group['steering_bins']['counts'])} steering bins x up to {args.speed_bins} "
            "speed bins"
        )
    print(f"effective sample size {record['effective_sample_size']:.0f}")
    print(f"report: {args.dataset / REPORT}")
    return 0
