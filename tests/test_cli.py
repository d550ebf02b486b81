"""The command line: exit codes, exact one-line errors, JSON output."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import pytest

from cli.main import COMMANDS, build_parser, main
from tests.conftest import ROS1, ROSBAG2


def run(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    code = main(list(args))
    out, err = capsys.readouterr()
    return code, out, err


def test_info_json_lists_topics_and_can_ids(
    capsys: pytest.CaptureFixture[str], synth_logs: dict
) -> None:
    code, out, _ = run(capsys, "info", "--json", str(synth_logs["mcap"].log))
    assert code == 0
    (summary,) = json.loads(out)
    assert {t["topic"] for t in summary["topics"]} >= {"/camera/front/image/compressed", "/can/rx"}
    assert len(summary["can_ids"]) == 5
    assert summary["size_bytes"] == synth_logs["mcap"].log.stat().st_size


def test_info_names_can_ids_from_a_dbc(
    capsys: pytest.CaptureFixture[str], synth_logs: dict
) -> None:
    code, out, _ = run(
        capsys, "info", str(synth_logs["ros2"].log), "--dbc", str(synth_logs["ros2"].dbc)
    )
    assert code == 0
    assert "/can/rx 0x025 STEER_ANGLE_SENSOR" in out and "100.00" in out


@pytest.mark.shared_data
def test_info_of_an_empty_file_is_one_line_and_exit_1(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = run(capsys, "info", str(ROS1 / "empty-file.bag"))
    assert code == 1 and out == ""  # a stray newline once came before the error
    assert err == f"drivelog info: error: {ROS1 / 'empty-file.bag'}: the file is empty\n"


@pytest.mark.shared_data
def test_info_goes_on_past_a_bad_log(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = run(capsys, "info", str(ROS1 / "empty-file.bag"), str(ROS1 / "example.bag"))
    assert code == 1 and "example.bag" in out and err.count("\n") == 1


@pytest.mark.shared_data
def test_info_of_the_empty_ros2_bag_says_it_has_no_messages(
    capsys: pytest.CaptureFixture[str],
) -> None:
    code, out, _ = run(capsys, "info", str(ROSBAG2 / "ros2bag/test/resources/empty_bag"))
    assert code == 0 and "(no messages)" in out and "/rosout" in out


def test_info_of_a_truncated_mcap_warns_of_the_loss(
    capsys: pytest.CaptureFixture[str], synth_logs: dict, tmp_path: Path
) -> None:
    data = synth_logs["mcap"].log.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    code, out, err = run(capsys, "info", str(cut))
    assert code == 0
    assert "damaged: " in out and "salvaged" in out
    assert err.startswith("warning: ") and "truncated" in err and "Traceback" not in err


def test_synth_refuses_to_overwrite_without_force(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    out_path = tmp_path / "s.mcap"
    out_path.write_text("keep me")
    code, _, err = run(capsys, "synth", str(out_path), "--minutes", "0.05")
    assert code == 1
    assert err == f"drivelog synth: error: {out_path}: already exists; pass --force to replace it\n"
    assert out_path.read_text() == "keep me"


def test_synth_rejects_a_format_that_contradicts_the_name(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    code, _, err = run(capsys, "synth", str(tmp_path / "s.mcap"), "--format", "ros1")
    assert code == 1 and "ends in '.mcap' but --format is ros1" in err


def test_synth_writes_log_profile_truth_and_dbc(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    code, _out, _ = run(
        capsys, "synth", str(tmp_path / "s.bag"), "--minutes", "0.05", "--camera-size", "32x18"
    )
    assert code == 0
    for name in ("s.bag", "s.profile.toml", "s.truth.json", "drivelog-synth.dbc"):
        assert (tmp_path / name).is_file(), name
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_bad_camera_size_is_a_usage_error(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    with pytest.raises(SystemExit) as info:
        main(["synth", str(tmp_path / "s.mcap"), "--camera-size", "big"])
    assert info.value.code == 2
    assert "'big' is not WIDTHxHEIGHT" in capsys.readouterr().err


def test_every_command_has_help(capsys: pytest.CaptureFixture[str]) -> None:
    for command in (m.__name__.split(".")[-1] for m in COMMANDS):
        name = {"routes": "annotate-routes", "import_lerobot": "import"}.get(command, command)
        with pytest.raises(SystemExit) as info:
            main([name, "--help"])
        assert info.value.code == 0
        shown = capsys.readouterr().out
        assert "usage: drivelog " + name in shown
        # argparse %-formats help strings but not descriptions: "%%" there shows as it is.
        assert "%%" not in shown, f"drivelog {name} --help shows a doubled %"


def test_every_option_and_argument_is_explained() -> None:
    parser = build_parser()
    commands = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    assert len(commands.choices) == len(COMMANDS)
    for name, sub in commands.choices.items():
        assert sub.description and len(sub.description) > 80, name
        for action in sub._actions:
            if isinstance(action, argparse._HelpAction):
                continue
            assert action.help, f"drivelog {name}: {action.dest} has no help"


# NumPy too: drivelog.balance on the import path put 0.2 s on every start (8a068bc, found by
# bench_cli_start at 0.57 s beyond bare Python against its 0.5).
HEAVY = ("torch", "cv2", "pandas", "numpy")


def _heavy_modules_after(code: str, heavy: tuple[str, ...] = HEAVY) -> list[str]:
    """Run `code` in a fresh interpreter; return the heavy modules it left imported."""
    check = f"{code}\nimport sys\nprint(' '.join(m for m in {heavy!r} if m in sys.modules))"
    done = subprocess.run([sys.executable, "-c", check], capture_output=True, text=True, check=True)
    return done.stdout.split()


def test_importing_the_command_line_loads_no_torch_cv2_pandas_or_numpy() -> None:
    assert _heavy_modules_after("import cli.main") == []


def test_every_commands_help_loads_no_torch_cv2_pandas_or_numpy() -> None:
    code = (
        "import contextlib, io\n"
        "import argparse\n"
        "from cli.main import build_parser\n"
        "parser = build_parser()\n"
        "(commands,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]\n"
        "assert len(commands.choices) == 17\n"
        "for args in [['--help']] + [[name, '--help'] for name in commands.choices]:\n"
        "    with contextlib.suppress(SystemExit), contextlib.redirect_stdout(io.StringIO()):\n"
        "        parser.parse_args(args)\n"
    )
    assert _heavy_modules_after(code) == []


def test_info_on_a_log_loads_no_torch_cv2_or_pandas(synth_logs: dict) -> None:
    code = (
        "import contextlib, io\n"
        "from cli.main import main\n"
        "with contextlib.redirect_stdout(io.StringIO()):\n"
        f"    assert main(['info', {str(synth_logs['mcap'].log)!r}]) == 0\n"
    )
    assert _heavy_modules_after(code, ("torch", "cv2", "pandas")) == []  # a log's times: NumPy
