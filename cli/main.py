"""`drivelog COMMAND ...`: one module per command; each registers its parser and its runner."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence

from cli import (
    balance,
    check,
    demo,
    drive,
    evaluate,
    experiment,
    export,
    features,
    import_lerobot,
    info,
    ingest,
    pretrain,
    routes,
    stats,
    synth,
    train,
    view,
)
from cli.argtypes import InputPath, OutputPath
from cli.config_file import add_config, with_config
from drivelog import __version__, atomic
from drivelog.errors import DrivelogError
from drivelog.progress import Progress

COMMANDS = (
    ingest,
    import_lerobot,
    routes,
    balance,
    export,
    pretrain,
    features,
    train,
    evaluate,
    drive,
    experiment,
    view,
    info,
    check,
    stats,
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
    parser.add_argument(
        "--quiet",
        action="store_true",
        help="print no progress: only results, warnings and errors",
    )
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module in COMMANDS:
        module.register(commands)
        add_config(list(commands.choices.values())[-1])
    return parser


class _LevelPrefix(logging.Formatter):
    """`warning: MESSAGE`, `debug: MESSAGE`."""

    def formatMessage(self, record: logging.LogRecord) -> str:  # noqa: N802 (logging's name)
        return f"{record.levelname.lower()}: {record.message}"


def _show_warnings(debug: bool) -> None:
    """Print the warnings of the library and the stages (salvaged logs, dropped data) as
    `warning: ...` lines; with --debug, their debug records too (a bug's traceback)."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_LevelPrefix())
    handler.drivelog_cli = True  # type: ignore[attr-defined]
    for name in ("drivelog", "pipelines"):
        logger = logging.getLogger(name)
        for old in [h for h in logger.handlers if getattr(h, "drivelog_cli", False)]:
            logger.removeHandler(old)
        logger.addHandler(handler)
        logger.setLevel(logging.DEBUG if debug else logging.WARNING)
        logger.propagate = False


def _one_line(err: Exception, args: argparse.Namespace) -> str:
    """An error in one line. An OSError (a read-only or full disk) names the path and the
    reason, as the system gives them; a failed write names no path, so the command's output is
    named instead."""
    if not isinstance(err, OSError):
        return str(err)
    paths = [str(p) for p in (err.filename, err.filename2) if p is not None]
    output = getattr(args, "out", None) or getattr(args, "dataset", None)
    if not paths and output is not None:
        paths = [f"cannot write {output}"]
    return ": ".join([*paths, err.strerror or " ".join(str(err).split())])


def _reads(action: argparse.Action) -> bool:
    """Whether an argument names what its command reads: a path (a folder it adds to
    included), or a positional without a type (RUN names, `expert` among them)."""
    if isinstance(action.type, OutputPath):
        return action.type.in_place
    return isinstance(action.type, InputPath) or (action.type is None and not action.option_strings)


def _guard_outputs(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Before the command runs: each output it names goes through the one guard, against every
    path it reads."""
    (group,) = (a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    actions = [a for a in group.choices[args.command]._actions if a.dest != "help"]
    inputs = [getattr(args, a.dest) for a in actions if _reads(a)]
    for action in actions:
        value = getattr(args, action.dest)
        kind = action.type
        if isinstance(kind, OutputPath) and not kind.in_place and value is not None:
            atomic.refuse_misplaced(
                value,
                args.command,
                folder={"folder": True, "file": False}.get(kind.kind),
                inputs=inputs,
                within_inputs=kind.within_inputs,
            )


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(argv)
    _show_warnings(args.debug)
    Progress.quiet = args.quiet
    try:
        (group,) = (a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        args = with_config(parser, group.choices[args.command], args, argv)
        _guard_outputs(parser, args)
        code: int = args.run(args)
    except (DrivelogError, OSError) as err:
        if args.debug:
            raise
        print(f"drivelog {args.command}: error: {_one_line(err, args)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"drivelog {args.command}: interrupted", file=sys.stderr)
        return 130
    return code


if __name__ == "__main__":
    sys.exit(main())
