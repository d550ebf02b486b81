"""`drivelog synth`: logs other tools read back at the stated rates, seeded to the byte."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np
import pytest

from drivelog.can import CanFrames, decode_signals, load_dbc
from drivelog.config import SynthConfig
from drivelog.info import summarize_log
from drivelog.profile import load_profile
from drivelog.routes import LEFT, RIGHT, STRAIGHT
from drivelog.synth.log import CAMERA_TOPICS, CAN_TOPIC, GNSS_TOPIC, SyntheticDrive
from pipelines.synth import SynthOutputs, run_synth
from tests.conftest import SMALL, read_with_mcap, stamp

FRONT = CAMERA_TOPICS["front"]


def read_with_rosbags(path: Path, ros1: bool) -> list[tuple[str, object]]:
    from rosbags.rosbag1 import Reader as Reader1
    from rosbags.rosbag2 import Reader as Reader2

    from drivelog.logs.write import typestore_for

    store = typestore_for("ros1" if ros1 else "ros2")
    out = []
    with Reader1(path) if ros1 else Reader2(path) as reader:
        for conn, _, raw in reader.messages():
            decode = store.deserialize_ros1 if ros1 else store.deserialize_cdr
            out.append((conn.topic, decode(raw, conn.msgtype)))
    return out


def read_back(outputs: SynthOutputs, fmt: str) -> list[tuple[str, object]]:
    if fmt == "mcap":
        return read_with_mcap(outputs.log)
    return read_with_rosbags(outputs.log, ros1=fmt == "ros1")


def rate_hz(stamps: list[int]) -> float:
    s = np.sort(np.asarray(stamps))
    return (len(s) - 1) / ((s[-1] - s[0]) / 1e9)


@pytest.mark.parametrize("fmt", ["mcap", "ros1", "ros2"])
def test_other_readers_see_the_stated_rates(synth_logs: dict, fmt: str) -> None:
    by_topic: dict[str, list[object]] = defaultdict(list)
    for topic, msg in read_back(synth_logs[fmt], fmt):
        by_topic[topic].append(msg)
    assert set(by_topic) == {*CAMERA_TOPICS.values(), CAN_TOPIC, GNSS_TOPIC}
    front = [stamp(m) for m in by_topic[FRONT]]
    assert rate_hz(front) == pytest.approx(15.0, rel=0.01)
    assert np.median(np.diff(front)) / 1e9 == pytest.approx(1 / 15, rel=0.01)
    per_id: dict[int, list[int]] = defaultdict(list)
    for m in by_topic[CAN_TOPIC]:
        per_id[int(m.id)].append(stamp(m))  # type: ignore[attr-defined]
    assert len(per_id) == 5
    for stamps in per_id.values():
        assert rate_hz(stamps) == pytest.approx(100.0, rel=0.005)
    assert rate_hz([stamp(m) for m in by_topic[GNSS_TOPIC]]) == pytest.approx(10.0, rel=0.01)


@pytest.mark.parametrize("fmt", ["mcap", "ros1", "ros2"])
def test_info_reports_the_same_rates(synth_logs: dict, fmt: str) -> None:
    summary = summarize_log(synth_logs[fmt].log)
    topics = {t.topic: t for t in summary.topics}
    assert topics[FRONT].rate_hz == pytest.approx(15.0, rel=0.01)
    assert len(summary.can_ids) == 5
    assert all(t.rate_hz == pytest.approx(100.0, rel=0.005) for t in summary.can_ids)
    assert summary.duration_s == pytest.approx(SMALL.minutes * 60, abs=0.1)


def test_the_same_seed_gives_the_same_bytes(tmp_path: Path) -> None:
    cfg = SynthConfig(minutes=0.1, seed=3, camera_size=(32, 18))
    for fmt, name in (("mcap", "a.mcap"), ("ros1", "a.bag")):
        one = run_synth(tmp_path / "one" / name, fmt, cfg)
        two = run_synth(tmp_path / "two" / name, fmt, cfg)
        assert one.log.read_bytes() == two.log.read_bytes()
        assert one.truth.read_bytes() == two.truth.read_bytes()
    other = run_synth(
        tmp_path / "three" / "a.mcap", "mcap", SynthConfig(**{**cfg.__dict__, "seed": 4})
    )
    assert other.log.read_bytes() != (tmp_path / "one" / "a.mcap").read_bytes()


def test_the_ros2_bag_is_seeded_to_the_byte_too(tmp_path: Path) -> None:
    cfg = SynthConfig(minutes=0.05, seed=3, camera_size=(32, 18))
    one = run_synth(tmp_path / "one" / "bag", "ros2", cfg)
    two = run_synth(tmp_path / "two" / "bag", "ros2", cfg)
    files = sorted(p.name for p in one.log.iterdir())
    # Named after the bag, not after the temporary name it was written under (which holds the
    # process id, so two runs in two processes would differ).
    assert files == ["bag.db3", "metadata.yaml"]
    assert ".partial-" not in (one.log / "metadata.yaml").read_text()
    assert files == sorted(p.name for p in two.log.iterdir())
    for name in files:
        assert (one.log / name).read_bytes() == (two.log / name).read_bytes(), name


def test_ground_truth_has_one_row_per_front_frame(synth_logs: dict) -> None:
    outputs = synth_logs["mcap"]
    truth = json.loads(outputs.truth.read_text())
    fronts = [stamp(m) for t, m in read_with_mcap(outputs.log) if t == FRONT]
    assert truth["frames"]["timestamp_ns"] == fronts
    command = np.asarray(truth["frames"]["command"])
    manoeuvre = np.asarray(truth["frames"]["manoeuvre"])
    assert set(command) <= {STRAIGHT, LEFT, RIGHT}
    assert ((command == STRAIGHT) == (manoeuvre == -1)).all()
    for turn in truth["turns"]:
        rows = manoeuvre == turn["id"]
        assert (command[rows] == turn["command"]).all()


def test_profile_beside_the_log_reads_it(synth_logs: dict) -> None:
    outputs = synth_logs["ros1"]
    profile = load_profile(outputs.profile)
    summary = summarize_log(outputs.log)
    profile.check_topics([t.topic for t in summary.topics], outputs.log.name)
    (bus,) = profile.can
    db = load_dbc(bus.dbc_path(profile.path))
    messages = read_with_rosbags(outputs.log, ros1=True)
    can = [m for t, m in messages if t == CAN_TOPIC]
    frames = CanFrames.from_arrays(
        [stamp(m) for m in can],
        [m.id for m in can],
        np.stack([m.data for m in can]),  # type: ignore[attr-defined]
    )
    signal = profile.signals["speed"]
    _, values = decode_signals(db, frames, str(signal.can_message), signal.can_signals)
    speed = signal.convert(np.mean(list(values.values()), axis=0))
    assert speed.min() >= 0.0 and 2.0 < speed.mean() < 13.0
    steer_cfg = profile.signals["steering"]
    _, values = decode_signals(db, frames, str(steer_cfg.can_message), steer_cfg.can_signals)
    steering = steer_cfg.convert(np.sum(list(values.values()), axis=0))
    assert np.abs(steering).max() <= 1.0


def test_images_are_jpegs_of_the_asked_size(synth_logs: dict) -> None:
    for topic, msg in read_with_mcap(synth_logs["mcap"].log)[:400]:
        if topic in CAMERA_TOPICS.values():
            image = cv2.imdecode(np.frombuffer(msg.data, np.uint8), cv2.IMREAD_COLOR)  # type: ignore[attr-defined]
            assert image.shape == (SMALL.camera_size[1], SMALL.camera_size[0], 3)


def test_side_cameras_lie_within_three_ms_of_the_front(synth_logs: dict) -> None:
    messages = read_with_mcap(synth_logs["mcap"].log)
    front = np.array([stamp(m) for t, m in messages if t == FRONT])
    for side in ("left", "right"):
        stamps = np.array([stamp(m) for t, m in messages if t == CAMERA_TOPICS[side]])
        nearest = np.abs(stamps[:, None] - front[None, :]).min(axis=1)
        share_close = (nearest <= 3_000_000).mean()
        assert share_close > 0.98  # the rest pair with a dropped front frame


@pytest.fixture(scope="module")
def long_drive() -> SyntheticDrive:
    return SyntheticDrive(SynthConfig(minutes=6, seed=11, camera_size=(32, 18)))


def test_the_drive_has_turns_both_ways_and_straight_crossings(long_drive: SyntheticDrive) -> None:
    truth = long_drive.ground_truth()
    directions = {t["direction"] for t in truth["turns"]}
    assert directions == {"left", "right"}
    assert len(truth["crossings"]) >= 3


def test_the_drive_starts_from_standstill_and_stops_and_starts_again(
    long_drive: SyntheticDrive,
) -> None:
    speed = long_drive.trace.speed
    assert speed[0] < 0.01  # one 10 ms step after rest
    stopped = speed < 0.05
    restarts = np.flatnonzero(stopped[:-1] & ~stopped[1:])
    assert len(restarts) >= 3


def test_the_drive_follows_and_stops_behind_a_lead_car(long_drive: SyntheticDrive) -> None:
    trace = long_drive.trace
    with_lead = np.isfinite(trace.lead_s)
    assert with_lead.mean() > 0.05
    gap = trace.lead_s - trace.s - 4.5
    assert np.nanmin(gap[with_lead]) > 0.5  # never drives into it
    assert ((trace.speed < 0.05) & with_lead & (gap < 12)).any()


def test_the_car_keeps_its_lane_with_human_weave(long_drive: SyntheticDrive) -> None:
    route, trace = long_drive.route, long_drive.trace
    i = route.index_at(trace.s)
    offset = np.hypot(trace.x - route.x[i], trace.y - route.y[i])
    assert 0.05 < offset.mean() < 0.5 and offset.max() < 1.5


def test_some_streets_bend_gently_between_junctions(long_drive: SyntheticDrive) -> None:
    route = long_drive.route
    straight_legs = np.ones(len(route.s), dtype=bool)
    for j in route.junctions:
        straight_legs[(route.s > j.s_start - 20) & (route.s < j.s_end + 20)] = False
    wander = np.degrees(np.abs(route.heading - np.round(route.heading / (np.pi / 2)) * np.pi / 2))
    assert 4.0 < wander[straight_legs].max() < 20.0


@pytest.mark.parametrize("fmt", ["mcap", "ros2"])
def test_cameras_rendered_in_worker_processes_give_the_same_bytes(tmp_path: Path, fmt: str) -> None:
    """`drivelog synth --workers`: chunks of front frames rendered apart, the flow label of a
    chunk's first frame from the frame before it, and given back in order."""
    cfg = SynthConfig(minutes=0.3, seed=9, camera_size=(48, 27), labels=True)
    name = "d.mcap" if fmt == "mcap" else "d"
    made = {n: run_synth(tmp_path / str(n) / name, fmt, cfg, workers=n) for n in (1, 3)}
    assert made[1].messages == made[3].messages
    one, three = (sorted(p for p in (tmp_path / str(n)).rglob("*") if p.is_file()) for n in (1, 3))
    assert [p.relative_to(tmp_path / "1") for p in one] == [
        p.relative_to(tmp_path / "3") for p in three
    ]
    for a, b in zip(one, three, strict=True):
        assert a.read_bytes() == b.read_bytes(), a.name
