"""`drivelog synth OUT`: a realistic sample drive log, with its profile and ground truth."""

from __future__ import annotations

import argparse
from typing import Any

from cli.argtypes import OutputPath, add_settings, add_workers, camera_size
from drivelog.config import FORMATS, SynthConfig
from drivelog.errors import DrivelogError
from drivelog.progress import Progress
from drivelog.settings import IMAGE_SIZE, from_args


def register(commands: Any) -> None:
    parser = commands.add_parser(
        "synth",
        help="write a synthetic drive log (cameras, CAN, GNSS) with its profile and ground truth",
        description="Simulate a drive through a Manhattan-like town (turns, straight crossings, "
        "gentle curves, stops, a lead car) and write it as a log: front/left/right JPEG cameras at "
        "15 Hz, raw CAN frames at 100 Hz per message encoded with drivelog's DBC, GNSS at 10 Hz. "
        "Beside OUT it writes STEM.profile.toml (the vehicle profile that reads it), "
        "STEM.truth.json (per front frame the true route command and manoeuvre; the turn events) "
        "and drivelog-synth.dbc. The same seed gives the same bytes.",
    )
    parser.add_argument(
        "out", type=OutputPath("log"), metavar="OUT", help="sample.mcap, sample.bag, or a folder"
    )
    parser.add_argument(
        "--format",
        choices=FORMATS,
        default=None,
        help="mcap, ros1 (.bag) or ros2 (bag folder, sqlite3); default: from OUT's suffix",
    )
    add_settings(parser, SynthConfig, "minutes", "seed")
    parser.add_argument(
        "--camera-size",
        type=camera_size,
        default=IMAGE_SIZE,
        metavar="WxH",
        help=f"camera image size (default {IMAGE_SIZE[0]}x{IMAGE_SIZE[1]})",
    )
    add_settings(parser, SynthConfig, "labels")
    add_settings(
        parser,
        SynthConfig,
        "parked_cars_per_km",
        "turn_share",
        flags={"parked_cars_per_km": "--parked-cars"},
        dests={"parked_cars_per_km": "parked_cars_per_km"},
    )
    add_workers(
        parser,
        "processes that render the cameras (default: one per core for a drive of a minute "
        "at 160x90 or more, else 1; the log's bytes are the same for any number)",
    )
    parser.add_argument("--force", action="store_true", help="replace OUT if it exists")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from pipelines.synth import run_synth

    cfg = from_args(SynthConfig, args)
    if not args.out.name:
        raise DrivelogError("OUT needs a name")
    outputs = run_synth(
        args.out,
        args.format,
        cfg,
        force=args.force,
        progress=Progress(),
        workers=args.workers,
    )
    print(f"log:     {outputs.log}  ({outputs.messages} messages)")
    print(f"profile: {outputs.profile}")
    print(f"truth:   {outputs.truth}")
    print(f"dbc:     {outputs.dbc}")
    return 0
