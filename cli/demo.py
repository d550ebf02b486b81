"""`drivelog demo`: the whole tool on a built-in sample, end to end."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from cli.info import format_summary
from drivelog.can import load_dbc
from drivelog.info import summarize_log
from drivelog.progress import Progress
from drivelog.synth.log import SynthConfig
from pipelines.synth import run_synth


def register(commands: Any) -> None:
    parser = commands.add_parser(
        "demo",
        help="run drivelog end to end on a built-in synthetic sample",
        description="Write a synthetic sample drive with `drivelog synth` and show what it holds "
        "with `drivelog info`. Later stages join the demo as they land.",
    )
    parser.add_argument("--out", type=Path, default=Path("demo"), help="folder (default ./demo)")
    parser.add_argument("--minutes", type=float, default=1.0, help="sample length (default 1)")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    log = args.out / "sample.mcap"
    cfg = SynthConfig(minutes=args.minutes, seed=0)
    outputs = run_synth(log, "mcap", cfg, force=True, progress=Progress())
    print(
        f"sample log: {outputs.log}\nprofile:    {outputs.profile}\ntruth:      {outputs.truth}\n"
    )
    print(format_summary(summarize_log(log, load_dbc(outputs.dbc))))
    return 0
