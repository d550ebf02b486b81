"""`drivelog check LOG --profile PROFILE`: see a profile work on a log before a long ingest."""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict
from typing import Any

from cli.argtypes import LOCAL, number
from drivelog.settings import Range

#: How much of a log check assembles, by default and at most.
SECONDS = Range(0, 86_400, above=True)


def register(commands: Any) -> None:
    parser = commands.add_parser(
        "check",
        help="check a vehicle profile against a log: topics, types, rates, values, kept frames",
        description="Before a long ingest, see the profile work on one log: per role, its topic, "
        "the topic's type on the log against what the role reads, its count and rate; the "
        "frames ingest would keep over the first --seconds and why it would drop the others; "
        "each signal's decoded values there (min, median, max, in its unit); for CAN, whether "
        "each message the profile reads was seen on its topic, and which ids were. Writes "
        "nothing; exit 1 with one line per problem if the profile does not fit the log.",
    )
    parser.add_argument("log", type=LOCAL, metavar="LOG", help="an MCAP, ROS 1 or ROS 2 log")
    parser.add_argument("--profile", type=LOCAL, required=True, help="vehicle profile (TOML)")
    parser.add_argument(
        "--seconds",
        type=number(float, SECONDS),
        default=60.0,
        metavar="S",
        help="front-camera seconds to assemble from the log's start (default 60)",
    )
    parser.add_argument("--json", action="store_true", help="print the report as JSON")
    parser.set_defaults(run=run)


def _number(value: float | None, digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}g}"


def format_check(check: Any) -> str:
    """The report as a table per part, as `drivelog check` prints it."""
    lines = [f"{check.log}:", "", "  role                 topic, type, messages, rate"]
    for role in check.roles:
        rate = f"{role['rate_hz']:.2f} Hz" if role["rate_hz"] is not None else "-"
        kind = role["type"] or "(not in the log)"
        lines.append(f"  {role['key']:20s} {role['topic']}  {kind}  {role['messages']}  {rate}")
    if check.can:
        lines += ["", "  CAN message          id      seen    rate      topic"]
        for m in check.can:
            rate = f"{m['rate_hz']:.2f} Hz" if m["rate_hz"] is not None else "-"
            lines.append(
                f"  {m['message']:20s} {m['id']:7s} {m['count']:<7d} {rate:9s} {m['topic']}"
            )
        for topic, ids in check.can_ids_seen.items():
            lines.append(f"  ids on {topic}: {', '.join(ids) or 'none'}")
    if check.front_frames:
        dropped = ", ".join(f"{n} {why}" for why, n in check.dropped.items()) or "none"
        lines += [
            "",
            f"  first {check.seconds:g} s: {check.kept_frames} of {check.front_frames} "
            f"{check.frames_are} kept; dropped: {dropped}",
            "",
            "  signal               min      median   max      unit",
        ]
        for name, v in check.values.items():
            cells = "".join(f"{_number(v[k]):9s}" for k in ("min", "median", "max"))
            lines.append(f"  {name:20s} {cells}{v['unit']}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    import sys

    from pipelines.check import run_check

    check = run_check(args.log, args.profile, args.seconds)
    if args.json:
        print(json.dumps(asdict(check), indent=2))
    else:
        print(format_check(check))
    for problem in check.problems:
        print(f"drivelog check: error: {problem}", file=sys.stderr)
    return 1 if check.problems else 0
