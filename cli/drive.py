"""`drivelog drive RUN... --out DRIVES`: closed-loop driving in the test town, scored as Table 1."""

from __future__ import annotations

import argparse
import json
from typing import Any

from cli.argtypes import (
    ANYWHERE,
    OutputPath,
    add_executor,
    add_settings,
    add_workers,
    camera_size,
    executor_from,
)
from drivelog.config import ClosedLoopConfig
from drivelog.settings import from_args


def register(commands: Any) -> None:
    parser = commands.add_parser(
        "drive",
        help="drive trained policies closed loop in a synthetic town, with a safety driver",
        description="Drive each policy through the test town's routes A and B (about 1 km "
        "each, dense junctions, both directions; the town is not one synth trains on), seeing "
        "what its training showed it, with a scripted safety driver that takes over and hands "
        "back; score it as the paper's Table 1 (metres per intervention for manoeuvres, lane "
        "following and traffic follow, with 95 % intervals; turn and stop success rates; "
        "interventions by type). In place of a RUN: expert (the synth driver) or constant (the "
        "training mean of --shards). Writes DRIVES/results.json, results.md and one record per "
        "attempt; an interrupted run goes on where it stopped. See docs/drive.md.",
    )
    parser.add_argument(
        "runs", nargs="+", metavar="RUN", help="finished drivelog train runs, expert or constant"
    )
    parser.add_argument(
        "--out", type=OutputPath("folder"), required=True, metavar="DRIVES", help="the folder"
    )
    add_settings(parser, ClosedLoopConfig, "town", "attempts")
    add_settings(parser, ClosedLoopConfig, "traffic")
    parser.add_argument(
        "--camera-size",
        type=camera_size,
        metavar="WxH",
        help="the policy's image size (default: the size its run was trained on)",
    )
    add_settings(
        parser,
        ClosedLoopConfig,
        "command_onset_m",
        "parked_cars_per_km",
        flags={"command_onset_m": "--command-onset", "parked_cars_per_km": "--parked-cars"},
        dests={"parked_cars_per_km": "parked_cars_per_km"},
    )
    parser.add_argument(
        "--shards", type=ANYWHERE, metavar="SHARDS", help="for constant: its training mean"
    )
    parser.add_argument(
        "--logs",
        action="store_true",
        help="also write each attempt's MCAP log, which drivelog ingest reads with the "
        "drive.profile.toml beside it",
    )
    add_workers(
        parser,
        "attempts driven at once: worker processes (default: one per core), or with "
        "--executor ray, Ray tasks (default: the cluster's CPUs); every attempt is the same "
        "to the bit wherever it is driven",
    )
    add_executor(parser, "attempts")
    parser.add_argument("--json", action="store_true", help="print the scores as JSON")
    parser.add_argument("--force", action="store_true", help="replace DRIVES' earlier drives")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from drivelog.drive.results import results_table
    from pipelines.drive import run_drive

    cfg = from_args(ClosedLoopConfig, args, command_onset_m="command_onset")
    results = run_drive(
        args.runs,
        args.out,
        cfg,
        shards=args.shards,
        force=args.force,
        logs=args.logs,
        executor=executor_from(args),
    )
    print(json.dumps(results, indent=2) if args.json else results_table(results), end="")
    if args.json:
        print()
    return 0
