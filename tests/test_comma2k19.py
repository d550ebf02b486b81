"""A real source that is not ROS: a comma2k19 segment read as a log, and ingest without cameras
(a fixed-rate clock, no images: routes, balance and statistics, never shards)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from drivelog.dataset import open_dataset
from drivelog.errors import DrivelogError, LogError, ProfileError
from drivelog.logs import open_log
from drivelog.logs.comma2k19 import Comma2k19Log
from drivelog.profile import load_profile
from pipelines.balance import run_balance
from pipelines.export import run_export
from pipelines.ingest import IngestConfig, run_ingest
from pipelines.routes import run_routes
from pipelines.stats import run_stats
from pipelines.synth import SynthOutputs
from tests.conftest import DBC, RAV4, RAV4_SIGNALS, REPO
from tests.test_ingest import assert_commas_own_values

ONE = IngestConfig(workers=1)
PT_DBC = DBC / "toyota_nodsu_pt_generated.dbc"
RAW_CAN = RAV4 / "processed_log" / "CAN" / "raw_can"


def rav4_profile(folder: Path, head: str = "[clock]\nrate_hz = 20\n") -> Path:
    """The RAV4's powertrain bus (comma's src 0) and GNSS; no camera unless `head` has one."""
    path = folder / "rav4.toml"
    path.write_text(
        head
        + f'[can."/can/0"]\ndbc = "{PT_DBC}"\n'
        + RAV4_SIGNALS
        + '[position]\ntopic = "/gnss"\n'
    )
    return path


@pytest.mark.shared_data
def test_a_segment_reads_as_a_log_of_its_buses_and_fixes() -> None:
    src, t = np.load(RAW_CAN / "src"), np.load(RAW_CAN / "t")
    with open_log(RAV4) as log:
        assert isinstance(log, Comma2k19Log) and log.indexed  # no video here: indexed
        topics = log.topics()
        assert set(topics) == {"/can/0", "/can/1", "/can/128", "/can/129", "/gnss"}
        assert topics["/gnss"].msgtype == "sensor_msgs/msg/NavSatFix"
        messages = list(log.messages())
        times = [m.log_time_ns for m in messages]
        assert times == sorted(times) and len(messages) == len(t) + 579
        on_bus_0 = [m for m in messages if m.topic == "/can/0"]
        assert len(on_bus_0) == int((src == 0).sum())
        first = on_bus_0[0].message  # comma's |S8 strips trailing zeros: padded back
        rows = np.flatnonzero(src == 0)
        assert first.id == int(np.load(RAW_CAN / "address")[rows[0]])
        assert first.data == np.load(RAW_CAN / "data")[rows[0]].ljust(8, b"\0")
        assert len(first.data) == 8
        fix = next(m.message for m in messages if m.topic == "/gnss")
        ublox = np.load(RAV4 / "processed_log" / "GNSS" / "live_gnss_ublox" / "value")
        assert (fix.latitude, fix.longitude) == (ublox[0, 0], ublox[0, 1])
        # A time range is a slice: the same messages as the whole read, between its bounds.
        lo, hi = times[1000], times[50_000]
        ranged = [(m.topic, m.log_time_ns) for m in log.messages(start_ns=lo, end_ns=hi)]
        assert ranged == [(m.topic, m.log_time_ns) for m in messages if lo <= m.log_time_ns < hi]
        undecoded = next(log.messages(["/can/0"], decode=False))
        assert undecoded.message == np.load(RAW_CAN / "data")[rows[0]]


@pytest.mark.shared_data
def test_the_segment_ingests_without_a_camera_with_commas_own_values(tmp_path: Path) -> None:
    """No video in the segment, no camera in the profile: frames on a 20 Hz clock, each with
    comma's own speed and steering at or before it; routes, balance and stats work; export
    refuses in one line."""
    out = tmp_path / "ds"
    record = run_ingest([RAV4], rav4_profile(tmp_path), out, ONE)
    dataset = open_dataset(out)
    frames = dataset.frames()
    t = frames["timestamp_ns"].to_numpy()
    assert dataset.cameras == [] and record["cameras"] == [] and dataset.image_size is None
    assert (t % 50_000_000 == 0).all() and (np.diff(t) == 50_000_000).all()
    assert record["counts"]["front_frames"] == 1200 and len(frames) >= 1195
    assert_commas_own_values(frames)
    assert frames["lat"].dropna().between(37.0, 38.5).all() and frames["lat"].notna().mean() > 0.99
    assert not list(out.rglob("images"))  # no image file is written
    routes = run_routes(out)
    assert routes["turns"] == {"left": 0, "right": 0}  # a highway: no junction turn
    run_balance(out)
    assert "weight" in dataset.frames()
    assert run_stats(out)["counts"]["kept_frames"] == len(frames)
    with pytest.raises(DrivelogError, match=r"ingested without cameras .* no image to export"):
        run_export([out], tmp_path / "shards")
    assert not (tmp_path / "shards").exists()


@pytest.mark.shared_data
def test_check_counts_a_camera_less_profiles_clock_ticks(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from cli.main import main

    assert main(["check", str(RAV4), "--profile", str(rav4_profile(tmp_path))]) == 0
    kept = [line for line in capsys.readouterr().out.splitlines() if "kept; dropped" in line]
    assert len(kept) == 1 and " clock ticks kept" in kept[0] and "front" not in kept[0]


@pytest.mark.shared_data
def test_a_segment_with_video_gives_its_frames_at_their_frame_times(tmp_path: Path) -> None:
    """comma2k19's segments hold video.hevc beside the arrays (../shared/data's does not): its
    frames are the front camera at global_pose/frame_times, frame k at time k. Each frame of
    this stand-in has its own grey level, so a frame paired with a neighbour's time shows."""
    av = pytest.importorskip("av")
    segment = tmp_path / "segment"
    segment.mkdir()
    for part in ("processed_log", "global_pose"):
        (segment / part).symlink_to(RAV4 / part)
    count = len(np.load(RAV4 / "global_pose" / "frame_times"))
    level = lambda k: 20 + (k * 37) % 200  # noqa: E731  neighbours differ by 37 or more
    with av.open(str(segment / "video.hevc"), "w", format="hevc") as video:
        stream = video.add_stream("libx265", rate=20)
        stream.width, stream.height, stream.pix_fmt = 64, 48, "yuv420p"
        stream.options = {"preset": "ultrafast", "x265-params": "log-level=error"}
        for k in range(count):
            grey = np.full((48, 64, 3), level(k), np.uint8)
            for packet in stream.encode(av.VideoFrame.from_ndarray(grey, format="rgb24")):
                video.mux(packet)
        for packet in stream.encode():
            video.mux(packet)
    with open_log(segment) as log:
        assert log.topics()["/camera/front"].msgtype == "sensor_msgs/msg/Image"
        assert not log.indexed  # the video is read in one pass
    head = '[cameras]\nfront = "/camera/front"\n[images]\nwidth = 64\nheight = 48\n'
    run_ingest([segment], rav4_profile(tmp_path, head), tmp_path / "ds", ONE)
    dataset = open_dataset(tmp_path / "ds")
    frames = dataset.frames()
    frame_t = np.round(np.load(RAV4 / "global_pose" / "frame_times") * 1e9).astype(np.int64)
    index = np.searchsorted(frame_t, frames["timestamp_ns"].to_numpy())
    assert (frame_t[index] == frames["timestamp_ns"].to_numpy()).all() and len(frames) >= 1195
    greys = [
        dataset.image("front", int(e), int(f)).mean()
        for e, f in zip(frames.episode, frames.frame, strict=True)
    ]
    assert np.abs(np.asarray(greys) - level(index)).max() < 5
    assert_commas_own_values(frames)


