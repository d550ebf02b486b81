"""Every number a user gives, on the command line, in a profile or in a plan, is checked
against its declared range before any work: hostile values are one error, never a traceback,
an overflow or a multi-gigabyte allocation (issue 34, item 3).

The tests are generated from the CLI's own parser and from the settings dataclasses that
profiles, plans and command lines are built into, so an option or key added later is covered
without anyone remembering it.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import inspect
import re
import typing
from pathlib import Path
from typing import Any

import pytest

from cli.main import COMMANDS, _reads, build_parser, main
from drivelog.errors import DrivelogError
from drivelog.profile import VehicleProfile
from drivelog.settings import build
from pipelines.experiment_plan import Plan

#: Values no number option accepts: empty, not a number, not finite, or absurdly large.
REFUSED = ["", "abc", "1,5", "nan", "inf", "-inf", "1e308", "-1e308", "1e30", "9" * 30]
#: Values an option may accept or refuse by its range, never with a traceback.
EDGES = ["0", "-1", "-0.5", "0.5", "1", "1e-300"]


@functools.cache
def _parser() -> argparse.ArgumentParser:
    return build_parser()


def _subparsers() -> dict[str, argparse.ArgumentParser]:
    parser = _parser()
    (group,) = (a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(group.choices)


def _required(sub: argparse.ArgumentParser) -> list[str]:
    """The fewest arguments that parse: a word for each positional and required option."""
    words: list[str] = []
    for action in sub._actions:
        if not action.option_strings and action.dest != "help":
            words.append("x")
        elif action.required:
            words += [action.option_strings[0], "x"]
    return words


def _options() -> list[tuple[str, argparse.Action]]:
    return [
        (command, action)
        for command, sub in _subparsers().items()
        for action in sub._actions
        if action.option_strings and action.nargs != 0 and action.dest != "help"
    ]


@pytest.mark.parametrize(("command", "action"), _options(), ids=lambda v: getattr(v, "dest", v))
def test_no_option_takes_a_bare_number(command: str, action: argparse.Action) -> None:
    """A number option reads through a declared range (cli.argtypes), never int or float."""
    assert action.type not in (int, float), (
        f"{command} {action.option_strings[0]}: type={action.type.__name__} has no range; "
        "use cli.argtypes.setting or number"
    )


NUMBER_OPTIONS = [(c, a) for c, a in _options() if hasattr(a.type, "accepts")]


def test_the_walk_finds_the_number_options() -> None:
    found = {(c, a.option_strings[0]) for c, a in NUMBER_OPTIONS}
    assert {("train", "--steps"), ("drive", "--camera-size"), ("export", "--horizon")} <= found
    assert len(found) > 40


def _parse(command: str, option: str, text: str) -> Any:
    sub = _subparsers()[command]
    return _parser().parse_args([command, *_required(sub), f"{option}={text}"])


@pytest.mark.parametrize(("command", "action"), NUMBER_OPTIONS, ids=lambda v: getattr(v, "dest", v))
def test_hostile_numbers_are_usage_errors(
    command: str, action: argparse.Action, capsys: pytest.CaptureFixture[str]
) -> None:
    option = action.option_strings[0]
    for text in REFUSED:
        with pytest.raises(SystemExit) as exit_:
            _parse(command, option, text)
        assert exit_.value.code == 2, (command, option, text)
        error = capsys.readouterr().err.strip().splitlines()[-1]
        assert re.match(rf"drivelog {command}: error: argument {option}", error), error
    for text in EDGES:
        try:
            value = getattr(_parse(command, option, text), action.dest)
        except SystemExit as exit_:
            assert exit_.code == 2
            continue
        sides = value if isinstance(value, tuple) else (value,)
        assert all(action.type.accepts.holds(v) for v in sides), (command, option, text)  # type: ignore[union-attr]


@pytest.mark.parametrize("text", ["0x0", "7x90", "99999x99999", "160x", "x90", "axb", "160x90x3"])
def test_a_camera_size_out_of_range_is_a_usage_error(text: str) -> None:
    for command in ("drive", "synth"):
        with pytest.raises(SystemExit) as exit_:
            _parse(command, "--camera-size", text)
        assert exit_.value.code == 2
    assert _parse("synth", "--camera-size", "160x90").camera_size == (160, 90)


# -- profiles, plans and the settings the command lines are built into ------------------------


def _tables_of(cls: type[Any], seen: set[type[Any]]) -> None:
    """`cls` and every dataclass its fields hold (as a table, optional, or in a mapping)."""
    if cls in seen:
        return
    seen.add(cls)
    for hint in typing.get_type_hints(cls).values():
        for inner in (
            hint,
            *typing.get_args(hint),
            *(a for h in typing.get_args(hint) for a in typing.get_args(h)),
        ):
            if dataclasses.is_dataclass(inner) and isinstance(inner, type):
                _tables_of(inner, seen)


def _from_args_classes() -> set[type[Any]]:
    """The settings classes the commands build with from_args, read from their source."""
    found = set()
    for module in COMMANDS:
        for name in re.findall(r"from_args\((\w+)", inspect.getsource(module)):
            found.add(getattr(module, name))
    return found


def _settings() -> list[type[Any]]:
    seen: set[type[Any]] = set()
    for root in (Plan, VehicleProfile, *_from_args_classes()):
        _tables_of(root, seen)
    return sorted(seen, key=lambda c: c.__qualname__)


def _numeric(hint: Any) -> bool:
    return hint in (int, float) or any(_numeric(a) for a in typing.get_args(hint) if a is not ...)


NUMBER_KEYS = [
    (cls, f.name)
    for cls in _settings()
    for f in dataclasses.fields(cls)
    if _numeric(typing.get_type_hints(cls)[f.name])
]


def test_the_walk_finds_the_number_keys() -> None:
    names = {f"{cls.__name__}.{name}" for cls, name in NUMBER_KEYS}
    assert {
        "Drive.town",
        "SignalConfig.scale",
        "ClockConfig.max_gap_s",
        "TrainConfig.channel_scale",
    } <= names
    assert len(names) > 80


@pytest.mark.parametrize(("cls", "name"), NUMBER_KEYS, ids=lambda v: getattr(v, "__name__", v))
def test_hostile_numbers_in_a_table_are_one_error(cls: type[Any], name: str) -> None:
    f = {f.name: f for f in dataclasses.fields(cls)}[name]
    assert "range" in f.metadata, f"{cls.__name__}.{name} has no declared range"
    hint = typing.get_type_hints(cls)[name]
    is_list = typing.get_origin(hint) is tuple or tuple in map(
        typing.get_origin, typing.get_args(hint)
    )
    required = {
        g.name: "x"
        for g in dataclasses.fields(cls)
        if g.default is dataclasses.MISSING and g.default_factory is dataclasses.MISSING
    }
    for value in (float("nan"), float("inf"), -1e308, 1e308, 10**30, -(10**30), "abc", True):
        table = {**required, name: [value, value] if is_list else value}
        with pytest.raises(DrivelogError, match=rf"file: {name} must be"):
            build(cls, table, "", "file")


# -- path arguments: what a command reads ------------------------------------------------------


PATH_INPUTS = [
    (command, action)
    for command, sub in _subparsers().items()
    for action in sub._actions
    if action.dest != "help" and _reads(action)
]


def test_the_walk_finds_the_inputs() -> None:
    found = {(c, a.dest) for c, a in PATH_INPUTS}
    assert {
        ("ingest", "logs"),
        ("ingest", "profile"),
        ("train", "shards"),
        ("drive", "runs"),
    } <= found


@pytest.mark.parametrize(("command", "action"), PATH_INPUTS, ids=lambda v: getattr(v, "dest", v))
def test_a_hostile_input_path_is_one_line(
    command: str,
    action: argparse.Action,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Empty, missing, a user's file, a user's folder: exit 1 or 2 with one error line, never
    a traceback, and nothing of the user's changed."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "notes.txt").write_text("the user's")
    (tmp_path / "folder").mkdir()
    (tmp_path / "folder" / "thesis.tex").write_text("the user's")
    sub = _subparsers()[command]
    for value in ("", str(tmp_path / "missing"), "notes.txt", "folder"):
        words = [command]
        for other in sub._actions:
            given = value if other is action else None
            if other.dest == "help" or (
                given is None and not (other.required or not other.option_strings)
            ):
                continue
            if given is None:
                given = str(tmp_path / "fresh" / other.dest)  # a new output, or a missing input
            words += [*other.option_strings[:1], given]
        try:
            code = main(words)
        except SystemExit as usage:  # argparse's: an empty path is a usage error
            code = usage.code
        err = capsys.readouterr().err.strip().splitlines()
        assert code in (1, 2) and err, (words, code, err)
        if code == 1:
            assert len(err) == 1 and err[0].startswith(f"drivelog {command}: error: "), (words, err)
        assert (tmp_path / "notes.txt").read_text() == "the user's"
        assert [p.name for p in (tmp_path / "folder").iterdir()] == ["thesis.tex"]
