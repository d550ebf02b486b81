"""`drivelog COMMAND ...`: one module per command; each registers its parser and its runner."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence

from cli import (
    balance,
    demo,
    evaluate,
    experiment,
    export,
    info,
    ingest,
    pretrain,
    routes,
    synth,
    train,
    view,
)
from drivelog import __version__
from drivelog.errors import DrivelogError

COMMANDS = (
    ingest,
    routes,
    balance,
    export,
    pretrain,
    train,
    evaluate,
    experiment,
    view,
    info,
    synth,
    demo,
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="drivelog",
        description="Drive logs to a route-annotated, balanced imitation-learning dataset, "
        "and the conditional imitation learning policy of Hawke et al. (ICRA 2020).",
    )
    parser.add_argument("--version", action="version", version=f"drivelog {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks for errors")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module in COMMANDS:
        module.register(commands)
    return parser


def _show_warnings() -> None:
    """Print the library's warnings (salvaged logs, dropped data) as `warning: ...` lines."""
    logger = logging.getLogger("drivelog")
    for handler in [h for h in logger.handlers if getattr(h, "drivelog_cli", False)]:
        logger.removeHandler(handler)
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("warning: %(message)s"))
    handler.drivelog_cli = True  # type: ignore[attr-defined]
    logger.addHandler(handler)
    logger.setLevel(logging.WARNING)
    logger.propagate = False


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    _show_warnings()
    try:
        code: int = args.run(args)
    except DrivelogError as err:
        if args.debug:
            raise
        print(f"drivelog {args.command}: error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"drivelog {args.command}: interrupted", file=sys.stderr)
        return 130
    return code


if __name__ == "__main__":
    sys.exit(main())