@pytest.mark.shared_data
def test_a_video_shorter_than_its_frame_times_is_damage_said(tmp_path: Path) -> None:
    segment = tmp_path / "segment"
    segment.mkdir()
    for part in ("processed_log", "global_pose"):
        (segment / part).symlink_to(RAV4 / part)
    (segment / "video.hevc").write_bytes(b"\0" * 1000)  # not a video at all
    pytest.importorskip("av")
    with open_log(segment) as log:
        frames = list(log.messages(["/camera/front"]))
        assert frames == [] and "video.hevc" in str(log.damage)


def test_a_broken_segment_is_one_clear_error(tmp_path: Path) -> None:
    segment = tmp_path / "segment"
    (segment / "processed_log" / "CAN" / "raw_can").mkdir(parents=True)
    for name, values in (("t", np.zeros(3)), ("address", np.zeros(3)), ("src", np.zeros(2))):
        np.save(segment / "processed_log" / "CAN" / "raw_can" / name, values)
        (segment / "processed_log" / "CAN" / "raw_can" / f"{name}.npy").rename(
            segment / "processed_log" / "CAN" / "raw_can" / name
        )
    with pytest.raises(LogError, match=r"segment: a comma2k19 array does not load: .*data"):
        open_log(segment)
    (segment / "processed_log" / "CAN" / "raw_can" / "data").write_bytes(b"garbage")
    with pytest.raises(LogError, match="a comma2k19 array does not load"):
        open_log(segment)
    np.save(segment / "d.npy", np.array([b"ab"] * 3, "S8"))
    (segment / "d.npy").rename(segment / "processed_log" / "CAN" / "raw_can" / "data")
    with pytest.raises(LogError, match="t, address, src and data differ in length"):
        open_log(segment)


