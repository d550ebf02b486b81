"""`drivelog experiment PLAN.toml --out DIR`: the paper's tables from a user's own data."""

from __future__ import annotations

import argparse
from typing import Any

from cli.argtypes import LOCAL, OutputPath, add_executor, add_workers, executor_from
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
    add_workers(
        parser,
        "runs trained and attempts driven at once: worker processes (default: one per core), "
        "or with --executor ray, Ray tasks (default: the cluster's CPUs); each run trains on "
        "one thread, so every result is the same to the bit wherever it is made",
    )
    add_executor(parser, "trainings and closed-loop attempts")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from pipelines.experiment import run_experiment

    run_experiment(args.plan, args.out, executor=executor_from(args))
    print(f"report: {args.out / 'report.md'}")
    return 0
