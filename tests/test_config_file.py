"""`--config FILE.toml`: a command's settings from a file, by their settings names; the command
line wins; a bad file is one line and exit status 1."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from cli.config_file import with_config
from cli.main import build_parser, main


def _parsed(argv: list[str]) -> argparse.Namespace:
    parser = build_parser()
    (group,) = (a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return with_config(parser, group.choices[argv[0]], parser.parse_args(argv), argv)


def test_a_files_settings_are_the_defaults_and_the_command_line_wins(tmp_path: Path) -> None:
    config = tmp_path / "train.toml"
    config.write_text("steps = 1000\nbatch_size = 64\nchannel_scale = 0.5\ne2e = true\n")
    args = _parsed(["train", "S", "--out", "R", "--config", str(config), "--steps", "7"])
    assert (args.steps, args.batch_size, args.channel_scale, args.e2e) == (7, 64, 0.5, True)
    plain = _parsed(["train", "S", "--out", "R"])
    assert (plain.steps, plain.batch_size, plain.e2e) == (200_000, 256, False)
    # A field whose option has another name is set by the field's (as in a plan).
    export = tmp_path / "export.toml"
    export.write_text("horizon_s = 2.0\ntakeover_window_s = 1.5\n")
    args = _parsed(["export", "D", "--out", "S", "--config", str(export)])
    assert (args.horizon, args.takeover_window) == (2.0, 1.5)


def test_the_file_reaches_the_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    config = tmp_path / "small.toml"
    config.write_text("channel_scale = 0.25\n")
    assert main(["train", "--dry-run", "--json", "--config", str(config)]) == 0
    from_file = json.loads(capsys.readouterr().out)
    assert main(["train", "--dry-run", "--json", "--channel-scale", "0.25"]) == 0
    assert from_file == json.loads(capsys.readouterr().out)
    assert main(["train", "--dry-run", "--json"]) == 0
    assert from_file != json.loads(capsys.readouterr().out)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("stepz = 5\n", "unknown key 'stepz' for train; allowed: "),
        ("steps = 0\n", "steps: "),
        ("steps = 'many'\n", "steps must be a number, got 'many'"),
        ("steps = true\n", "steps must be a number, got True"),
        ("e2e = 1\n", "e2e must be true or false, got 1"),
        ("steps = \n", "not valid TOML"),
    ],
)
def test_a_bad_file_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, message: str
) -> None:
    config = tmp_path / "bad.toml"
    config.write_text(text)
    assert main(["train", "--dry-run", "--config", str(config)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0] and str(config) in err[0], err


def test_a_missing_file_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["train", "--dry-run", "--config", str(tmp_path / "none.toml")]) == 1
    assert "no such settings file" in capsys.readouterr().err


def test_only_commands_with_settings_take_a_file() -> None:
    parser = build_parser()
    (group,) = (a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    taking = {
        name for name, sub in group.choices.items() if any(a.dest == "config" for a in sub._actions)
    }
    assert {"train", "export", "synth", "drive", "pretrain", "ingest", "demo"} <= taking
    assert not {"info", "view", "check"} & taking
