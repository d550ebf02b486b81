"""Every command's options as a user meets them, pinned: flags, destination, default, type and
its range, choices, metavar and help text (tests/pinned/cli_options.json). A refactor of how the
CLI is built (issue 35, item 4) must leave them as they are; a change on purpose rewrites the
pin with `DRIVELOG_PIN_CLI=1 pytest tests/test_cli_options.py` and says so in its commit."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

import pytest

from cli.main import build_parser

PIN = Path(__file__).parent / "pinned" / "cli_options.json"
#: Where this checkout is: a help text that names a shipped file (the plans) names it here.
ROOT = str(Path(__file__).resolve().parents[1])


def _here(text: str | None) -> str | None:
    """A text with this checkout's path as <repo>: the pin holds on every machine."""
    return text.replace(ROOT, "<repo>") if text is not None else None


def _kind(action: argparse.Action) -> str | None:
    """The option's type as a user meets it: its name and, for a number, its range."""
    kind = action.type
    if kind is None:
        return None
    accepts = getattr(kind, "accepts", None)
    name = getattr(kind, "kind", kind)
    label = getattr(name, "__name__", type(kind).__name__)
    return f"{label} {accepts}" if accepts is not None else label


def _described(parser: argparse.ArgumentParser) -> dict[str, Any]:
    options = []
    for action in parser._actions:
        if isinstance(action, argparse._HelpAction):
            continue
        options.append(
            {
                "flags": list(action.option_strings),
                "dest": action.dest,
                "default": repr(action.default),
                "type": _kind(action),
                "choices": list(action.choices) if action.choices else None,
                "nargs": repr(action.nargs),
                "metavar": action.metavar if isinstance(action.metavar, str) else None,
                "help": _here(action.help),
                "action": type(action).__name__,
            }
        )
    return {"description": _here(parser.description), "options": options}


def _commands() -> dict[str, Any]:
    parser = build_parser()
    subparsers = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return {name: _described(sub) for name, sub in sorted(subparsers.choices.items())}


def test_every_commands_options_are_as_pinned() -> None:
    now = _commands()
    if os.environ.get("DRIVELOG_PIN_CLI"):
        PIN.write_text(json.dumps(now, indent=1, sort_keys=True) + "\n")
    pinned = json.loads(PIN.read_text())
    assert sorted(now) == sorted(pinned)
    for command in pinned:
        assert now[command] == pinned[command], command


def test_the_pin_holds_every_command_and_its_number_ranges() -> None:
    """So that the test above can fail: the pin is not empty, and it saw the ranges."""
    pinned = json.loads(PIN.read_text())
    assert {"train", "export", "drive", "synth", "experiment", "demo"} <= set(pinned)
    steps = next(o for o in pinned["train"]["options"] if o["flags"] == ["--steps"])
    assert steps["type"].startswith("int ") and steps["default"] == "200000"


def test_an_option_from_a_setting_takes_its_type_range_default_and_help_from_the_field() -> None:
    from dataclasses import dataclass

    from cli.argtypes import add_settings
    from drivelog.settings import COUNT, number

    @dataclass(frozen=True)
    class Knobs:
        every: int = number(5, COUNT, "every K steps ({default})", metavar="K")
        bare: int = number(1, COUNT)

    parser = argparse.ArgumentParser()
    add_settings(parser, Knobs, "every")
    option = next(a for a in parser._actions if a.dest == "every")
    assert (option.default, option.help, option.metavar) == (5, "every K steps (5)", "K")
    assert parser.parse_args(["--every", "7"]).every == 7
    with pytest.raises(SystemExit):
        parser.parse_args(["--every", "0"])  # below the field's range
    with pytest.raises(TypeError, match=r"Knobs\.bare declares no help"):
        add_settings(parser, Knobs, "bare")
