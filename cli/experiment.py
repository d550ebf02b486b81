"""`drivelog experiment PLAN.toml --out DIR`: the paper's tables from a user's own data."""

from __future__ import annotations

import argparse
from typing import Any

from cli.argtypes import LOCAL, OutputPath
from pipelines.config import PLANS


def register(commands: Any) -> None:
    parser = commands.add_parser(
        "experiment",
        help="run the paper's study (every variant, Table 1, Table 2, the data trend)",
        description="Train the paper's variants (SV, MV, MVF, SV75, SV50, SV25, SVE2E, "
        "SVE2EFT, SVE2EPT) as a plan says, evaluate each on the test split, drive each closed "
        "loop in the test town when the plan has a [drive] table (drivelog drive), and write "
        "DIR/table1.json, table2.json, trend.json, trend.png and report.md (with the paper's "
        "Table 1 beside ours as ratios to SV). Resumable: run it "
        f"again and it finishes only what is missing. Plans: {PLANS}/small.toml (synthetic "
        "drives, CPU) and paper.toml (your datasets, GPU). See docs/experiment.md.",
    )
    parser.add_argument("plan", type=LOCAL, metavar="PLAN.toml", help="the plan to run")
    parser.add_argument(
        "--out",
        type=OutputPath("folder"),
        required=True,
        metavar="DIR",
        help="where the runs and report go",
    )
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from pipelines.experiment import run_experiment

    run_experiment(args.plan, args.out)
    print(f"report: {args.out / 'report.md'}")
    return 0
