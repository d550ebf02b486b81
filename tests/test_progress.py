"""Progress fits where it goes (issue 36, item 6): redrawn in place with a bar on a terminal,
a sparse line into a file, nothing with --quiet; news said once."""

from __future__ import annotations

import io
from pathlib import Path

import pytest

from cli.main import main
from drivelog.progress import Progress


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def run(progress: Progress, total: int = 1000) -> None:
    progress.start("drive.mcap", total)
    for done in range(1, total + 1):
        progress.update(done)
        if done == total // 2:
            progress.say("drive.mcap: news, said once")
    progress.finish()


def test_into_a_file_a_line_every_tenth_of_the_work_and_the_last() -> None:
    stream = io.StringIO()
    run(Progress(stream=stream))
    lines = stream.getvalue().splitlines()
    assert "\r" not in stream.getvalue()
    status = [line for line in lines if "news" not in line]
    assert 10 <= len(status) <= 12, lines  # the first, each tenth, the last
    assert status[-1].startswith("drive.mcap: 1000 frames in ")
    assert lines.count("drive.mcap: news, said once") == 1


def test_on_a_terminal_one_line_redrawn_with_a_bar() -> None:
    stream = Terminal()
    run(Progress(stream=stream))
    text = stream.getvalue()
    assert text.count("\r[") >= 2 and "[####################] drive.mcap: 1000 frames" in text
    # The status line ends once, at the finish; the news gets its own line, the bar cleared.
    assert text.count("\n") == 2 and text.endswith("\n")
    assert "\r\x1b[Kdrive.mcap: news, said once\n" in text


def test_quiet_shows_nothing(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(Progress, "quiet", True)
    for stream in (io.StringIO(), Terminal()):
        run(Progress(stream=stream))
        assert stream.getvalue() == ""


def test_one_log_is_not_shown_twice_and_quiet_is_quiet(
    synth_logs: dict, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """With one log, every ingest line said the same twice ('LOG: ... | all logs: ...')."""
    synth = synth_logs["mcap"]
    argv = ["ingest", str(synth.log), "--profile", str(synth.profile), "--workers", "1"]
    assert main([*argv, "--out", str(tmp_path / "a")]) == 0
    err = capsys.readouterr().err
    assert f"{synth.log.name}: " in err and "all logs" not in err
    assert main(["--quiet", *argv, "--out", str(tmp_path / "b")]) == 0
    captured = capsys.readouterr()
    assert captured.err == "" and "frames kept" in captured.out
    assert main([*argv, "--out", str(tmp_path / "b")]) == 0  # --quiet lasts one command
    assert "unchanged since it was ingested" in capsys.readouterr().err
