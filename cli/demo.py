"""`drivelog demo`: the whole tool on a built-in sample, end to end."""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any

from cli.info import format_summary
from drivelog.can import load_dbc
from drivelog.info import summarize_log
from drivelog.progress import Progress
from drivelog.synth.log import SynthConfig
from pipelines.balance import REPORT, run_balance
from pipelines.ingest import IngestConfig, run_ingest
from pipelines.routes import run_routes
from pipelines.synth import run_synth


def register(commands: Any) -> None:
    parser = commands.add_parser(
        "demo",
        help="run drivelog end to end on a built-in synthetic sample",
        description="Write a synthetic sample drive (`drivelog synth`), show what it holds "
        "(`drivelog info`), ingest it into a dataset (`drivelog ingest`), annotate route commands "
        "(`drivelog annotate-routes`) and weight its frames (`drivelog balance`). Later stages "
        "join the demo as they land.",
    )
    parser.add_argument("--out", type=Path, default=Path("demo"), help="folder (default ./demo)")
    parser.add_argument("--minutes", type=float, default=1.0, help="sample length (default 1)")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    log = args.out / "sample.mcap"
    outputs = run_synth(
        log, "mcap", SynthConfig(minutes=args.minutes, seed=0), force=True, progress=Progress()
    )
    print(
        f"sample log: {outputs.log}\nprofile:    {outputs.profile}\ntruth:      {outputs.truth}\n"
    )
    print(format_summary(summarize_log(log, load_dbc(outputs.dbc))) + "\n")
    dataset = args.out / "dataset"
    record = run_ingest(
        [log], outputs.profile, dataset, IngestConfig(workers=os.cpu_count() or 1), Progress()
    )
    counts = record["counts"]
    print(
        f"dataset:    {dataset}  ({counts['kept_frames']} of {counts['front_frames']} frames kept, "
        f"{counts['episodes']} episodes; dropped: {counts['dropped'] or 'none'})"
    )
    routes = run_routes(dataset)
    print(
        f"routes:     {dataset / 'routes.json'}  ({routes['turns']['left']} left, "
        f"{routes['turns']['right']} right turns)"
    )
    balance = run_balance(dataset)
    print(
        f"balance:    {dataset / REPORT}  (effective sample size "
        f"{balance['effective_sample_size']:.0f} of {balance['frames']} frames)"
    )
    return 0
