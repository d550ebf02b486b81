"""`drivelog info LOG...`: what each log holds, per topic."""

from __future__ import annotations

import argparse
import datetime as dt
import json
import sys
from typing import TYPE_CHECKING, Any

from cli.argtypes import LOCAL
from drivelog.errors import DrivelogError

if TYPE_CHECKING:
    from drivelog.info import LogSummary


def register(commands: Any) -> None:
    parser = commands.add_parser(
        "info",
        help="list a log's topics with type, count, rate, time span and largest gap",
        description="For each log (.mcap, ROS 1 .bag, ROS 2 bag folder or .db3): per topic its "
        "message type, message count, rate in Hz, first and last time, and largest gap between "
        "messages; and the log's duration and size. Times are log (receive) times.",
    )
    parser.add_argument("logs", nargs="+", metavar="LOG", help="log files or ROS 2 bag folders")
    parser.add_argument("--json", action="store_true", help="print JSON (a list, one per log)")
    parser.add_argument(
        "--dbc",
        type=LOCAL,
        default=None,
        help="name the CAN ids of raw CAN topics (can_msgs/msg/Frame) from this DBC file",
    )
    parser.set_defaults(run=run)


def _size(n: int) -> str:
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000  # type: ignore[assignment]
    return ""


def format_summary(summary: LogSummary) -> str:
    """The human-readable table of one log."""
    start = (
        dt.datetime.fromtimestamp(summary.start_ns / 1e9, dt.timezone.utc).isoformat(
            timespec="milliseconds"
        )
        if summary.start_ns is not None
        else "-"
    )
    lines = [
        f"{summary.path}: {_size(summary.size_bytes)}, {summary.duration_s:.3f} s, "
        f"{summary.message_count} messages, starts {start}"
    ]
    header = ("topic", "type", "count", "rate Hz", "first s", "last s", "max gap s")
    rows = [header]
    base = summary.start_ns or 0
    for t in summary.topics + summary.can_ids:
        rows.append(
            (
                t.topic,
                t.msgtype,
                str(t.count),
                f"{t.rate_hz:.2f}" if t.rate_hz is not None else "-",
                f"{(t.first_ns - base) / 1e9:.3f}" if t.first_ns is not None else "-",
                f"{(t.last_ns - base) / 1e9:.3f}" if t.last_ns is not None else "-",
                f"{t.max_gap_s:.3f}" if t.max_gap_s is not None else "-",
            )
        )
    widths = [max(len(r[i]) for r in rows) for i in range(len(header))]
    for r in rows:
        cells = [r[i].ljust(widths[i]) if i < 2 else r[i].rjust(widths[i]) for i in range(len(r))]
        lines.append("  " + "  ".join(cells).rstrip())
    if len(rows) == 1:
        lines.append("  (no topics)")
    elif summary.message_count == 0:
        lines.append("  (no messages)")
    if summary.damage:
        lines.append(f"  damaged: {summary.damage}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from drivelog.can import load_dbc
    from drivelog.info import summarize_log

    summaries, failed = [], 0
    dbc = load_dbc(args.dbc) if args.dbc else None
    for path in args.logs:
        try:
            summaries.append(summarize_log(path, dbc))
        except DrivelogError as err:
            if args.debug:
                raise
            print(f"drivelog info: error: {err}", file=sys.stderr)
            failed += 1
    if args.json:
        print(json.dumps([s.to_dict() for s in summaries], indent=2))
    elif summaries:  # none: the errors said it all, with nothing on stdout
        print("\n\n".join(format_summary(s) for s in summaries))
    return 1 if failed else 0
