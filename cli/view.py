"""`drivelog view LOG|DATASET|RUN [--save FILE.rrd] [--serve]`: a Rerun recording to look at."""

from __future__ import annotations

import argparse
from typing import Any

from cli.argtypes import ANYWHERE, OutputPath


def register(commands: Any) -> None:
    parser = commands.add_parser(
        "view",
        help="write a Rerun recording (.rrd) of a log, a dataset or a trained run",
        description="Make a Rerun recording laid out for driving: the cameras side by side; "
        "speed, steering, throttle and brake as time series; the route command, manoeuvres "
        "and balance weights; the GNSS track on a map; for a run (after drivelog evaluate), "
        "the predicted motion plans against the expert's over the horizon. Timelines: log_time "
        "and frame. Open the file with `rerun FILE.rrd`. See docs/view.md.",
    )
    parser.add_argument(
        "target",
        type=ANYWHERE,
        metavar="LOG|DATASET|RUN",
        help="what to record (a dataset may be at a URL)",
    )
    parser.add_argument(
        "--save",
        type=OutputPath("file", url=True, within_inputs=True),
        metavar="FILE.rrd",
        help="where to write (default: DATASET/view.rrd, RUN/view.rrd, or LOG.rrd)",
    )
    parser.add_argument(
        "--serve", action="store_true", help="also serve it to a web viewer (Ctrl-C stops)"
    )
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from pipelines.view import run_view

    path = run_view(args.target, args.save, args.serve)
    print(f"recording: {path} (open it with: rerun {path})")
    return 0