def test_a_profile_without_cameras_names_its_clock(tmp_path: Path) -> None:
    signals = '[signals.speed]\ntopic = "/s"\nfield = "data"\n'
    signals += '[signals.steering]\ntopic = "/s"\nfield = "data"\n'
    path = tmp_path / "p.toml"
    for text, error in (
        ("", r"missing table \[cameras\] .* or, for a log without cameras .* \[clock\] rate_hz"),
        ('[cameras]\nfront = "/f"\n[clock]\nrate_hz = 10\n', "front camera is its clock"),
        ('[cameras]\nleft = "/l"\n', "cameras.front is required: it is the frames' clock"),
        ('[clock]\nrate_hz = 10\n[labels]\ndepth = "/d"\n', "cameras.front is required"),
        ("[clock]\nrate_hz = 0\n", r"rate_hz"),
    ):
        path.write_text(text + signals)
        with pytest.raises(ProfileError, match=error):
            load_profile(path)
    path.write_text("[clock]\nrate_hz = 10\n" + signals)
    profile = load_profile(path)
    assert profile.cameras.front is None and profile.clock_topic == "/s"


def camera_less(synth: SynthOutputs, folder: Path, rate_hz: float) -> Path:
    """The synth drive's profile without its cameras: frames at `rate_hz` instead."""
    text = synth.profile.read_text()
    text = re.sub(r"\[cameras\]\n(.+\n)+", "", text).replace(
        "[clock]\n", f"[clock]\nrate_hz = {rate_hz}\n"
    )
    text = text.replace('dbc = "drivelog-synth.dbc"', f'dbc = "{synth.dbc}"')
    path = folder / "blind.toml"
    path.write_text(text)
    return path


def test_frames_without_cameras_carry_the_latest_value_at_or_before_them(
    synth_logs: dict[str, SynthOutputs], tmp_path: Path
) -> None:
    """On a 15 Hz clock: frames on multiples of the period, the same whether the log is read
    in one unit or in many across workers, each with the latest CAN value at or before it."""
    synth = synth_logs["mcap"]
    profile = camera_less(synth, tmp_path, 15)
    run_ingest([synth.log], profile, tmp_path / "one", IngestConfig(workers=1, unit_s=3600))
    run_ingest([synth.log], profile, tmp_path / "many", IngestConfig(workers=2, unit_s=5.0))
    one, many = open_dataset(tmp_path / "one"), open_dataset(tmp_path / "many")
    frames = one.frames()
    columns = [c for c in frames.columns if c not in ("unit", "image_row")]
    assert frames[columns].equals(many.frames()[columns])
    t = frames["timestamp_ns"].to_numpy()
    period = round(1e9 / 15)
    assert (t % period == 0).all() and (np.diff(t) == period).all()
    assert len(frames) >= 0.5 * 60 * 15 - 2  # half a minute of drive
    samples = one.signal_samples(str(frames["log"].iloc[0]))
    for name in ("speed", "steering", "yaw_rate"):
        times, values = samples[name]
        latest = np.searchsorted(times, t, side="right") - 1
        np.testing.assert_array_equal(frames[name].to_numpy(), values[latest])


@pytest.mark.shared_data
def test_the_tutorial_shows_a_comma2k19_segment_as_written(tmp_path: Path) -> None:
    """docs/tutorial.md's comma2k19 step: its profile and commands, on ../shared/data's
    segment (the only change: where the segment and the DBC lie)."""
    step = (REPO / "docs" / "tutorial.md").read_text().split("## 15.")[1].split("\n## ")[0]
    profile = re.search(r"```toml\n(.*?)```", step, re.S)
    assert profile is not None
    (tmp_path / "rav4.toml").write_text(
        profile.group(1).replace('"toyota_nodsu_pt_generated.dbc"', f'"{PT_DBC}"')
    )
    from cli.main import main

    for block in re.findall(r"```sh\n(.*?)```", step, re.S):
        for line in block.replace("\\\n", " ").splitlines():
            line = line.split("  #")[0].strip()
            if not line.startswith("drivelog "):
                continue
            args = line.split()[1:]
            args = [str(RAV4) if a.endswith("/40") else a for a in args]
            args = [str(tmp_path / a) if a in ("rav4.toml", "rav4", "shards") else a for a in args]
            code = main(args)
            assert code == (1 if args[0] == "export" else 0), line
