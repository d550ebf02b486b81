"""`--config FILE.toml`: a command's settings from a file, each key a settings field that the
command has an option for (its name as in a plan: `batch_size`, `horizon_s`); an option given
on the command line wins over the file. Every command with such options takes it."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from cli.argtypes import LOCAL, NumberType
from drivelog.errors import DrivelogError
from drivelog.records import read_toml
from drivelog.settings import shown


def _keys(parser: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    """The settings keys a file may set for this command: each number option that sets a
    field (by the field's name), and each switch (by its destination)."""
    keys = {}
    for action in parser._actions:
        if isinstance(action.type, NumberType) and action.type.field is not None:
            keys[action.type.field] = action
        elif isinstance(action, argparse._StoreTrueAction):
            keys[action.dest] = action
    return keys


def add_config(parser: argparse.ArgumentParser) -> None:
    """`--config FILE.toml` for a command whose options set settings (none: nothing added)."""
    if any(isinstance(a.type, NumberType) and a.type.field for a in parser._actions):
        parser.add_argument(
            "--config",
            type=LOCAL,
            metavar="FILE",
            help="settings from a TOML file, each key a setting's name (e.g. batch_size); "
            "an option given here wins over the file (docs/cli.md)",
        )


def _value(path: Path, key: str, value: Any, action: argparse.Action) -> Any:
    """The file's value as the option would have parsed it, or one line naming file and key."""
    if isinstance(action, argparse._StoreTrueAction):
        if not isinstance(value, bool):
            raise DrivelogError(f"{path}: {key} must be true or false, got {shown(value)}")
        return value
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise DrivelogError(f"{path}: {key} must be a number, got {shown(value)}")
    assert isinstance(action.type, NumberType)
    try:
        return action.type(str(value))
    except argparse.ArgumentTypeError as err:
        raise DrivelogError(f"{path}: {key}: {err}") from None


def with_config(
    parser: argparse.ArgumentParser,
    sub: argparse.ArgumentParser,
    args: argparse.Namespace,
    argv: list[str],
) -> argparse.Namespace:
    """`args`, or with `--config`, the command line parsed again with the file's settings as
    the command's defaults."""
    path = getattr(args, "config", None)
    if path is None:
        return args
    table, keys = read_toml(Path(path), "settings file"), _keys(sub)
    for key in table:
        if key not in keys:
            allowed = ", ".join(sorted(keys))
            raise DrivelogError(
                f"{path}: unknown key {key!r} for {args.command}; allowed: {allowed}"
            )
    sub.set_defaults(**{keys[k].dest: _value(Path(path), k, v, keys[k]) for k, v in table.items()})
    return parser.parse_args(argv)
