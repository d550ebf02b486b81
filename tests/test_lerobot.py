"""`drivelog export --format lerobot` and `drivelog import`: LeRobot v3, both ways.

These read the export with pyarrow, duckdb and PyAV against LeRobot's v3 layout, without
LeRobot; tests/test_lerobot_reader.py (slow) opens it with LeRobot's own dataset code.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import av
import duckdb
import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from cli.main import main
from drivelog import open_dataset
from drivelog.config import ImportConfig, LeRobotConfig
from drivelog.errors import DrivelogError
from drivelog.export import validation_episodes
from drivelog.lerobot import COMMAND_TASKS, read_columns
from drivelog.sync import sample_window
from pipelines.balance import run_balance
from pipelines.ingest import IngestConfig, run_ingest
from pipelines.lerobot import run_export_lerobot
from pipelines.lerobot_import import run_import
from pipelines.routes import run_routes
from pipelines.synth import SynthOutputs
from tests.conftest import files

#: The test dataset is left unannotated on purpose: what export fills in is tested.
UNANNOTATED = {"allow_unannotated": True}
PSNR_DB = 28.0  # SVT-AV1 at LeRobot's settings on the tests' 64x36 images: 29.5 dB at worst


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(((a.astype(np.float64) - b.astype(np.float64)) ** 2).mean())
    return 10 * np.log10(255**2 / max(mse, 1e-12))


@pytest.fixture(scope="module")
def datasets(
    synth_logs: dict[str, SynthOutputs], tmp_path_factory: pytest.TempPathFactory
) -> tuple[Path, Path]:
    """A training dataset of two episodes (two logs), annotated and balanced, and a test one."""
    root = tmp_path_factory.mktemp("lerobot")
    train, test = root / "train", root / "test"
    logs = [synth_logs["mcap"].log, synth_logs["ros1"].log]
    run_ingest(logs, synth_logs["mcap"].profile, train, IngestConfig(workers=2))
    run_routes(train)
    run_balance(train)
    run_ingest([synth_logs["ros2"].log], synth_logs["ros2"].profile, test, IngestConfig(workers=1))
    return train, test


@pytest.fixture(scope="module")
def export(datasets: tuple[Path, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("lerobot-out") / "drives"
    run_export_lerobot(
        [datasets[0]], out, [datasets[1]], LeRobotConfig(val_fraction=0.5, **UNANNOTATED)
    )
    return out


def info_of(root: Path) -> dict:
    return json.loads((root / "meta" / "info.json").read_text())


def episodes_of(root: Path) -> pd.DataFrame:
    return pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pandas()


def source_frames(datasets: tuple[Path, Path]) -> pd.DataFrame:
    """The datasets' frames in the export's order: train, val (by the same seeded split), test."""
    train = open_dataset(datasets[0]).frames().assign(source=0)
    test = open_dataset(datasets[1]).frames().assign(source=1)
    val = validation_episodes(train["episode"].to_numpy(), 0.5, 0)
    train["source_episode"], test["source_episode"] = train["episode"], test["episode"]
    test["episode"] += train["episode"].max() + 1
    frames = pd.concat(
        [train[~train["episode"].isin(val)], train[train["episode"].isin(val)], test],
        ignore_index=True,
    )
    # What export fills where a stage did not run (the test dataset is not annotated).
    frames = frames.fillna({"command": 0, "manoeuvre": -1, "weight": 1.0})
    return frames.astype({"command": int, "manoeuvre": int})


def test_the_layout_and_info_json_are_lerobots_v3(export: Path, datasets: tuple) -> None:
    info = info_of(export)
    assert info["codebase_version"] == "v3.0" and info["fps"] == 15 and info["robot_type"] == "car"
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == (
        "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    )
    frames = source_frames(datasets)
    assert info["total_frames"] == len(frames) and info["total_episodes"] == 3
    assert info["splits"] == {"train": "0:1", "val": "1:2", "test": "2:3"}
    for key in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert key in info["features"]
    for key, feature in info["features"].items():
        assert {"dtype", "shape", "names"} <= feature.keys(), key
    cameras = [k for k, f in info["features"].items() if f["dtype"] == "video"]
    assert cameras == [f"observation.images.{c}" for c in ("front", "left", "right")]
    video = info["features"]["observation.images.front"]
    assert video["shape"] == [36, 64, 3] and video["info"]["video.codec"] == "av1"
    assert info["features"]["observation.state"]["names"] == [
        "speed",
        "steering",
        "throttle",
        "brake",
        "yaw_rate",
    ]
    assert info["features"]["action"]["names"] == ["speed", "steering"]
    found = sorted(str(p.relative_to(export)) for p in export.rglob("*") if p.is_file())
    assert found == sorted(
        [
            "meta/info.json",
            "meta/stats.json",
            "meta/tasks.parquet",
            "meta/episodes/chunk-000/file-000.parquet",
            "data/chunk-000/file-000.parquet",
            *(f"videos/{c}/chunk-000/file-000.mp4" for c in cameras),
        ]
    )
    tasks = pq.read_table(export / "meta/tasks.parquet").to_pandas()
    assert list(tasks.index) == [COMMAND_TASKS[c] for c in sorted(set(frames["command"]))]
    assert list(tasks["task_index"]) == list(range(len(tasks)))


def test_episodes_point_at_their_rows_and_video_times(export: Path) -> None:
    episodes = episodes_of(export)
    data = pq.read_table(export / "data/chunk-000/file-000.parquet").to_pandas()
    assert list(episodes["episode_index"]) == [0, 1, 2]
    assert list(episodes["dataset_from_index"]) == [0, *episodes["dataset_to_index"][:-1]]
    assert (
        episodes["dataset_to_index"] - episodes["dataset_from_index"] == episodes["length"]
    ).all()
    assert list(data["index"]) == list(range(len(data)))
    for _, e in episodes.iterrows():
        rows = data.iloc[e["dataset_from_index"] : e["dataset_to_index"]]
        assert (rows["episode_index"] == e["episode_index"]).all()
        assert list(rows["frame_index"]) == list(range(e["length"]))
        assert np.allclose(rows["timestamp"], rows["frame_index"] / 15)
        start = e["videos/observation.images.front/from_timestamp"]
        assert e["videos/observation.images.front/to_timestamp"] == pytest.approx(
            start + e["length"] / 15
        )
    # Every video frame sits at frame / fps, to the microsecond (LeRobot's tolerance is 100).
    with av.open(str(export / "videos/observation.images.front/chunk-000/file-000.mp4")) as c:
        stream = c.streams.video[0]
        times = [float(f.pts * stream.time_base) for f in c.decode(stream)]
    assert len(times) == len(data)
    assert np.abs(np.asarray(times) - np.arange(len(data)) / 15).max() < 1e-6


def test_rows_carry_the_datasets_frames_and_the_duckdb_reader_agrees(
    export: Path, datasets: tuple
) -> None:
    frames = source_frames(datasets)
    data = read_columns(
        export, ["observation.state", "action", "command", "weight", "timestamp_ns"]
    )
    assert (data["timestamp_ns"] == frames["timestamp_ns"].to_numpy()).all()
    assert np.allclose(data["observation.state"][:, 0], frames["speed"], atol=1e-5)
    assert np.allclose(data["action"][:, 1], frames["steering"], atol=1e-6)
    assert (data["command"] == frames["command"].to_numpy()).all()
    weights = frames["weight"].to_numpy()
    assert (data["weight"] == weights).all()  # float64: exactly the balance weights
    path = export / "data/chunk-000/file-000.parquet"
    state = duckdb.sql(f"select \"observation.state\" from '{path}' order by index").fetchall()
    assert np.allclose(np.asarray([s[0] for s in state]), data["observation.state"])
    tasks = pq.read_table(export / "meta/tasks.parquet").to_pandas()
    words = np.asarray(tasks.index)[pq.read_table(path).column("task_index").to_numpy()]
    assert list(words) == [COMMAND_TASKS[c] for c in data["command"]]


def test_a_window_holds_the_latest_samples_at_or_before_the_frame(
    export: Path, datasets: tuple
) -> None:
    """The synchronised value of a frame is the last sample of its window; no sample is later
    than the frame; and the window is wide enough that no sample of an episode is lost."""
    info = info_of(export)
    window = info["drivelog"]["signal_window"]
    assert window["samples"] >= 7  # 100 Hz at 15 Hz: at least 7 samples between frames
    assert window["samples_left_out"] == dict.fromkeys(window["signals"], 0)
    data = read_columns(export, ["observation.signal_window", "observation.signal_window_age"])
    values, ages = data["observation.signal_window"], data["observation.signal_window_age"]
    assert values.shape[1:] == (window["samples"], len(window["signals"]))
    assert (ages >= 0).all() and (np.diff(ages, axis=1) <= 0).all()
    frames = source_frames(datasets)
    for s, name in enumerate(window["signals"]):
        assert np.allclose(values[:, -1, s], frames[name], atol=1e-5), name


def test_sample_window_by_hand() -> None:
    t = np.array([0, 10, 20, 30, 40], np.int64)
    v = np.array([0.0, 1.0, 2.0, 3.0, 4.0])
    values, ages = sample_window(t, v, np.array([5, 30, 45, -1], np.int64), 3)
    assert values[:3].tolist() == [[0, 0, 0], [1, 2, 3], [2, 3, 4]]  # the earliest repeats
    assert ages[1].tolist() == pytest.approx([20e-9, 10e-9, 0.0])
    assert np.isnan(values[3]).all()  # no sample at or before: nothing, never a later one


def test_a_narrow_window_counts_the_samples_it_leaves_out(datasets: tuple, tmp_path: Path) -> None:
    info = run_export_lerobot(
        [datasets[1]], tmp_path / "narrow", cfg=LeRobotConfig(signal_window=2, **UNANNOTATED)
    )
    window = info["drivelog"]["signal_window"]
    assert window["samples"] == 2
    frames = len(open_dataset(datasets[1]).frames())
    # About 6.7 samples between 15 Hz frames: about 4.7 per interval are not in a window.
    assert all(4 * frames < n < 5 * frames for n in window["samples_left_out"].values())


def test_stats_are_exact_over_the_rows_and_the_pictures(export: Path) -> None:
    stats = json.loads((export / "meta" / "stats.json").read_text())
    data = read_columns(export, ["observation.state", "weight", "observation.signal_window"])
    state = data["observation.state"].astype(np.float64)
    s = stats["observation.state"]
    assert np.allclose(s["mean"], state.mean(axis=0)) and np.allclose(s["std"], state.std(axis=0))
    assert np.allclose(s["min"], state.min(axis=0)) and np.allclose(s["max"], state.max(axis=0))
    assert np.allclose(s["q01"], np.quantile(state, 0.01, axis=0))
    assert s["count"] == [len(state)]
    assert np.allclose(stats["weight"]["mean"], [data["weight"].mean()])
    window = data["observation.signal_window"].astype(np.float64)
    assert np.allclose(stats["observation.signal_window"]["mean"], window.mean(axis=(0, 1)))
    front = stats["observation.images.front"]
    assert np.asarray(front["mean"]).shape == (3, 1, 1)
    with av.open(str(export / "videos/observation.images.front/chunk-000/file-000.mp4")) as c:
        decoded = np.stack([f.to_ndarray(format="rgb24") for f in c.decode(video=0)])
    measured = decoded.reshape(-1, 3).mean(axis=0) / 255
    assert np.allclose(np.asarray(front["mean"]).ravel(), measured, atol=0.01)


def test_video_frames_match_the_datasets_images(export: Path, datasets: tuple) -> None:
    frames = source_frames(datasets)
    sources = [open_dataset(d) for d in datasets]
    with av.open(str(export / "videos/observation.images.left/chunk-000/file-000.mp4")) as c:
        for i, frame in enumerate(c.decode(video=0)):
            if i % 37 == 0:
                row = frames.iloc[i]
                where = (int(row["source_episode"]), int(row["frame"]))
                original = sources[int(row["source"])].image("left", *where)
                assert psnr(frame.to_ndarray(format="rgb24"), original) > PSNR_DB


def test_the_round_trip_keeps_every_frame_command_weight_and_sample(
    export: Path, datasets: tuple, tmp_path: Path
) -> None:
    record = run_import(export, tmp_path / "back")
    back = open_dataset(tmp_path / "back")
    got, want = back.frames(), source_frames(datasets)
    assert record["counts"]["kept_frames"] == len(want) and record["counts"]["episodes"] == 3
    assert back.cameras == ["front", "left", "right"]
    assert (got["timestamp_ns"].to_numpy() == want["timestamp_ns"].to_numpy()).all()
    assert (got["command"].to_numpy() == want["command"].to_numpy()).all()
    assert (got["manoeuvre"].to_numpy() == want["manoeuvre"].to_numpy()).all()
    assert (got["weight"].to_numpy() == want["weight"].to_numpy()).all()
    for name in ("speed", "steering", "throttle", "brake", "yaw_rate"):
        assert np.allclose(got[name], want[name], atol=1e-5, rtol=1e-6), name
    assert np.allclose(got["lat"], want["lat"], equal_nan=True, atol=0, rtol=1e-15)
    source = open_dataset(datasets[1])
    original = source.signal_samples(next(iter(source.record["logs"])))
    again = back.signal_samples(next(iter(back.record["logs"])))
    t0, t1 = want["timestamp_ns"].iloc[-len(source.frames()) + 1], want["timestamp_ns"].iloc[-1]
    for name, (t, v) in original.items():
        inside = (t > t0) & (t <= t1)  # the samples of the test episode's windows
        bt, bv = again[name]
        mine = (bt > t0) & (bt <= t1)
        assert np.abs(bt[mine] - t[inside]).max() < 1_000  # within a microsecond
        assert np.allclose(bv[mine], v[inside], atol=1e-5)
    image = back.image("front", 2, 10)
    assert psnr(image, source.image("front", 0, 10)) > PSNR_DB - 1  # video, then JPEG


def test_the_imported_dataset_annotates_balances_and_exports(export: Path, tmp_path: Path) -> None:
    from pipelines.export import run_export

    run_import(export, tmp_path / "back")
    manifest = run_export([tmp_path / "back"], tmp_path / "shards")
    assert manifest.data["filled_defaults"]["train"]["weight"] == 0  # its weights came along
    assert run_routes(tmp_path / "back")["stage"] == "annotate-routes"
    assert run_balance(tmp_path / "back")["frames"] == len(open_dataset(tmp_path / "back").frames())


def test_a_dataset_without_raw_samples_exports_without_the_window(
    datasets: tuple, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    import shutil

    old = tmp_path / "old"
    shutil.copytree(datasets[1], old)
    for folder in old.glob("logs/*/signals"):
        shutil.rmtree(folder)
    info = run_export_lerobot([old], tmp_path / "out", cfg=LeRobotConfig(**UNANNOTATED))
    assert "observation.signal_window" not in info["features"]
    assert "no raw signal samples" in caplog.text


def run(capsys: pytest.CaptureFixture[str], *args: object) -> tuple[int, list[str]]:
    code = main([str(a) for a in args])
    return code, capsys.readouterr().err.splitlines()


def test_the_command_line_refuses_shard_options_and_a_users_folder(
    capsys: pytest.CaptureFixture[str], datasets: tuple, export: Path, tmp_path: Path
) -> None:
    code, err = run(
        capsys, "export", datasets[1], "--format", "lerobot", "--out", tmp_path / "a", "--flow"
    )
    assert code == 1 and err == [
        "drivelog export: error: --flow: for the shards, not --format lerobot"
    ]
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("\\chapter{Driving}")
    before = files(mine)
    code, err = run(capsys, "export", datasets[1], "--format", "lerobot", "--out", mine, "--force")
    assert code == 1 and "not a LeRobot dataset of drivelog's" in err[-1]
    assert files(mine) == before
    code, err = run(capsys, "import", export, "--out", mine, "--force")
    assert code == 1 and "not a dataset of drivelog import" in err[-1]
    assert files(mine) == before
    code, err = run(capsys, "import", mine, "--out", tmp_path / "b")
    assert code == 1 and err == [
        f"drivelog import: error: {mine}: not a LeRobot dataset (no meta/info.json)"
    ]


def test_an_interrupted_export_leaves_nothing(
    datasets: tuple, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from drivelog import lerobot

    def fail(self: object, rgb: np.ndarray) -> None:
        raise DrivelogError("the disk is full")

    monkeypatch.setattr(lerobot.VideoWriter, "add", fail)
    with pytest.raises(DrivelogError, match="the disk is full"):
        run_export_lerobot([datasets[1]], tmp_path / "out", cfg=LeRobotConfig(**UNANNOTATED))
    assert list(tmp_path.iterdir()) == []


def test_bad_lerobot_datasets_are_one_line(export: Path, tmp_path: Path) -> None:
    import shutil

    old = tmp_path / "v21"
    (old / "meta").mkdir(parents=True)
    (old / "meta" / "info.json").write_text(json.dumps({"codebase_version": "v2.1"}))
    with pytest.raises(DrivelogError, match=r"codebase version v2\.1; drivelog reads v3\.0"):
        run_import(old, tmp_path / "a")
    renamed = tmp_path / "renamed"
    shutil.copytree(export, renamed)
    info = info_of(renamed)
    info["features"]["observation.state"]["names"] = ["a", "b", "c", "d", "e"]
    (renamed / "meta" / "info.json").write_text(json.dumps(info))
    with pytest.raises(DrivelogError, match="no feature names speed or steering: give --signal"):
        run_import(renamed, tmp_path / "b")
    record = run_import(
        renamed,
        tmp_path / "c",
        ImportConfig(signals={"speed": "observation.state:0", "steering": "observation.state:1"}),
    )
    assert {"speed", "steering"} <= set(record["columns"])
    cut = tmp_path / "cut"
    shutil.copytree(export, cut)
    video = cut / "videos/observation.images.right/chunk-000/file-000.mp4"
    video.write_bytes(video.read_bytes()[: video.stat().st_size // 2])
    with pytest.raises(DrivelogError, match=r"observation\.images\.right"):
        run_import(cut, tmp_path / "d")
    assert not (tmp_path / "d").exists()


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        ({"video_path": "../../../{video_key}.mp4"}, "leads out of the dataset"),
        ({"video_path": "/etc/{video_key}.mp4"}, "leads out of the dataset"),
        ({"video_path": "{video_key.__class__}/x.mp4"}, r"names \{video_key.__class__\}"),
        ({"video_path": "{nokey}/x.mp4"}, r"names \{nokey\}; a template may name only"),
        ({"video_path": "{0}/x.mp4"}, r"names \{0\}"),
        ({"video_path": "videos/{video_key"}, "is not a template"),
        ({"fps": 0}, "fps must be a whole number from 1 to 1000, got 0"),
        ({"fps": "abc"}, "fps must be a whole number from 1 to 1000, got 'abc'"),
        ({"fps": 1e9}, "fps must be a whole number"),
        ({"features": [1, 2]}, "features must be an object of feature objects"),
        ({"features": {"a": 1}}, "features must be an object of feature objects"),
    ],
)
def test_a_hostile_info_json_is_one_line_and_reads_nothing_outside(
    export: Path, tmp_path: Path, edit: dict, message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    """Every path an import reads from info.json stays inside the dataset, and its template is
    filled with plain fields only (issue 34, item 5)."""
    import shutil

    hostile = tmp_path / "hostile"
    shutil.copytree(export, hostile)
    (hostile / "meta" / "info.json").write_text(json.dumps({**info_of(hostile), **edit}))
    code = main(["import", str(hostile), "--out", str(tmp_path / "ds")])
    err = capsys.readouterr().err.splitlines()
    assert code == 1 and len(err) == 1 and re.search(message, err[0]), err
    assert not (tmp_path / "ds").exists()


def test_an_info_json_that_is_not_json_is_one_line(export: Path, tmp_path: Path) -> None:
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(export, broken)
    (broken / "meta" / "info.json").write_text('{"codebase_version": "v3.0", ')
    with pytest.raises(DrivelogError, match=r"info\.json: not JSON"):
        run_import(broken, tmp_path / "ds")
    (broken / "meta" / "info.json").write_text("[1, 2]")
    with pytest.raises(DrivelogError, match="not a JSON object"):
        run_import(broken, tmp_path / "ds")


@pytest.mark.parametrize(
    ("cameras", "signals", "message"),
    [
        ({"back": "observation.images.front"}, {}, "--camera back=.*: a role is one of front"),
        ({"front": "observation.images.cam"}, {}, "--camera front=.*: no such video feature"),
        ({}, {"speed": "observation.state:vel"}, "observation.state has no 'vel' \\(5 values\\)"),
        ({}, {"speed": "observation.nope"}, "--signal speed=observation.nope: no feature"),
        ({}, {"wheel": "observation.state:0"}, "--signal wheel=.*: a signal is one of speed"),
    ],
)
def test_a_mapping_that_does_not_fit_is_one_line(
    export: Path, tmp_path: Path, cameras: dict, signals: dict, message: str
) -> None:
    with pytest.raises(DrivelogError, match=message):
        run_import(export, tmp_path / "out", ImportConfig(cameras=cameras, signals=signals))
    assert not (tmp_path / "out").exists()
