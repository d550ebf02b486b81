"""`drivelog annotate-routes DATASET`: route commands from the trajectory the driver took."""

from __future__ import annotations

import argparse
from typing import Any

from cli.argtypes import OutputPath, add_settings
from drivelog.config import SOURCES, RouteConfig
from drivelog.settings import from_args


def register(commands: Any) -> None:
    parser = commands.add_parser(
        "annotate-routes",
        help="annotate each frame with its route command (straight, left, right)",
        description="Build each episode's trajectory (GNSS fixes, odometry, or dead reckoning "
        "from speed and yaw rate or steering), find the junction turns the driver took, and give "
        "every frame a route command: left or right from a look-ahead distance before a turn "
        "through its end, straight elsewhere (lane following). Writes DATASET/routes.parquet "
        "(episode, frame, command, manoeuvre) and routes.json (the turns). See docs/routes.md.",
    )
    parser.add_argument(
        "dataset",
        type=OutputPath("folder", url=True, in_place=True),
        metavar="DATASET",
        help="an ingested dataset folder or URL",
    )
    parser.add_argument(
        "--source",
        choices=SOURCES,
        default=None,
        help="trajectory source (default: gnss if the dataset has lat/lon, else odometry "
        "if it has x/y, else dead-reckoning)",
    )
    add_settings(
        parser,
        RouteConfig,
        "lookahead_m",
        "turn_angle_deg",
        flags={"lookahead_m": "--lookahead", "turn_angle_deg": "--turn-angle"},
    )
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from pipelines.routes import run_routes

    cfg = from_args(RouteConfig, args, lookahead_m="lookahead", turn_angle_deg="turn_angle")
    record = run_routes(args.dataset, args.source, cfg)
    turns, frames = record["turns"], record["frames"]
    print(
        f"{args.dataset}: {turns['left']} left and {turns['right']} right turns "
        f"({record['config']['source']}); frames: {frames['straight']} straight, "
        f"{frames['left']} left, {frames['right']} right"
    )
    return 0
