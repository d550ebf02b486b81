"""`drivelog check`: a profile seen to work on a log before a long ingest (issue 36, item 2).

Its numbers are ingest's own: the frames it would keep over the first seconds and their
signals' values equal what ingest keeps there."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from cli.main import main
from drivelog.dataset import open_dataset
from drivelog.logs import open_log
from drivelog.synth.log import CAMERA_TOPICS
from pipelines.check import run_check
from pipelines.ingest import IngestConfig, run_ingest
from pipelines.synth import SynthOutputs


def test_check_reports_what_ingest_keeps_over_the_first_seconds(
    synth_logs: dict[str, SynthOutputs], tmp_path: Path
) -> None:
    synth = synth_logs["mcap"]
    check = run_check(synth.log, synth.profile, seconds=10)
    assert check.problems == []
    roles = {r["key"]: r for r in check.roles}
    assert roles["cameras.front"]["type"] == "sensor_msgs/msg/CompressedImage"
    assert roles["can.topic"]["rate_hz"] == pytest.approx(500, rel=0.02)  # five 100 Hz messages
    assert {m["message"] for m in check.can} >= {"WHEEL_SPEEDS", "STEER_ANGLE_SENSOR"}
    assert all(m["count"] > 0 for m in check.can)
    run_ingest([synth.log], synth.profile, tmp_path / "ds", IngestConfig(workers=1))
    frames = open_dataset(tmp_path / "ds").frames()
    with open_log(synth.log) as log:  # check's seconds count from the first front frame's log time
        start = next(iter(log.messages([CAMERA_TOPICS["front"]], decode=False))).log_time_ns
    first = frames[frames["timestamp_ns"] < start + 10 * 10**9]
    assert check.kept_frames == len(first) and check.front_frames >= len(first)
    for name in ("speed", "steering"):
        got = check.values[name]
        assert got["min"] == pytest.approx(first[name].min())
        assert got["median"] == pytest.approx(np.median(first[name]))
        assert got["max"] == pytest.approx(first[name].max())


def test_a_profile_on_the_wrong_bus_or_topic_is_one_line_per_problem(
    synth_logs: dict[str, SynthOutputs], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A profile pointing at the wrong bus dropped every frame as no_speed with no hint that
    the message never appeared on that topic (issue 36)."""
    synth = synth_logs["mcap"]
    shutil.copyfile(synth.dbc, tmp_path / synth.dbc.name)
    text = synth.profile.read_text()
    wrong_bus = tmp_path / "bus.toml"
    wrong_bus.write_text(text.replace('topic = "/can/rx"', 'topic = "/gnss/fix"', 1))
    code = main(["check", str(synth.log), "--profile", str(wrong_bus)])
    captured = capsys.readouterr()
    errors = captured.err.splitlines()
    assert code == 1 and captured.out.startswith(f"{synth.log}:")
    assert errors[0].endswith(
        "can.topic = '/gnss/fix' is a sensor_msgs/msg/NavSatFix in "
        f"{synth.log}; [can] reads can_msgs/msg/Frame or can_msgs/Frame messages"
    )
    assert any(
        "CAN message WHEEL_SPEEDS (0x0AA) never appears on /gnss/fix (ids there: none)" in e
        for e in errors
    )
    assert all(e.startswith("drivelog check: error: ") for e in errors)


def test_the_report_is_json_too(
    synth_logs: dict[str, SynthOutputs], capsys: pytest.CaptureFixture[str]
) -> None:
    synth = synth_logs["ros1"]
    assert (
        main(["check", str(synth.log), "--profile", str(synth.profile), "--json", "--seconds", "5"])
        == 0
    )
    report = json.loads(capsys.readouterr().out)
    assert report["kept_frames"] > 0 and report["problems"] == []
    assert report["values"]["speed"]["unit"] == "m/s"
