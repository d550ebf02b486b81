"""`drivelog stats`: a dataset at a glance (issue 36, item 8). The page's numbers are the
dataset's own, every picture it shows is there, and its folder is guarded like any output."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from cli.main import main
from drivelog.dataset import open_dataset
from pipelines.balance import run_balance
from pipelines.ingest import IngestConfig, run_ingest
from pipelines.routes import run_routes
from pipelines.stats import run_stats
from pipelines.synth import SynthOutputs


def test_the_page_holds_the_datasets_numbers_and_its_pictures(
    synth_logs: dict[str, SynthOutputs], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    synth = synth_logs["mcap"]
    out = tmp_path / "ds"
    run_ingest([synth.log, synth_logs["ros1"].log], synth.profile, out, IngestConfig(workers=1))
    bare = run_stats(out)  # before routes and balance: said so, not an error
    assert "commands" not in bare and "balance" not in bare
    assert "No route commands yet" in (out / "stats" / "index.html").read_text()
    run_routes(out)
    run_balance(out)
    assert main(["stats", str(out)]) == 0
    assert capsys.readouterr().out.startswith(f"{out}/stats/index.html: ")
    numbers = json.loads((out / "stats" / "stats.json").read_text())
    frames = open_dataset(out).frames()
    assert sum(v["frames"] for v in numbers["episodes"].values()) == len(frames)
    assert numbers["commands"]["straight"] == int((frames["command"] == 0).sum())
    assert numbers["signals"]["speed"]["max"] == pytest.approx(frames["speed"].max())
    page = (out / "stats" / "index.html").read_text()
    pictures = re.findall(r"<img src='([^']+)'", page)
    assert set(pictures) == {"episodes.png", "signals.png", "track.png"}
    assert all((out / "stats" / p).read_bytes().startswith(b"\x89PNG") for p in pictures)
    assert f"{len(frames)} frames kept" in page and "effective sample size" in page


def test_a_folder_that_is_not_a_stats_page_is_refused(
    synth_logs: dict[str, SynthOutputs], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    synth = synth_logs["mcap"]
    out = tmp_path / "ds"
    run_ingest([synth.log], synth.profile, out, IngestConfig(workers=1))
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "index.html").write_text("my page")
    assert main(["stats", str(out), "--out", str(mine)]) == 1
    assert "not a drivelog stats page (no stats.json in it)" in capsys.readouterr().err
    assert (mine / "index.html").read_text() == "my page"
    assert main(["stats", str(out), "--out", str(tmp_path / "page")]) == 0
    assert main(["stats", str(out), "--out", str(tmp_path / "page")]) == 0  # its own: replaced
