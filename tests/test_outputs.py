"""What each stage may replace and when it must refuse (docs/outputs.md).

`--force` replaces only an output that drivelog recognises as its own, by its record; a second
writer of an output that one stage holds is refused with one line. Each case puts a user's
files where the output goes, and checks that they are still there, byte for byte.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

import pytest

from cli.argtypes import OutputPath
from cli.main import build_parser, main
from drivelog import atomic
from tests.conftest import files


def run(capsys: pytest.CaptureFixture[str], *args: object) -> tuple[int, list[str]]:
    try:
        code = main([str(a) for a in args])
    except SystemExit as usage:  # argparse's usage error (exit 2): an empty in-place folder
        code = int(usage.code or 0)
    return code, capsys.readouterr().err.splitlines()


def users_folder(path: Path) -> dict[str, bytes]:
    """A folder of a user's own, given as an output by mistake; what it holds."""
    path.mkdir(parents=True)
    (path / "thesis.tex").write_text("\\chapter{Driving}")
    (path / "figures").mkdir()
    (path / "figures" / "route.png").write_bytes(b"\x89PNG not really")
    return files(path)


def test_export_force_replaces_shards_but_not_a_users_folder(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    mine = users_folder(tmp_path / "mine")
    code, err = run(
        capsys, "export", tmp_path / "any-dataset", "--out", tmp_path / "mine", "--force"
    )
    assert code == 1
    assert err == [
        f"drivelog export: error: {tmp_path / 'mine'}: not drivelog shards (no manifest.json of "
        "them); drivelog replaces only what it wrote, so give another output"
    ]
    assert files(tmp_path / "mine") == mine


def test_pretrain_force_replaces_its_weights_but_not_a_users_file(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    mine = tmp_path / "resnet.safetensors"
    mine.write_bytes(b"weights of my own, from elsewhere")
    code, err = run(capsys, "pretrain", tmp_path / "any-dataset", "--out", mine, "--force")
    assert code == 1 and len(err) == 1
    assert f"{mine}: not drivelog perception weights; drivelog replaces only" in err[0]
    assert mine.read_bytes() == b"weights of my own, from elsewhere"


def test_synth_force_replaces_its_log_but_not_a_users_recording(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    recording = tmp_path / "drive.mcap"
    recording.write_bytes(b"\x89MCAP0\r\n a real drive of mine")
    code, err = run(capsys, "synth", recording, "--minutes", "0.05", "--force")
    assert code == 1 and len(err) == 1
    assert f"{recording}: not a drivelog synth log (no drive.truth.json)" in err[0]
    assert recording.read_bytes() == b"\x89MCAP0\r\n a real drive of mine"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["drive.mcap"]

    ours = tmp_path / "ours.mcap"
    for _ in range(2):  # its own log it replaces
        code, err = run(
            capsys, "synth", ours, "--minutes", "0.05", "--camera-size", "32x18", "--force"
        )
        assert code == 0, err


@pytest.mark.parametrize(
    ("stage", "args"),
    [
        ("annotate-routes", ["{out}"]),
        ("balance", ["{out}"]),
        ("export", ["{tmp}/any-dataset", "--out", "{out}"]),
        ("pretrain", ["{tmp}/any-dataset", "--out", "{out}"]),
        ("train", ["{tmp}/any-shards", "--out", "{out}"]),
    ],
)
def test_a_second_writer_of_an_output_is_refused_with_one_line(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, stage: str, args: list[str]
) -> None:
    """As a first run holds the output while it runs (as ingest's test does it); the second
    is refused before it reads anything, and leaves the output as it was."""
    out = tmp_path / ("weights.safetensors" if stage == "pretrain" else "out")
    if stage == "pretrain":
        out.write_bytes(b"being written")
    else:
        out.mkdir()
    before = out.read_bytes() if out.is_file() else files(out)
    argv = [a.format(out=out, tmp=tmp_path) for a in args]
    if stage in ("export", "pretrain"):
        argv.append("--force")  # past the cli's own "already exists"
    with atomic.sole_writer(out, stage, folder=out.is_dir()):
        code, err = run(capsys, stage, *argv)
    assert code == 1
    assert err == [
        f"drivelog {stage}: error: {out}: another drivelog process is writing to it; wait "
        f"until it ends, or give {stage} another output"
    ]
    assert (out.read_bytes() if out.is_file() else files(out)) == before


def test_a_lock_leaves_no_folder_where_the_stage_made_none(tmp_path: Path) -> None:
    with atomic.sole_writer(tmp_path / "new", "export"):
        assert (tmp_path / "new").is_dir()
    assert not (tmp_path / "new").exists()
    with atomic.sole_writer(tmp_path / "kept", "export"):
        (tmp_path / "kept" / "manifest.json").write_text("{}")
    assert (tmp_path / "kept" / "manifest.json").exists()


@pytest.mark.parametrize(
    ("stage", "args"),
    [
        ("export", ["{tmp}/any-dataset", "--out", "{file}/shards"]),
        ("ingest", ["{tmp}/log.mcap", "--profile", "{tmp}/p.toml", "--out", "{file}/ds"]),
        ("synth", ["{file}/drive.mcap"]),
        ("train", ["{tmp}/any-shards", "--out", "{file}/run"]),
    ],
)
def test_an_output_under_a_file_is_one_line(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, stage: str, args: list[str]
) -> None:
    """An --out whose parent is a file: the system's reason, with the path, in one line."""
    a_file = tmp_path / "notes.txt"
    a_file.write_text("mine")
    code, err = run(capsys, stage, *[a.format(tmp=tmp_path, file=a_file) for a in args])
    assert code == 1 and len(err) == 1 and err[0].startswith(f"drivelog {stage}: error: ")
    assert err[0].startswith(f"drivelog {stage}: error: {a_file}: a file, where a folder must be")
    assert a_file.read_text() == "mine"


def test_view_replaces_a_recording_but_not_a_users_file(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, synth_logs: dict
) -> None:
    thesis = tmp_path / "thesis.tex"
    thesis.write_text("\\chapter{Driving}")
    code, err = run(capsys, "view", synth_logs["mcap"].log, "--save", thesis)
    assert code == 1 and len(err) == 1
    assert f"{thesis}: not a Rerun recording (it does not start as one)" in err[0]
    assert thesis.read_text() == "\\chapter{Driving}"


def test_a_full_disk_is_one_line_and_leaves_nothing_half_written(
    capsys: pytest.CaptureFixture[str], small_disk: Callable[[str, bool], Path]
) -> None:
    disk = small_disk("200k", False)
    code, err = run(capsys, "synth", disk / "drive.mcap", "--minutes", "0.2")
    assert code == 1
    assert [line for line in err if not line.startswith("drive.mcap: ")] == [
        f"drivelog synth: error: cannot write {disk / 'drive.mcap'}: No space left on device"
    ]
    assert sorted(p.name for p in disk.iterdir()) == ["inside"]  # no temporary is left


def test_a_read_only_output_is_refused_before_any_work(
    capsys: pytest.CaptureFixture[str], small_disk: Callable[[str, bool], Path], synth_logs: dict
) -> None:
    disk = small_disk("1m", True)
    synth = synth_logs["mcap"]
    for stage, argv in (
        ("ingest", [synth.log, "--profile", synth.profile, "--out", disk / "inside"]),
        ("pretrain", [disk / "any-dataset", "--out", disk / "w.safetensors"]),
        ("synth", [disk / "drive.mcap"]),
    ):
        code, err = run(capsys, stage, *argv)
        assert code == 1 and len(err) == 1, err
        assert "read-only here, so" in err[0] and f"{stage} cannot write its output" in err[0]
    code, err = run(capsys, "export", disk / "any-dataset", "--out", disk / "shards")
    assert code == 1 and err == [
        f"drivelog export: error: {disk / 'shards'}: Read-only file system"
    ]


def test_drive_never_writes_into_a_users_folder_with_force_or_without(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    """A folder holding the user's own results.json and results.md was written over without
    --force (and refused with it: the check was the wrong way round)."""
    out = tmp_path / "mine"
    out.mkdir()
    (out / "results.json").write_text('{"mine": true}')
    (out / "results.md").write_text("# my results")
    before = files(out)
    for force in ((), ("--force",)):
        code, err = run(capsys, "drive", "expert", "--out", out, *force)
        assert code == 1 and len(err) == 1 and "not drivelog drives" in err[0], err
        assert files(out) == before


@pytest.mark.parametrize("where", ["", ".", "cwd"])
def test_an_output_that_is_the_current_directory_is_refused(
    where: str, capsys: pytest.CaptureFixture[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "notes.txt").write_text("mine")
    out = str(tmp_path) if where == "cwd" else where
    for args in (
        ("drive", "expert", "--out", out),
        ("export", tmp_path / "any-dataset", "--out", out),
        ("ingest", tmp_path / "log.mcap", "--profile", tmp_path / "p.toml", "--out", out),
    ):
        code, err = run(capsys, *args)
        assert code == 1 and len(err) == 1 and "the current directory" in err[0], (args, err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]


def test_an_output_inside_an_input_is_refused(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    """`drive RUN --out RUN` wrote its drives into the run it drove."""
    run_folder = users_folder(tmp_path / "run")
    for out in (tmp_path / "run", tmp_path / "run" / "drives"):
        code, err = run(capsys, "drive", tmp_path / "run", "--out", out)
        assert code == 1 and len(err) == 1 and "inside drive's input" in err[0], err
    assert files(tmp_path / "run") == run_folder


def test_a_file_is_never_replaced_by_a_folder_nor_a_folder_by_a_file(tmp_path: Path) -> None:
    """`evaluate --csv DIR` with DIR a dataset folder replaced the folder with a CSV file."""
    folder = tmp_path / "dataset"
    mine = users_folder(folder)
    with pytest.raises(atomic.DrivelogError, match="a folder, where a file must be written"):
        atomic.write_text(folder, "a,b\n1,2\n")
    assert files(folder) == mine
    single = tmp_path / "notes.txt"
    single.write_text("mine")
    refused = pytest.raises(atomic.DrivelogError, match="a file, where a folder must be written")
    with refused, atomic.atomic_path(single) as tmp:
        tmp.mkdir()
        (tmp / "part").write_text("x")
    assert single.read_text() == "mine"
    with pytest.raises(atomic.DrivelogError, match="a file, where drive writes a folder"):
        atomic.refuse_misplaced(single, "drive")


# -- every command's outputs, from the CLI's own declarations (issue 34, item 2) ---------------


def _writers() -> list[tuple[str, argparse.ArgumentParser, argparse.Action]]:
    """(command, its parser, an argument naming what it writes) for every command."""
    (group,) = (a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return [
        (command, sub, action)
        for command, sub in group.choices.items()
        for action in sub._actions
        if isinstance(action.type, OutputPath)
    ]


WRITERS = _writers()


def test_every_command_but_info_and_check_declares_what_it_writes() -> None:
    (group,) = (a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    assert set(group.choices) - {command for command, _, _ in WRITERS} == {"info", "check"}


def _argv(
    command: str, sub: argparse.ArgumentParser, output: argparse.Action, value: str, tmp: Path
) -> list[str]:
    """The command line with `value` as the output and a user's folder for every input."""
    words = [command]
    for action in sub._actions:
        if action is output:
            words += [*action.option_strings[:1], value]
        elif not action.option_strings and action.dest != "help":
            words.append(str(tmp / f"input-{action.dest}"))
        elif action.required:
            words += [action.option_strings[0], str(tmp / f"input-{action.dest}")]
    return words


def _hostile(output: OutputPath, tmp: Path) -> list[tuple[str, str]]:
    """The hostile values for an output and the words the refusal must hold (or "" where a
    stage's own check refuses it, in its own words)."""
    inputs = sorted(str(p) for p in tmp.glob("input-*"))
    cases = [("", "the current directory"), (".", "the current directory")]
    if output.in_place:  # a folder it adds to: never one of the user's
        return [("", ""), (str(tmp / "users-folder"), ""), (str(tmp / "users-file"), "")]
    for given in inputs[:1]:
        cases.append((given, "input"))
        if not output.within_inputs:
            cases.append((f"{given}/out", "input"))
    if output.kind == "folder":
        cases += [(str(tmp / "users-file"), "a file, where"), (str(tmp / "users-folder"), "")]
    elif output.kind == "file":
        cases += [(str(tmp / "users-folder"), "a folder, where"), (str(tmp / "users-file"), "")]
    else:
        cases.append((str(tmp / "users-file"), ""))
    return cases


@pytest.mark.parametrize(
    ("command", "sub", "output"), WRITERS, ids=[f"{c}-{a.dest}" for c, _, a in WRITERS]
)
def test_no_hostile_output_loses_a_user_byte(
    command: str,
    sub: argparse.ArgumentParser,
    output: argparse.Action,
    capsys: pytest.CaptureFixture[str],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Each hostile output, with or without --force, with a user's files everywhere (in the
    current directory, in every input, at the output): exit 1, one line, every byte kept."""
    cwd = tmp_path / "cwd"
    users_folder(cwd)
    monkeypatch.chdir(cwd)
    probe = _argv(command, sub, output, "x", tmp_path)
    for word in probe:
        if word.startswith(str(tmp_path / "input-")):
            users_folder(Path(word))
    users_folder(tmp_path / "users-folder")
    (tmp_path / "users-file").write_bytes(b"a file of the user's")
    before = files(tmp_path)
    forces = (
        [(), ("--force",)] if any("--force" in a.option_strings for a in sub._actions) else [()]
    )
    assert isinstance(output.type, OutputPath)
    for value, words in _hostile(output.type, tmp_path):
        for force in forces:
            argv = [*_argv(command, sub, output, value, tmp_path), *force]
            code, err = run(capsys, *argv)
            if code == 2:  # a usage error: argparse's usage lines, then its one error line
                assert output.type.in_place and value == "", (argv, err)
                assert err[-1].startswith(f"drivelog {command}: error: argument "), (argv, err)
            else:
                assert code == 1 and len(err) == 1, (argv, err)
                assert err[0].startswith(f"drivelog {command}: error: "), (argv, err)
                assert words in err[0], (argv, err)
            assert files(tmp_path) == before, argv
