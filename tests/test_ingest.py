"""`drivelog ingest`: the paper's front-clock synchronisation, checked frame by frame."""

from __future__ import annotations

import itertools
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pandas as pd
import pytest

from drivelog import atomic
from drivelog.dataset import open_dataset
from drivelog.errors import DrivelogError, ProfileError
from drivelog.info import summarize_log
from drivelog.ingest import plan_units, profile_and_dbc
from drivelog.logs.write import RosLogWriter
from drivelog.profile import load_profile
from drivelog.synth.log import CAMERA_TOPICS, CAN_TOPIC
from pipelines.check import run_check
from pipelines.ingest import IngestConfig, _plan_log, log_key, run_ingest
from pipelines.synth import SynthOutputs
from tests.conftest import DBC, RAV4, RAV4_SIGNALS, REPO, pack_rav4, read_with_mcap, stamp

ONE = IngestConfig(workers=1)


@pytest.fixture(scope="module")
def ingested(synth_logs: dict[str, SynthOutputs], tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("dataset") / "ds"
    run_ingest([synth_logs["mcap"].log], synth_logs["mcap"].profile, out, ONE)
    return out


def can_series(log: Path, dbc_path: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Speed and steering from every CAN frame, decoded frame by frame by cantools itself."""
    import cantools

    db = cantools.database.load_file(str(dbc_path))
    speed_t, speed, steer_t, steer = [], [], [], []
    for topic, msg in read_with_mcap(log):
        if topic != CAN_TOPIC:
            continue
        if msg.id == 0xAA:  # type: ignore[attr-defined]
            v = db.decode_message(0xAA, bytes(msg.data))  # type: ignore[attr-defined]
            speed_t.append(stamp(msg))
            speed.append(np.mean([v[f"WHEEL_SPEED_{w}"] for w in ("FL", "FR", "RL", "RR")]) / 3.6)
        elif msg.id == 0x25:  # type: ignore[attr-defined]
            v = db.decode_message(0x25, bytes(msg.data))  # type: ignore[attr-defined]
            steer_t.append(stamp(msg))
            steer.append((v["STEER_ANGLE"] + v["STEER_FRACTION"]) / 450.0)
    return {
        "speed": (np.asarray(speed_t), np.asarray(speed)),
        "steering": (np.asarray(steer_t), np.asarray(steer)),
    }


def test_a_span_is_cut_into_equal_units_none_longer_than_asked() -> None:
    """No sliver of a last unit: 40 s and one nanosecond in 20 s units were three units, the
    third a nanosecond long and a worker's task of its own; now three equal ones. Every
    nanosecond of the span lies in exactly one unit."""
    units = plan_units((0, 40 * 10**9), 20 * 10**9)
    assert len(units) == 3 and units[0].start_ns == -units[-1].end_ns  # the ends are open
    assert all(a.end_ns == b.start_ns for a, b in itertools.pairwise(units))
    edges = [0, *(u.end_ns for u in units[:-1]), 40 * 10**9 + 1]
    lengths = [b - a for a, b in itertools.pairwise(edges)]
    assert max(lengths) - min(lengths) <= 1 and max(lengths) <= 20 * 10**9
    assert len(plan_units((0, 40 * 10**9 - 1), 20 * 10**9)) == 2


def test_a_short_log_is_two_units_per_worker(synth_logs: dict[str, SynthOutputs]) -> None:
    """So that both workers work to the end: a log shorter than 2 x workers units of 20 s is
    cut into exactly 2 x workers equal units (not one more of a nanosecond)."""
    drive = synth_logs["mcap"]
    resolved, _ = profile_and_dbc(str(drive.profile))
    for workers in (1, 2, 3):
        planned = _plan_log(drive.log, resolved, 20 * 10**9, workers)
        assert len(planned.units) == (2 * workers if workers > 1 else 2), workers


def test_each_frame_carries_the_last_can_value_at_or_before_it(
    ingested: Path, synth_logs: dict[str, SynthOutputs]
) -> None:
    frames = open_dataset(ingested).frames()
    series = can_series(synth_logs["mcap"].log, synth_logs["mcap"].dbc)
    t = frames["timestamp_ns"].to_numpy()
    for name, (sample_t, values) in series.items():
        order = np.argsort(sample_t, kind="stable")
        sample_t, values = sample_t[order], values[order]
        latest = np.searchsorted(sample_t, t, side="right") - 1
        assert (latest >= 0).all()
        assert (sample_t[latest] <= t).all()
        np.testing.assert_allclose(frames[name].to_numpy(), values[latest], rtol=0, atol=1e-12)
        # The next sample is later than the frame: had it been used, values would differ.
        later = np.minimum(latest + 1, len(values) - 1)
        changed = values[later] != values[latest]
        assert changed.any()
        assert not np.allclose(frames[name].to_numpy()[changed], values[later][changed])


def test_side_images_are_the_side_frames_within_tolerance(
    ingested: Path, synth_logs: dict[str, SynthOutputs]
) -> None:
    messages = read_with_mcap(synth_logs["mcap"].log)
    dataset = open_dataset(ingested)
    frames = dataset.frames()
    for role in ("left", "right"):
        side = [(stamp(m), bytes(m.data)) for t, m in messages if t == CAMERA_TOPICS[role]]  # type: ignore[attr-defined]
        side_t = np.asarray([s[0] for s in side])
        for _, row in frames.iloc[::37].iterrows():
            nearest = int(np.argmin(np.abs(side_t - row["timestamp_ns"])))
            assert abs(side_t[nearest] - row["timestamp_ns"]) <= 5_000_000
            stored = dataset.image_bytes(role, int(row["episode"]), int(row["frame"]))
            assert stored == side[nearest][1]  # same size as the profile's: passed through


def test_drop_counts_add_up_to_the_front_frames(
    ingested: Path, synth_logs: dict[str, SynthOutputs]
) -> None:
    record = json.loads((ingested / "dataset.json").read_text())
    fronts = sum(
        1 for t, _ in read_with_mcap(synth_logs["mcap"].log) if t == CAMERA_TOPICS["front"]
    )
    counts = record["counts"]
    assert counts["front_frames"] == fronts
    assert counts["kept_frames"] + sum(counts["dropped"].values()) == fronts
    assert counts["kept_frames"] == len(open_dataset(ingested).frames())


def test_frames_are_numbered_within_episodes_in_time_order(ingested: Path) -> None:
    frames = open_dataset(ingested).frames()
    for _, episode in frames.groupby("episode"):
        assert episode["frame"].tolist() == list(range(len(episode)))
        assert episode["timestamp_ns"].is_monotonic_increasing
    assert {"lat", "lon", "throttle", "brake", "yaw_rate"} <= set(frames.columns)
    assert frames["lat"].notna().mean() > 0.95


def test_the_dataset_reads_with_pyarrow_polars_and_duckdb(ingested: Path) -> None:
    import duckdb
    import polars as pl
    import pyarrow.parquet as pq

    ours = open_dataset(ingested).frames()
    arrow = pq.read_table(ingested / "frames.parquet").to_pandas()
    polars = pl.read_parquet(ingested / "frames.parquet").to_pandas()
    duck = duckdb.sql(f"select * from '{ingested / 'frames.parquet'}'").df()
    for other in (arrow, polars, duck):
        pd.testing.assert_frame_equal(
            ours.reset_index(drop=True), other.reset_index(drop=True), check_dtype=False
        )
    images = next((ingested / "logs").glob("*/images/00000.parquet"))
    table = pq.read_table(images)
    assert table.schema.field("front").type in ("binary", "large_binary") or "binary" in str(
        table.schema.field("front").type
    )
    first = table.column("front")[0].as_py()
    assert cv2.imdecode(np.frombuffer(first, np.uint8), cv2.IMREAD_COLOR) is not None


def test_an_image_comes_back_as_rgb_of_the_profile_size(ingested: Path) -> None:
    image = open_dataset(ingested).image("front", 0, 5)
    assert image.shape == (36, 64, 3) and image.dtype == np.uint8


def test_two_workers_give_the_same_dataset_as_one(
    ingested: Path, synth_logs: dict[str, SynthOutputs], tmp_path: Path
) -> None:
    run_ingest(
        [synth_logs["mcap"].log],
        synth_logs["mcap"].profile,
        tmp_path / "ds",
        IngestConfig(workers=2, unit_s=5.0),
    )
    pd.testing.assert_frame_equal(
        open_dataset(tmp_path / "ds").frames().drop(columns=["unit", "image_row"]),
        open_dataset(ingested).frames().drop(columns=["unit", "image_row"]),
    )
    # Each raw signal sample lies in exactly one unit: 5 s units keep the same samples.
    cut, whole = open_dataset(tmp_path / "ds"), open_dataset(ingested)
    (key,) = whole.record["logs"]
    assert cut.record["logs"][key]["units"] > whole.record["logs"][key]["units"]
    for name, (t, v) in whole.signal_samples(key).items():
        assert np.array_equal(cut.signal_samples(key)[name][0], t)
        assert np.array_equal(cut.signal_samples(key)[name][1], v)


def test_raw_signal_samples_are_kept_at_their_own_rate(ingested: Path) -> None:
    """Every 100 Hz sample of each signal, in time order, once; a frame's value is the latest
    of them at or before its time."""
    dataset = open_dataset(ingested)
    frames = dataset.frames()
    (key,) = dataset.record["logs"]
    samples = dataset.signal_samples(key)
    assert set(samples) == {"speed", "steering", "throttle", "brake", "yaw_rate"}
    for name, (t, v) in samples.items():
        assert (np.diff(t) > 0).all()
        assert np.median(np.diff(t)) == pytest.approx(10e6, rel=0.01)  # 100 Hz
        latest = np.searchsorted(t, frames["timestamp_ns"].to_numpy(), side="right") - 1
        assert np.array_equal(v[latest], frames[name].to_numpy()), name


@pytest.mark.parametrize("fmt", ["ros1", "ros2"])
def test_ros_bags_ingest_like_the_mcap(
    fmt: str, ingested: Path, synth_logs: dict[str, SynthOutputs], tmp_path: Path
) -> None:
    run_ingest([synth_logs[fmt].log], synth_logs[fmt].profile, tmp_path / "ds", ONE)
    ours = open_dataset(tmp_path / "ds").frames().drop(columns=["log"])
    mcap = open_dataset(ingested).frames().drop(columns=["log"])
    pd.testing.assert_frame_equal(ours, mcap)


def test_a_rerun_skips_logs_that_are_unchanged(
    synth_logs: dict[str, SynthOutputs], tmp_path: Path
) -> None:
    out = tmp_path / "ds"
    run_ingest([synth_logs["mcap"].log], synth_logs["mcap"].profile, out, ONE)
    images = sorted(out.rglob("images/*.parquet"))
    mtimes = [p.stat().st_mtime_ns for p in images]
    time.sleep(0.01)
    run_ingest([synth_logs["mcap"].log], synth_logs["mcap"].profile, out, ONE)
    assert [p.stat().st_mtime_ns for p in images] == mtimes
    run_ingest(
        [synth_logs["mcap"].log],
        synth_logs["mcap"].profile,
        out,
        IngestConfig(workers=1, force=True),
    )
    assert [p.stat().st_mtime_ns for p in images] != mtimes


def test_a_changed_profile_redoes_the_log(
    synth_logs: dict[str, SynthOutputs], tmp_path: Path
) -> None:
    out = tmp_path / "ds"
    run_ingest([synth_logs["mcap"].log], synth_logs["mcap"].profile, out, ONE)
    before = open_dataset(out).image_bytes("front", 0, 3)
    profile = tmp_path / "p.toml"
    text = synth_logs["mcap"].profile.read_text().replace("width = 64", "width = 32")
    text = text.replace("height = 36", "height = 18")
    profile.write_text(
        text.replace('dbc = "drivelog-synth.dbc"', f'dbc = "{synth_logs["mcap"].dbc}"')
    )
    record = run_ingest([synth_logs["mcap"].log], profile, out, ONE)
    assert record["config"]["profile"]["images"]["width"] == 32
    assert open_dataset(out).image_bytes("front", 0, 3) != before
    assert open_dataset(out).image("front", 0, 3).shape == (18, 32, 3)


def _ingest_until_images(
    drive: SynthOutputs, out: Path, workers: int, unit_s: float, images: int
) -> subprocess.Popen[bytes]:
    """Start an ingest of `drive` in another process; return once it wrote `images` files."""
    script = (
        "from pathlib import Path; from pipelines.ingest import IngestConfig, run_ingest; "
        f"run_ingest([Path({str(drive.log)!r})], Path({str(drive.profile)!r}), "
        f"Path({str(out)!r}), IngestConfig(workers={workers}, unit_s={unit_s}))"
    )
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=REPO)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and len(list(out.rglob("images/*.parquet"))) < images:
        time.sleep(0.005)
    return proc


def test_a_run_killed_halfway_finishes_with_no_duplicate(
    synth_logs: dict[str, SynthOutputs], ingested: Path, tmp_path: Path
) -> None:
    out = tmp_path / "ds"
    log, profile = synth_logs["mcap"].log, synth_logs["mcap"].profile
    proc = _ingest_until_images(synth_logs["mcap"], out, workers=1, unit_s=2.0, images=2)
    proc.kill()
    proc.wait()
    assert not (out / "dataset.json").exists()
    run_ingest([log], profile, out, IngestConfig(workers=1, unit_s=2.0))
    frames = open_dataset(out).frames()
    assert frames["timestamp_ns"].is_unique
    pd.testing.assert_frame_equal(
        frames.drop(columns=["unit", "image_row"]),
        open_dataset(ingested).frames().drop(columns=["unit", "image_row"]),
    )
    assert not [p for p in out.rglob("*") if ".partial-" in p.name]


def test_a_truncated_log_is_ingested_up_to_the_damage(
    synth_logs: dict[str, SynthOutputs], tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    data = synth_logs["mcap"].log.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    record = run_ingest([cut], synth_logs["mcap"].profile, tmp_path / "ds", ONE)
    (log_record,) = record["logs"].values()
    assert "salvaged" in log_record["damage"]
    assert 0 < record["counts"]["kept_frames"] < 448 * 0.7
    assert any("salvaged" in r.message for r in caplog.records)


def test_a_profile_topic_missing_from_the_log_fails_listing_its_topics(
    synth_logs: dict[str, SynthOutputs], tmp_path: Path
) -> None:
    profile = tmp_path / "p.toml"
    text = synth_logs["mcap"].profile.read_text().replace("/gnss/fix", "/gps/fix")
    profile.write_text(
        text.replace('dbc = "drivelog-synth.dbc"', f'dbc = "{synth_logs["mcap"].dbc}"')
    )
    with pytest.raises(
        ProfileError,
        match=r"position\.topic = '/gps/fix' is not in .*drive\.mcap; "
        r"its topics are: /camera/front/image/compressed, .*/gnss/fix",
    ):
        run_ingest([synth_logs["mcap"].log], profile, tmp_path / "ds", ONE)


def test_out_of_order_messages_are_put_back_in_order(tmp_path: Path) -> None:
    log = tmp_path / "shuffled.mcap"
    db_path = REPO / "drivelog" / "data" / "drivelog-synth.dbc"
    from drivelog.can import encode_signals, load_dbc

    db = load_dbc(db_path)
    rng = np.random.default_rng(0)
    steer = np.arange(300) * 1.5  # a new value every 10 ms
    payload = encode_signals(db, "STEER_ANGLE_SENSOR", {"STEER_ANGLE": steer})
    wheels = encode_signals(
        db,
        "WHEEL_SPEEDS",
        {f"WHEEL_SPEED_{w}": np.full(300, 36.0) for w in ("FL", "FR", "RL", "RR")},
    )
    events = []
    for k in range(300):
        t = 10**9 + k * 10_000_000
        # Frames arrive up to 40 ms late, so log order differs from stamp order.
        events.append(
            (t + int(rng.integers(0, 40_000_000)), CAN_TOPIC, ("can", t, 0x25, payload[k]))
        )
        events.append((t + 1000, CAN_TOPIC, ("can", t, 0xAA, wheels[k])))
    for k in range(40):
        t = 10**9 + 50_000_000 + k * 66_666_667
        events.append((t + 20_000_000, "/front", ("img", t)))
    events.sort(key=lambda e: e[0])
    jpeg = cv2.imencode(".jpg", np.zeros((36, 64, 3), np.uint8))[1].tobytes()
    with RosLogWriter(log, "mcap") as writer:
        writer.add_topic(CAN_TOPIC, "can_msgs/msg/Frame")
        writer.add_topic("/front", "sensor_msgs/msg/CompressedImage")
        for log_time, topic, item in events:
            if item[0] == "can":
                msg = writer.messages.can_frame(item[1], "can0", item[2], item[3])
            else:
                msg = writer.messages.compressed_image(item[1], "front", "jpeg", jpeg)
            writer.write(topic, log_time, msg)
    profile = tmp_path / "p.toml"
    profile.write_text(
        f'[images]\nwidth = 64\nheight = 36\n[cameras]\nfront = "/front"\n'
        f'[can]\ntopic = "{CAN_TOPIC}"\ndbc = "{db_path}"\n'
        '[signals.speed]\ncan_message = "WHEEL_SPEEDS"\ncan_signals = ["WHEEL_SPEED_FL"]\n'
        '[signals.steering]\ncan_message = "STEER_ANGLE_SENSOR"\ncan_signals = ["STEER_ANGLE"]\n'
    )
    run_ingest([log], profile, tmp_path / "ds", ONE)
    frames = open_dataset(tmp_path / "ds").frames()
    t = frames["timestamp_ns"].to_numpy()
    expected = steer[(t - 10**9) // 10_000_000]
    np.testing.assert_allclose(frames["steering"].to_numpy(), expected)
    assert len(frames) == 40


def assert_commas_own_values(frames: pd.DataFrame) -> None:
    """Each frame's speed and steering are comma's own latest `speed` and `steering_angle`."""
    t = frames["timestamp_ns"].to_numpy()
    processed = RAV4 / "processed_log" / "CAN"
    for name, column, tolerance in (("steering_angle", "steering", 0.0), ("speed", "speed", 1e-9)):
        sample_t = np.round(np.load(processed / name / "t") * 1e9).astype(np.int64)
        values = np.load(processed / name / "value").ravel()
        latest = np.searchsorted(sample_t, t, side="right") - 1
        np.testing.assert_allclose(
            frames[column].to_numpy(), values[latest], rtol=0, atol=tolerance
        )


#: A stand-in for the RAV4's radar bus DBC (not in ../shared/data): one of its track messages.
RADAR_DBC = """VERSION ""
NS_ :
BS_:
BU_: RADAR
BO_ 528 TRACK_A_0: 8 RADAR
 SG_ LONG_DIST : 7|11@0+ (0.04,0) [0|327.6] "m" XXX
"""


@pytest.fixture(scope="module")
def two_buses(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The RAV4 segment with its powertrain bus (0) and radar bus (1) on topics of their own."""
    root = tmp_path_factory.mktemp("buses")
    pack_rav4(root / "rav4.mcap", {0: "/can/pt", 1: "/can/radar"})
    (root / "radar.dbc").write_text(RADAR_DBC)
    return root


def two_bus_profile(root: Path, radar_dbc: str, extra: str = "") -> Path:
    profile = root / "buses.toml"
    profile.write_text(
        '[images]\nwidth = 80\nheight = 60\n[cameras]\nfront = "/camera"\n'
        f'[can."/can/pt"]\ndbc = "{DBC / "toyota_nodsu_pt_generated.dbc"}"\n'
        f'[can."/can/radar"]\ndbc = "{radar_dbc}"\n' + RAV4_SIGNALS + extra
    )
    return profile


@pytest.mark.shared_data
def test_each_can_topic_is_decoded_with_its_own_dbc(two_buses: Path, tmp_path: Path) -> None:
    """Before, one DBC named every CAN topic's ids: the radar bus's 0x226 was the powertrain's
    BRAKE_MODULE. Now each topic has its own, and each signal is read from the bus whose DBC
    has its message."""
    profile = two_bus_profile(two_buses, "radar.dbc")
    loaded, dbcs = profile_and_dbc(profile)
    assert {s.can_topic for s in loaded.signals.values()} == {"/can/pt"}
    labels = {s.topic for s in summarize_log(two_buses / "rav4.mcap", dbcs).can_ids}
    assert "/can/radar 0x210 TRACK_A_0" in labels and "/can/pt 0x0AA WHEEL_SPEEDS" in labels
    assert "/can/radar 0x226" in labels  # not the powertrain's BRAKE_MODULE
    check = run_check(two_buses / "rav4.mcap", profile, seconds=10.0)
    assert not check.problems and set(check.can_ids_seen) == {"/can/pt", "/can/radar"}
    assert "0x210" in check.can_ids_seen["/can/radar"] and "0x0AA" in check.can_ids_seen["/can/pt"]
    assert {m["topic"] for m in check.can} == {"/can/pt"}
    run_ingest([two_buses / "rav4.mcap"], profile, tmp_path / "ds", ONE)
    assert_commas_own_values(open_dataset(tmp_path / "ds").frames())


@pytest.mark.shared_data
def test_a_message_in_two_buses_dbcs_needs_its_topic_named(two_buses: Path) -> None:
    pt = DBC / "toyota_nodsu_pt_generated.dbc"
    profile = two_bus_profile(two_buses, str(pt))
    with pytest.raises(
        ProfileError,
        match=r"\[signals.speed\] message WHEEL_SPEEDS is in the DBCs "
        r"of /can/pt, /can/radar; say which with can_topic",
    ):
        profile_and_dbc(profile)
    text = (
        profile.read_text()
        .replace(
            'can_message = "WHEEL_SPEEDS"', 'can_message = "WHEEL_SPEEDS"\ncan_topic = "/can/radar"'
        )
        .replace(
            'can_message = "STEER_ANGLE_SENSOR"',
            'can_message = "STEER_ANGLE_SENSOR"\ncan_topic = "/can/pt"',
        )
    )
    profile.write_text(text)
    loaded, _ = profile_and_dbc(profile)
    assert loaded.signals["speed"].can_topic == "/can/radar"
    profile.write_text(text.replace('can_topic = "/can/radar"', 'can_topic = "/can/body"'))
    with pytest.raises(
        ProfileError,
        match="can_topic = '/can/body' is not a \\[can\\] topic; they are: /can/pt, /can/radar",
    ):
        profile_and_dbc(profile)


def test_can_is_one_bus_or_a_table_per_topic(tmp_path: Path) -> None:
    base = '[cameras]\nfront = "/f"\n[signals.speed]\ntopic = "/s"\nfield = "data"\n'
    base += '[signals.steering]\ntopic = "/s"\nfield = "data"\n'
    for can, error in (
        ('[can]\ntopic = "/can"\n', "missing"),
        ('[can]\ndbc = "a.dbc"\n"/can/pt" = { dbc = "b.dbc" }\n', "a table per CAN topic"),
        ('[can."/can/pt"]\ndbc = "b.dbc"\ntopic = "/x"\n', "it takes only dbc"),
    ):
        (tmp_path / "p.toml").write_text(base + can)
        with pytest.raises(ProfileError, match=error):
            load_profile(tmp_path / "p.toml")
    (tmp_path / "p.toml").write_text(
        base + '[can."/can/pt"]\ndbc = "pt.dbc"\n[can."/can/radar"]\ndbc = "radar.dbc"\n'
    )
    buses = load_profile(tmp_path / "p.toml").can
    assert [(b.topic, b.dbc) for b in buses] == [("/can/pt", "pt.dbc"), ("/can/radar", "radar.dbc")]


@pytest.mark.shared_data
def test_the_rav4_segment_ingests_with_commas_own_values(
    rav4_log: tuple[Path, Path], tmp_path: Path
) -> None:
    log, profile = rav4_log
    record = run_ingest([log], profile, tmp_path / "ds", ONE)
    frames = open_dataset(tmp_path / "ds").frames()
    assert record["counts"]["front_frames"] == 1200
    assert len(frames) > 1150
    assert_commas_own_values(frames)
    # No position before the first fix: left empty, never a dropped frame.
    assert frames["lat"].notna().mean() > 0.99
    assert frames["lat"].dropna().between(37.0, 38.5).all()
    assert open_dataset(tmp_path / "ds").image("front", 0, 0).shape == (60, 80, 3)


def test_the_cli_ingests_and_reports_drops(
    synth_logs: dict[str, SynthOutputs], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from cli.main import main

    code = main(
        [
            "ingest",
            str(synth_logs["ros1"].log),
            "--profile",
            str(synth_logs["ros1"].profile),
            "--out",
            str(tmp_path / "ds"),
            "--workers",
            "1",
        ]
    )
    out = capsys.readouterr().out
    assert code == 0 and "frames kept of" in out


def test_no_logs_is_an_error(tmp_path: Path, synth_logs: dict[str, SynthOutputs]) -> None:
    with pytest.raises(DrivelogError, match="no logs given"):
        run_ingest([], synth_logs["mcap"].profile, tmp_path / "ds", ONE)


def test_copy_of_a_log_under_another_name_is_its_own_log(
    synth_logs: dict[str, SynthOutputs], tmp_path: Path
) -> None:
    copy = tmp_path / "again.mcap"
    shutil.copy(synth_logs["mcap"].log, copy)
    record = run_ingest(
        [synth_logs["mcap"].log, copy], synth_logs["mcap"].profile, tmp_path / "ds", ONE
    )
    assert record["counts"]["logs"] == 2
    frames = open_dataset(tmp_path / "ds").frames()
    assert frames["episode"].nunique() == 2 * record["logs"][next(iter(record["logs"]))]["episodes"]


def test_ingest_into_a_folder_that_holds_the_users_logs_keeps_every_file_of_theirs(
    synth_logs: dict[str, SynthOutputs], tmp_path: Path
) -> None:
    """`--out .` beside the user's own logs/ folder: the dataset's logs/ is the same folder."""
    logs = tmp_path / "logs"
    logs.mkdir()
    for name in ("drive1.mcap", "drive2.mcap"):
        shutil.copyfile(synth_logs["mcap"].log, logs / name)
    (logs / "README.txt").write_text("my drives")
    (logs / ".notes.partial-1").write_text("a name like a temporary file's, but mine")
    (logs / "old-run").mkdir()
    (logs / "old-run" / "record.json").write_text('{"mine": true}')
    theirs = {p: p.read_bytes() for p in logs.rglob("*") if p.is_file()}

    profile = synth_logs["mcap"].profile
    run_ingest([logs / "drive1.mcap"], profile, tmp_path, ONE)
    run_ingest([logs / "drive2.mcap"], profile, tmp_path, ONE)  # the dataset is now drive2 only

    assert {p: p.read_bytes() for p in theirs} == theirs
    assert len(open_dataset(tmp_path).frames()["log"].unique()) == 1
    ours = {p.name for p in logs.iterdir()} - {p.name for p in theirs} - {"old-run"}
    assert ours == {log_key(logs / "drive2.mcap")}  # drive1's folder went, as the record said


def test_a_second_ingest_into_the_same_dataset_at_once_is_refused_with_one_line(
    synth_logs: dict[str, SynthOutputs], tmp_path: Path
) -> None:
    out = tmp_path / "ds"
    command = [sys.executable, "-m", "cli.main", "ingest", str(synth_logs["mcap"].log)]
    command += ["--profile", str(synth_logs["mcap"].profile), "--out", str(out)]
    with atomic.sole_writer(out, "ingest"):  # as a first ingest holds it while it runs
        second = subprocess.run(command, capture_output=True, text=True, timeout=120, cwd=REPO)
    assert second.returncode == 1
    assert second.stderr.splitlines() == [
        f"drivelog ingest: error: {out}: another drivelog process is writing to it; wait until "
        "it ends, or give ingest another output"
    ]
    assert not out.exists()  # it wrote nothing (the holder made the folder, and removed it)
    assert subprocess.run(command, capture_output=True, timeout=300, cwd=REPO).returncode == 0


def _descendants(pid: int) -> set[int]:
    """The processes below `pid`, from /proc (children, their children, ...)."""
    parents: dict[int, int] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        parents[int(stat.parent.name)] = int(fields[1])
    found, frontier = set(), {pid}
    while frontier:
        frontier = {child for child, parent in parents.items() if parent in frontier} - found
        found |= frontier
    return found


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(sys.platform != "linux", reason="workers die with the driver on Linux")
def test_workers_die_with_a_killed_driver_and_write_nothing_more(
    synth_logs: dict[str, SynthOutputs], tmp_path: Path
) -> None:
    out = tmp_path / "ds"
    proc = _ingest_until_images(synth_logs["mcap"], out, workers=2, unit_s=1.0, images=1)
    workers = _descendants(proc.pid)
    assert len(workers) >= 3  # the forkserver and two workers
    proc.kill()
    proc.wait()
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and any(_alive(p) for p in workers):
        time.sleep(0.05)
    assert not [p for p in workers if _alive(p)]
    written = sorted(out.rglob("*"))
    time.sleep(1)
    assert sorted(out.rglob("*")) == written


def test_a_log_that_breaks_on_a_rerun_fails_alone_and_the_dataset_stays_whole(
    synth_logs: dict[str, SynthOutputs], tmp_path: Path
) -> None:
    good, bad = tmp_path / "a.mcap", tmp_path / "b.bag"
    shutil.copyfile(synth_logs["mcap"].log, good)
    shutil.copyfile(synth_logs["ros1"].log, bad)
    out, profile = tmp_path / "ds", synth_logs["mcap"].profile
    assert not run_ingest([good, bad], profile, out, ONE)["failed"]
    bad.write_bytes(bad.read_bytes()[:100])  # the bag is replaced by a truncated copy

    record = run_ingest([good, bad], profile, out, ONE)
    assert list(record["failed"]) == [log_key(bad)] and record["counts"]["logs"] == 1
    dataset = open_dataset(out)
    frames = dataset.frames()
    assert set(frames["log"]) == {log_key(good)}
    for row in frames.iloc[[0, len(frames) // 2, -1]].itertuples():
        assert dataset.image("front", row.episode, row.frame).shape[2] == 3


def test_a_users_dataset_json_or_frames_parquet_is_never_written_over(
    synth_logs: dict[str, SynthOutputs], tmp_path: Path
) -> None:
    """A successful ingest overwrote them; a failed one could remove them."""
    for name, content in (("dataset.json", b'{"mine": true}'), ("frames.parquet", b"PAR1 mine")):
        out = tmp_path / name.split(".")[0]
        out.mkdir()
        (out / name).write_bytes(content)
        with pytest.raises(DrivelogError, match=rf"{name}: not drivelog's .*give another --out"):
            run_ingest([synth_logs["mcap"].log], synth_logs["mcap"].profile, out, ONE)
        assert [p.name for p in out.iterdir()] == [name]
        assert (out / name).read_bytes() == content


def test_a_run_where_every_log_fails_leaves_no_dataset(
    synth_logs: dict[str, SynthOutputs], tmp_path: Path
) -> None:
    good, bad = tmp_path / "a.mcap", [tmp_path / "b.bag", tmp_path / "c.bag"]
    shutil.copyfile(synth_logs["mcap"].log, good)
    out, profile = tmp_path / "ds", synth_logs["mcap"].profile
    run_ingest([good], profile, out, ONE)
    for path in bad:
        path.write_bytes(synth_logs["ros1"].log.read_bytes()[:100])
    with pytest.raises(DrivelogError, match="no log could be ingested"):
        run_ingest(bad, profile, out, ONE)
    assert not (out / "dataset.json").exists() and not (out / "frames.parquet").exists()
    assert [p.name for p in (out / "logs").iterdir()] == [log_key(good)]  # for the next run


def _profile(synth: SynthOutputs, tmp_path: Path, *edits: tuple[str, str]) -> Path:
    """The synth profile with its DBC path made absolute and `edits` made to its text."""
    text = synth.profile.read_text().replace('dbc = "drivelog-synth.dbc"', f'dbc = "{synth.dbc}"')
    for old, new in edits:
        assert old in text
        text = text.replace(old, new)
    path = tmp_path / "edited.toml"
    path.write_text(text)
    return path


def _cli(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    from cli.main import main

    code = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


def test_damage_found_in_a_ros_bag_is_printed_once_with_what_was_kept(
    synth_logs: dict[str, SynthOutputs], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Damage in a bag's chunks is found by the workers; the driver prints it, once per log,
    as a warning with the frames kept (it was only written into dataset.json)."""
    data = bytearray(synth_logs["ros1"].log.read_bytes())
    middle = len(data) // 2
    data[middle : middle + 4096] = bytes(4096)
    bag = tmp_path / "damaged.bag"
    bag.write_bytes(bytes(data))
    out = tmp_path / "ds"
    code, _, err = _cli(
        capsys, "ingest", bag, "--profile", synth_logs["ros1"].profile, "--out", out,
        "--workers", "2",
    )  # fmt: skip
    warnings = [line for line in err.splitlines() if line.startswith("warning: ")]
    assert code == 0 and len(warnings) == 1, err
    (record,) = json.loads((out / "dataset.json").read_text())["logs"].values()
    kept, front = record["kept_frames"], record["front_frames"]
    assert f"{bag}: damaged, reading stopped there" in warnings[0]
    assert warnings[0].endswith(f"; {kept} of {front} front frames kept") and kept < 440


def test_a_log_that_keeps_no_frame_fails_with_the_reasons_and_no_traceback(
    synth_logs: dict[str, SynthOutputs], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A signal age of 0 ms keeps no frame (CAN never shares a camera's stamp): one line that
    gives the counts, exit 1, no dataset (it raised KeyError: ['unit', 'image_row'])."""
    synth = synth_logs["mcap"]
    profile = _profile(synth, tmp_path, ("max_signal_age_ms = 50", "max_signal_age_ms = 0"))
    code, _, err = _cli(capsys, "ingest", synth.log, "--profile", profile, "--out", tmp_path / "ds")
    (line,) = [line for line in err.splitlines() if line.startswith("drivelog ")]  # no progress
    assert code == 1 and "Traceback" not in err and f"{synth.log}: no frame was kept (" in line
    assert "front frames; dropped: " in line and "stale" in line
    assert not (tmp_path / "ds" / "dataset.json").exists()


def test_a_dbc_name_the_profile_gets_wrong_fails_before_any_log_is_read(
    synth_logs: dict[str, SynthOutputs], tmp_path: Path
) -> None:
    """The message and the signal names are checked when the profile is loaded, naming the
    profile and the key (they were found only after the whole log was decoded)."""
    synth = synth_logs["mcap"]
    for old, new, message in (
        ('"STEER_ANGLE_SENSOR"', '"STEER_ANGLE_SENSR"', "the DBC has no message STEER_ANGLE_SENSR"),
        ('"STEER_FRACTION"', '"STEER_FRACTON"', "message STEER_ANGLE_SENSOR has no signal"),
    ):
        profile = _profile(synth, tmp_path, (old, new))
        started = time.monotonic()
        with pytest.raises(ProfileError, match=rf"edited\.toml: \[signals\.steering\] .*{message}"):
            run_ingest([synth.log], profile, tmp_path / "ds", ONE)
        assert time.monotonic() - started < 5
        assert not (tmp_path / "ds" / "logs").exists()


def test_a_signal_field_that_is_not_a_number_names_the_key_in_one_short_line(
    synth_logs: dict[str, SynthOutputs], tmp_path: Path
) -> None:
    """`field = "data"` on an image topic printed 14.7 KB of JPEG bytes as its one line."""
    synth = synth_logs["mcap"]
    front = "/camera/front/image/compressed"
    brake = 'can_message = "BRAKE_MODULE"\ncan_signals = ["BRAKE_PEDAL"]'
    profile = _profile(synth, tmp_path, (brake, f'topic = "{front}"\nfield = "data"'))
    with pytest.raises(DrivelogError) as info:
        run_ingest([synth.log], profile, tmp_path / "ds", ONE)
    message = str(info.value)
    assert "signals.brake.field: the sensor_msgs/msg/CompressedImage messages of " in message
    assert "holds a bytes at 'data', not a number" in message
    assert front in message and len(message) < 400 and "\\x" not in message


def test_a_module_in_the_working_folder_is_not_imported_by_the_workers(
    synth_logs: dict[str, SynthOutputs], tmp_path: Path
) -> None:
    """The forkserver starts as `python -c`, which put the working folder first on sys.path:
    a user's `concurrent.py` there was imported by every worker, and every worker died."""
    (tmp_path / "concurrent.py").write_text("open('imported', 'w').close()\nraise SystemExit(3)\n")
    synth = synth_logs["mcap"]
    done = subprocess.run(
        [str(Path(sys.executable).parent / "drivelog"), "ingest", str(synth.log),
         "--profile", str(synth.profile), "--out", "ds", "--workers", "2"],
        cwd=tmp_path, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert not (tmp_path / "imported").exists()


def test_a_bug_in_a_unit_keeps_its_traceback_and_bad_input_stays_one_line(
    synth_logs: dict[str, SynthOutputs],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """A unit that raises what is not a DrivelogError is a bug: its log fails as any log that
    fails, but the line says so, dataset.json keeps the traceback, and --debug prints it (it
    was a one-line "failed log" with the traceback lost)."""
    import pipelines.ingest

    good, buggy = tmp_path / "good.mcap", tmp_path / "buggy.mcap"
    shutil.copyfile(synth_logs["mcap"].log, good)
    shutil.copyfile(synth_logs["mcap"].log, buggy)
    run_task = pipelines.ingest._run_task

    def run_task_with_a_bug(task: Any) -> Any:
        if task.log == str(buggy):
            return {}["a key that is not there"]
        return run_task(task)

    monkeypatch.setattr(pipelines.ingest, "_run_task", run_task_with_a_bug)
    record = run_ingest([good, buggy], synth_logs["mcap"].profile, tmp_path / "ds", ONE)
    error = record["failed"][log_key(buggy)]
    assert error == (
        "KeyError: 'a key that is not there' (a bug in drivelog; --debug prints its traceback)"
    )
    trace = record["tracebacks"][log_key(buggy)]
    assert trace.startswith("Traceback") and "in run_task_with_a_bug" in trace
    assert list(record["tracebacks"]) == [log_key(buggy)]

    from cli.main import main

    argv = ["ingest", str(buggy), "--profile", str(synth_logs["mcap"].profile)]
    argv += ["--out", str(tmp_path / "ds2"), "--workers", "1"]
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err and "a bug in drivelog; --debug prints its traceback" in err
    with pytest.raises(DrivelogError):
        main(["--debug", *argv])
    err = capsys.readouterr().err
    assert "debug: " in err and "in run_task_with_a_bug" in err


def test_a_profile_edited_in_place_is_read_again_by_the_same_process(
    synth_logs: dict[str, SynthOutputs], tmp_path: Path
) -> None:
    """Profiles were cached per process by path: a notebook that edited its profile and
    ingested again got the old one. Now only the parsed DBC is cached, by its content."""
    synth = synth_logs["mcap"]
    profile = _profile(synth, tmp_path)
    assert (
        run_ingest([synth.log], profile, tmp_path / "a", ONE)["config"]["profile"]["images"][
            "width"
        ]
        == 64
    )
    profile.write_text(profile.read_text().replace("width = 64", "width = 32"))
    record = run_ingest([synth.log], profile, tmp_path / "b", ONE)
    assert record["config"]["profile"]["images"]["width"] == 32
    assert open_dataset(tmp_path / "b").image("front", 0, 3).shape[1] == 32


def test_a_camera_of_another_shape_than_the_stored_images_is_said(
    synth_logs: dict[str, SynthOutputs], tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """A 4:3 camera was stretched to 16:9 without a word (issue 36)."""
    import logging

    synth = synth_logs["mcap"]
    text = synth.profile.read_text()
    assert "width = 64\nheight = 36" in text
    square = tmp_path / "square.toml"
    square.write_text(text.replace("height = 36", "height = 64"))
    shutil.copyfile(synth.dbc, tmp_path / synth.dbc.name)
    caplog.set_level(logging.WARNING)
    run_ingest([synth.log], synth.profile, tmp_path / "same", ONE)
    assert "stretched" not in caplog.text
    run_ingest([synth.log], square, tmp_path / "square", ONE)
    assert (
        f"{synth.log}: the front camera's images are 64x36, stored at 64x64: stretched to another "
        "shape; set [images] width and height in the profile to keep theirs"
    ) in caplog.text
