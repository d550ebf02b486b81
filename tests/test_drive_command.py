"""`drivelog drive`: the command, its outputs, resuming and what it refuses."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cli.main import main
from drivelog import open_dataset, open_log
from drivelog.config import ClosedLoopConfig, SynthConfig, TrainConfig
from drivelog.drive.logs import ENGAGED_TOPIC, INTERVENTION_TOPIC
from drivelog.drive.policies import one_thread
from drivelog.drive.referee import drive_attempt
from drivelog.drive.results import PROFILE
from drivelog.images import decode_jpeg
from drivelog.routes import LEFT, STRAIGHT
from drivelog.sim.cameras import Cameras
from drivelog.sim.car import Plan
from drivelog.sim.env import LoopConfig
from drivelog.sim.render import daylight
from drivelog.sim.route import route_through
from drivelog.sim.safety import INTERVENTIONS
from drivelog.sim.town import Attempt
from drivelog.sim.world import StreetGrid
from drivelog.synth.log import CAMERA_TOPICS, SyntheticDrive
from pipelines.drive import _write_log
from pipelines.ingest import IngestConfig, run_ingest
from pipelines.recording import record_attempt
from pipelines.synth import run_synth
from pipelines.train import run_train
from tests.conftest import entities

SCORE_KEYS = {
    *("attempts", "completed", "distance_m", "m_per_intervention", "interventions", "success"),
    "repeats",
}


@pytest.fixture(scope="module")
def run(training_shards: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("drive-run") / "sv"
    tiny = TrainConfig(steps=10, channel_scale=0.125, batch_size=8, checkpoint_every=10**6)
    run_train(training_shards, out, tiny, echo=lambda _: None)
    return out


@pytest.fixture(scope="module")
def drives(
    run: Path, training_shards: Path, tmp_path_factory: pytest.TempPathFactory
) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("drives") / "drives"
    args = ["drive", "expert", "constant", str(run), "--out", str(out)]
    args += ["--shards", str(training_shards), "--json"]
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert main(args) == 0
    return out, json.loads(printed.getvalue())


@pytest.mark.slow  # the drives fixture: 12 attempts through the command line (60 s)
def test_the_scores_have_table_1s_closed_loop_columns_per_policy(drives: tuple[Path, dict]) -> None:
    out, results = drives
    assert list(results) == ["expert", "constant", "sv"]
    for s in results.values():
        assert set(s) == SCORE_KEYS
        assert set(s["distance_m"]) == {"manoeuvres", "lane_following", "traffic_follow"}
        assert set(s["m_per_intervention"]) == set(s["distance_m"])
        for m in s["m_per_intervention"].values():
            assert set(m) == {"value", "low", "high"}
        assert set(s["interventions"]["by_type"]) == set(INTERVENTIONS)
        assert set(s["success"]) == {"left", "right", "stop_car"}
        assert s["attempts"] == {"manoeuvres": {"A": 2, "B": 2}, "traffic_follow": {}}
    assert results["expert"]["interventions"]["total"] == 0
    assert results["constant"]["interventions"]["total"] >= 5
    assert json.loads((out / "results.json").read_text()) == results
    table = (out / "results.md").read_text()
    assert all(f"| {name} |" in table for name in results)
    assert len(list((out / "attempts" / "sv").glob("*.json"))) == 4


@pytest.mark.slow  # the drives fixture: 12 attempts through the command line (60 s)
def test_each_attempt_has_a_recording_that_rerun_verifies(drives: tuple[Path, dict]) -> None:
    out, _ = drives
    expert = entities(out / "attempts" / "expert" / "A-forward-seed0.rrd")
    assert {"/map/route", "/map/policy", "/car/speed", "/car/steering"} <= expert
    assert {"/plan/speed/policy", "/plan/speed/expert", "/plan/steering/policy"} <= expert
    assert "/map/interventions" not in expert  # the expert drove it untouched
    constant = entities(out / "attempts" / "constant" / "A-forward-seed0.rrd")
    assert {"/map/interventions", "/interventions", "/map/safety_driver"} <= constant


@pytest.mark.slow  # the drives fixture: 12 attempts through the command line (60 s)
def test_the_pictures_are_there_and_results_md_links_to_them(drives: tuple[Path, dict]) -> None:
    """A map per attempt, the summary figure, and a results.md whose every link resolves, and
    attempt records that name their intervention types (issue 36, item 7)."""
    import re

    out, _ = drives
    for record in (out / "attempts").glob("*/*.json"):
        assert record.with_suffix(".png").read_bytes().startswith(b"\x89PNG"), record
        for intervention in json.loads(record.read_text())["result"]["interventions"]:
            assert intervention["type"] == INTERVENTIONS[intervention["kind"]]
    assert (out / "summary.png").read_bytes().startswith(b"\x89PNG")
    page = (out / "results.md").read_text()
    assert page.startswith("# Closed loop in the test town") and "Settings: town 1000" in page
    links = re.findall(r"\]\(([^)]+)\)", page)
    assert len(links) == 1 + 2 * 12 and all((out / link).is_file() for link in links)


@pytest.mark.slow  # the drives fixture: 12 attempts through the command line (60 s)
def test_a_second_run_drives_nothing_again(
    drives: tuple[Path, dict], run: Path, training_shards: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out, results = drives
    files = {p: p.stat().st_mtime_ns for p in (out / "attempts").rglob("*.json")}
    args = ["drive", "expert", "constant", str(run), "--out", str(out)]
    assert main([*args, "--shards", str(training_shards), "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == results
    assert {p: p.stat().st_mtime_ns for p in (out / "attempts").rglob("*.json")} == files


@pytest.mark.slow  # the drives fixture: 12 attempts through the command line (60 s)
def test_other_settings_need_force_and_force_keeps_the_users_files(
    drives: tuple[Path, dict], capsys: pytest.CaptureFixture[str]
) -> None:
    out, _ = drives
    assert main(["drive", "expert", "--out", str(out), "--town", "5"]) == 1
    err = capsys.readouterr().err
    assert "drives with other settings are there (town 1000 there, 5 asked); pass --force" in err
    (out / "notes.txt").write_text("mine")
    other = next(p for p in (out / "attempts").iterdir() if p.name != "expert")
    (other / "notes.txt").write_text("mine too")  # beside the attempts drive wrote
    assert main(["drive", "expert", "--out", str(out), "--town", "5", "--force"]) == 0
    assert (out / "notes.txt").read_text() == "mine"
    assert (other / "notes.txt").read_text() == "mine too"
    assert [p.name for p in other.iterdir()] == ["notes.txt"]  # drive's own files went
    assert sorted(p.name for p in (out / "attempts").iterdir()) == sorted(["expert", other.name])


def test_bad_input_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["drive", "constant", "--out", str(tmp_path / "d")]) == 1
    assert "needs --shards" in capsys.readouterr().err
    for onset in ("-1", "nan", "inf", "abc", ""):  # a distance of 0 m or more, or usage
        with pytest.raises(SystemExit) as info:
            main(["drive", "expert", "--out", str(tmp_path / "d"), "--command-onset", onset])
        assert info.value.code == 2
    for workers in ("0", "-1", "1.5", "x"):
        with pytest.raises(SystemExit) as info:
            main(["drive", "expert", "--out", str(tmp_path / "d"), "--workers", workers])
        assert info.value.code == 2
    assert main(["drive", "expert", "--out", str(tmp_path / "d"), "--ray-address", "h:1"]) == 1
    assert "--ray-address needs --executor ray" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()
    (tmp_path / "run").mkdir()
    assert main(["drive", str(tmp_path / "run"), "--out", str(tmp_path / "d")]) == 1
    assert "no model.safetensors" in capsys.readouterr().err
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "drive.json").write_text("{}")
    assert main(["drive", "expert", "--out", str(tmp_path / "mine"), "--force"]) == 1
    assert "not drivelog drives" in capsys.readouterr().err
    assert (tmp_path / "mine" / "drive.json").read_text() == "{}"


def test_drives_scored_by_the_earlier_referee_need_force(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Attempts scored by another referee are not resumed beside new ones."""
    out = tmp_path / "d"
    out.mkdir()
    old = {"format": "drivelog-drive", "format_version": 1, "config": ClosedLoopConfig().to_dict()}
    (out / "drive.json").write_text(json.dumps(old))
    assert main(["drive", "expert", "--out", str(out)]) == 1
    assert "another version of the referee" in capsys.readouterr().err
    assert json.loads((out / "drive.json").read_text()) == old


def test_a_setting_newer_than_the_drives_record_is_its_default_there(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Drives recorded before parked cars existed had none: they resume without --force, and
    asking for parked cars is another setting."""
    from drivelog.drive.results import FORMAT_VERSION

    out = tmp_path / "d"
    out.mkdir()
    config = ClosedLoopConfig().to_dict()
    del config["parked_cars_per_km"]
    old = {"format": "drivelog-drive", "format_version": FORMAT_VERSION, "config": config}
    (out / "drive.json").write_text(json.dumps(old))
    assert main(["drive", "expert", "--out", str(out), "--parked-cars", "5"]) == 1
    assert "parked_cars_per_km 0.0 there, 5.0 asked" in capsys.readouterr().err
    assert main(["drive", "expert", "--out", str(out)]) == 0


def test_a_policy_sees_the_very_pixels_that_synth_logs_hold(tmp_path: Path) -> None:
    """The loop's cameras against drivelog synth's front image at the same pose and time."""
    cfg = SynthConfig(minutes=0.05, seed=4, camera_size=(160, 90))
    made = run_synth(tmp_path / "d.mcap", "mcap", cfg)
    with open_log(made.log) as log:
        first = next(iter(log.messages([CAMERA_TOPICS["front"]])))
    drive = SyntheticDrive(cfg)
    t = (first.header_stamp_ns - drive.t0_ns) / 1e9
    pose = drive.pose(t)
    sensor = Cameras(StreetGrid(seed=cfg.seed), daylight(cfg.seed), ("front",), (160, 90))
    (seen,) = sensor.images(pose, drive.lead_pose(t))
    logged = decode_jpeg(bytes(first.message.data))
    assert np.array_equal(seen, logged)


def test_an_attempts_log_ingests_with_its_profile_and_says_who_drove(tmp_path: Path) -> None:
    class SteerStraight:
        def plan(self, observation: dict[str, Any], info: dict[str, Any]) -> Plan:
            return Plan(7.0, 0.0, 0.0, 0.0)

    path = route_through(StreetGrid(seed=1000), (0, 0), 0, [STRAIGHT, LEFT, STRAIGHT])
    attempt = Attempt("T", "forward", path)
    result = drive_attempt(attempt, SteerStraight(), LoopConfig(traffic=True))
    log = tmp_path / "attempts" / "T-forward.mcap"
    log.parent.mkdir()
    _write_log(result, attempt, 1000, (96, 54), log)
    record_attempt(result, attempt, 1000, tmp_path / "a.rrd", log)
    assert "/cameras/front" in entities(tmp_path / "a.rrd")
    with open_log(log) as opened:
        marks = [
            (m.topic, m.message.data) for m in opened.messages([ENGAGED_TOPIC, INTERVENTION_TOPIC])
        ]
    codes = [int(v) for topic, v in marks if topic == INTERVENTION_TOPIC and v >= 0]
    assert codes == [i.kind for i in result.interventions]
    engaged = [v for topic, v in marks if topic == ENGAGED_TOPIC]
    assert 0 < sum(engaged) < len(engaged)  # both drove
    record = run_ingest([log], log.parent / PROFILE, tmp_path / "ds", IngestConfig(workers=1))
    assert record["failed"] == {}
    assert record["counts"]["kept_frames"] > 0.95 * len(engaged)
    frame = open_dataset(tmp_path / "ds").frames().iloc[0]
    assert open_dataset(tmp_path / "ds").image("front", frame["episode"], frame["frame"]).shape == (
        54,
        96,
        3,
    )


@pytest.mark.slow
def test_drive_with_logs_writes_one_per_attempt(tmp_path: Path) -> None:
    args = ["drive", "expert", "--out", str(tmp_path / "d"), "--logs", "--camera-size", "64x36"]
    assert main(args) == 0
    logs = sorted((tmp_path / "d" / "attempts" / "expert").glob("*.mcap"))
    assert len(logs) == 4 and (tmp_path / "d" / "attempts" / "expert" / PROFILE).is_file()


def test_a_policy_drives_on_one_thread_and_the_threads_come_back() -> None:
    import cv2
    import torch

    before = torch.get_num_threads(), cv2.getNumThreads()
    with one_thread():
        assert (torch.get_num_threads(), cv2.getNumThreads()) == (1, 1)
    assert (torch.get_num_threads(), cv2.getNumThreads()) == before


def test_drive_puts_parked_cars_on_every_route_and_the_expert_passes_them(tmp_path: Path) -> None:
    out = tmp_path / "d"
    assert main(["drive", "expert", "--out", str(out), "--parked-cars", "15", "--json"]) == 0
    results = json.loads((out / "results.json").read_text())
    assert results["expert"]["interventions"]["total"] == 0
    for record in (out / "attempts" / "expert").glob("*.json"):
        assert len(json.loads(record.read_text())["result"]["parked_m"]) >= 2, record.name
        assert record.with_suffix(".png").exists()
    assert "parked_cars_per_km 15" in (out / "results.md").read_text()


def test_attempts_that_repeat_the_first_are_warned_of_driven_and_not_scored(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "d"
    assert main(["drive", "expert", "--out", str(out), "--attempts", "2", "--json"]) == 0
    captured = capsys.readouterr()
    assert "--attempts 2 without --parked-cars: attempts without the pace car repeat" in (
        captured.err
    )
    scored = json.loads(captured.out)["expert"]
    assert scored["repeats"] == 4 and scored["attempts"]["manoeuvres"] == {"A": 2, "B": 2}
    assert len(list((out / "attempts" / "expert").glob("*-seed1.json"))) == 4  # driven, kept
    assert "(here: expert 4)" in (out / "results.md").read_text()


def test_attempts_driven_in_worker_processes_are_the_same_to_the_bit(
    run: Path, tmp_path: Path
) -> None:
    """`--workers`: each attempt is driven and written in a worker process, which loads the
    run's policy once; the scores and every attempt's record are those of one process, and the
    echo says each attempt once."""
    from drivelog.drive.results import ATTEMPTS
    from pipelines.drive import run_drive

    cfg = ClosedLoopConfig(attempts=1)
    lines: dict[int, list[str]] = {1: [], 2: []}
    scored = {
        n: run_drive([str(run)], tmp_path / str(n), cfg, echo=lines[n].append, workers=n)
        for n in (1, 2)
    }
    assert scored[1] == scored[2]
    records = {
        n: {
            p.relative_to(tmp_path / str(n)): p.read_bytes()
            for p in (tmp_path / str(n) / ATTEMPTS).rglob("*.json")
        }
        for n in (1, 2)
    }
    assert records[1] == records[2] and len(records[1]) == 4
    assert sorted(lines[1]) == sorted(lines[2]) and len(lines[2]) == 4


def test_a_run_records_the_image_size_its_policy_sees(
    run: Path, training_shards: Path, tmp_path: Path
) -> None:
    """The shards' manifest and the run's record say what the cameras are; drive reads the
    run's record, and no longer needs the shards to find it."""
    import shutil

    from drivelog.runs import RECORD as RUN_RECORD
    from drivelog.shards import read_manifest
    from pipelines.drive import _training_size

    assert read_manifest(training_shards).image_size == (64, 36)
    copy = Path(shutil.copytree(run, tmp_path / "sv"))
    record = json.loads((copy / RUN_RECORD).read_text())
    assert record["images"] == {"cameras": ["front"], "size": [64, 36]}
    record["shards"]["path"] = str(tmp_path / "gone")
    (copy / RUN_RECORD).write_text(json.dumps(record))
    assert _training_size(copy) == (64, 36)
