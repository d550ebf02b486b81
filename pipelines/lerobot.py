"""`drivelog export --format lerobot`: datasets to one LeRobot v3 dataset (docs/lerobot.md).

Every frame of every episode goes, in order: train episodes first, then val, then test (the
splits of info.json). The cameras become one MP4 each, and the rows one Parquet table.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from drivelog import __version__, atomic
from drivelog.config import LeRobotConfig
from drivelog.dataset import KEY, UnitImages
from drivelog.errors import DrivelogError
from drivelog.export import (
    SPLITS,
    common_cameras,
    load_datasets,
    train_and_val,
)
from drivelog.images import decode_jpeg
from drivelog.lerobot import (
    ACTION,
    CHUNKS_SIZE,
    CODEBASE_VERSION,
    COMMAND_TASKS,
    DATA_FILE_MB,
    DATA_PATH,
    EPISODES_PATH,
    INDEX_FEATURES,
    INFO,
    SCALAR_FEATURES,
    STATE_SIGNALS,
    STATS,
    TASKS,
    VIDEO_FILE_MB,
    VIDEO_PATH,
    VideoWriter,
    array_stats,
    arrow_column,
    camera_key,
    chunk_and_file,
    histogram_stats,
    is_drivelog_export,
    need_lerobot_packages,
    to_json,
    vector_features,
    video_feature,
    write_rows,
    write_table,
    write_tasks,
)
from drivelog.progress import Progress
from drivelog.records import files_hash
from drivelog.storage import StoragePath
from drivelog.sync import sample_window, samples_per_interval

log = logging.getLogger("drivelog.export")


def _frame_rate(frames: pd.DataFrame) -> int:
    """LeRobot's fps (a whole number): the front camera's median rate within episodes."""
    rate = _measured_rate(frames)
    return max(round(rate), 1) if rate is not None else 15


def _windows(
    frames: pd.DataFrame, datasets: list[Any], signals: list[str], k: int
) -> tuple[NDArray[np.float32], NDArray[np.float32], dict[str, int], int]:
    """Each frame's window of raw samples per signal, (frames, k, signals), values and ages;
    how many samples of each signal no window holds; and k (0: the fewest that hold all)."""
    parts: dict[tuple[int, str], tuple[NDArray[np.int64], Any]] = {}
    for (index, key), group in frames.groupby(["dataset", "log"], sort=False):
        parts[(int(index), str(key))] = (group.index.to_numpy(), group)
    samples = {where: datasets[where[0]].signal_samples(where[1]) for where in parts}
    times = {where: group["timestamp_ns"].to_numpy(np.int64) for where, (_, group) in parts.items()}
    counts = {
        (where, name): samples_per_interval(
            samples[where][name][0],
            times[where],
            group["episode"].ne(group["episode"].shift()).to_numpy(),
        )
        for where, (_, group) in parts.items()
        for name in signals
    }
    if k <= 0:
        k = max([1, *(int(c.max()) for c in counts.values() if len(c))])
    values = np.zeros((len(frames), k, len(signals)), np.float32)
    ages = np.zeros_like(values)
    left_out = dict.fromkeys(signals, 0)
    for where, (rows, _) in parts.items():
        for s, name in enumerate(signals):
            sample_t, sample_v = samples[where][name]
            v, a = sample_window(sample_t, sample_v, times[where], k)
            values[rows, :, s], ages[rows, :, s] = v, a
            left_out[name] += int(np.maximum(counts[(where, name)] - k, 0).sum())
    return values, ages, left_out, k


def _columns(frames: pd.DataFrame, signals: list[str], position: tuple[str, str] | None) -> Any:
    """The non-video feature values of every frame, by feature key."""
    state = [s for s in STATE_SIGNALS if s in signals]
    columns: dict[str, NDArray[Any]] = {
        "observation.state": frames[state].to_numpy(np.float32),
        "action": frames[list(ACTION)].to_numpy(np.float32),
    }
    if position is not None:
        columns["observation.position"] = frames[list(position)].to_numpy(np.float64)
    for name, dtype in SCALAR_FEATURES:
        columns[name] = frames[name].to_numpy().astype(dtype)
    return columns


def _made_from(
    cfg: LeRobotConfig, splits: dict[str, tuple[list[Any], dict[str, Any]]]
) -> dict[str, Any]:
    """info.json's record of the settings, and of each split's datasets and filled defaults."""
    return {
        "config": asdict(cfg),
        "datasets": {split: [_source(d) for d in sets] for split, (sets, _) in splits.items()},
        "filled_defaults": {split: filled for split, (_, filled) in splits.items()},
    }


def _check(train: Sequence[StoragePath], out: Path, cfg: LeRobotConfig) -> None:
    """Refuse what cannot be exported, before any work.

    Raises:
        DrivelogError: a missing PyAV or pyarrow, a URL, no training dataset, bad settings, or
            a folder that is not a LeRobot dataset of drivelog's.
    """
    need_lerobot_packages()
    if "://" in str(out):  # PyAV writes the videos to local files
        raise DrivelogError(f"{out}: --format lerobot writes a local folder, not a URL")
    if not train:
        raise DrivelogError("no training dataset given")
    if not 0 <= cfg.val_fraction < 1 or not 0 < cfg.data_fraction <= 1:
        raise DrivelogError("--val-fraction must be in [0, 1) and --data-fraction in (0, 1]")
    if cfg.signal_window < 0 or not 0 <= cfg.crf <= 63:
        raise DrivelogError("--signal-window must be 0 or more and --crf from 0 to 63")
    atomic.refuse_unless_own(
        Path(out), "a LeRobot dataset of drivelog's (no meta/info.json of one)", is_drivelog_export
    )


@atomic.writes_to("out", "export", inputs=("train", "test"))
def run_export_lerobot(
    train: Sequence[StoragePath],
    out: Path,
    test: Sequence[StoragePath] | None = None,
    cfg: LeRobotConfig | None = None,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Export datasets to one LeRobot v3 dataset at `out`; returns its info.json.

    Raises:
        DrivelogError: no training dataset, a dataset that cannot be read, bad settings, or
            a missing PyAV or pyarrow.
    """
    cfg = cfg or LeRobotConfig()
    _check(train, out, cfg)
    out, test = Path(out), list(test or [])
    allow = {"allow_unannotated": cfg.allow_unannotated}
    train_sets, train_frames, filled = load_datasets(train, 0, **allow)
    test_sets, test_frames, test_filled = (
        load_datasets(test, int(train_frames["episode"].max()) + 1, len(train), **allow)
        if test
        else ([], pd.DataFrame(), {})
    )
    datasets = train_sets + test_sets
    cameras = common_cameras(datasets)
    fractions = (cfg.val_fraction, cfg.seed, cfg.data_fraction)
    parts = dict(zip(("train", "val"), train_and_val(train_frames, *fractions), strict=True))
    parts["test"] = test_frames
    frames = pd.concat(
        [parts[s].sort_values(KEY).assign(split=s) for s in SPLITS if len(parts[s])],
        ignore_index=True,
    )
    common = [
        c for c in STATE_SIGNALS if all(c in p for p in (train_frames, test_frames) if len(p))
    ]
    if "speed" not in common or "steering" not in common:
        raise DrivelogError("the datasets need speed and steering")
    position = next((p for p in (("lat", "lon"), ("x", "y")) if all(c in frames for c in p)), None)
    window_signals = common if all(d.has_signal_samples() for d in datasets) else []
    if not window_signals:
        log.warning(
            "a dataset has no raw signal samples (ingested by an older drivelog): the signal "
            "window features are left out; ingest it again to keep them"
        )
    fps = _frame_rate(frames)
    with atomic.atomic_path(out) as tmp:
        tmp.mkdir(parents=True)
        info = _write(
            tmp, frames, datasets, cameras, common, window_signals, position, fps, cfg, progress
        )
        made_from = {"train": (train_sets, filled), "test": (test_sets, test_filled)}
        info["drivelog"].update(_made_from(cfg, made_from))
        (tmp / INFO).write_text(json.dumps(info, indent=4) + "\n")
    return info


def _source(dataset: Any) -> dict[str, str]:
    return {"path": str(dataset.path.resolve()), "sha256": files_hash([dataset.record_path])}


def _write(
    root: Path,
    frames: pd.DataFrame,
    datasets: list[Any],
    cameras: list[str],
    signals: list[str],
    window_signals: list[str],
    position: tuple[str, str] | None,
    fps: int,
    cfg: LeRobotConfig,
    progress: Progress | None,
) -> dict[str, Any]:
    """Write the rows, videos, episodes, tasks and stats of `frames`; return info.json."""
    columns = _columns(frames, signals, position)
    k, left_out = 0, dict[str, int]()
    if window_signals:
        values, ages, left_out, k = _windows(frames, datasets, window_signals, cfg.signal_window)
        columns["observation.signal_window"] = values
        columns["observation.signal_window_age"] = ages
    features = vector_features(signals, k, position)
    if k:
        for key in ("observation.signal_window", "observation.signal_window_age"):
            features[key]["names"] = window_signals
    source = frames["episode"].to_numpy()
    starts = np.flatnonzero(np.r_[True, source[1:] != source[:-1]])
    bounds = list(zip(starts.tolist(), np.r_[starts[1:], len(frames)].tolist(), strict=True))
    tasks = _add_index_columns(columns, frames["command"].to_numpy(), bounds, fps)
    features.update(INDEX_FEATURES)
    axes = {key: (0, 1) if values.ndim == 3 else (0,) for key, values in columns.items()}
    data_file = _data_files(columns, bounds)
    videos, histograms, size, codec = _encode(root, frames, datasets, cameras, fps, cfg, progress)
    for c in cameras:
        features[camera_key(c)] = video_feature(size[1], size[0], fps, codec)
    episodes = _episode_rows(bounds, tasks, columns, axes, data_file, videos, histograms, cameras)
    rows_file = np.repeat(data_file, [b - a for a, b in bounds])
    for f in np.unique(data_file):
        rows = np.flatnonzero(rows_file == f)
        table = {key: arrow_column(v[rows], features[key]["dtype"]) for key, v in columns.items()}
        write_table(root / DATA_PATH.format(**chunk_and_file(int(f))), table)
    write_rows(root / EPISODES_PATH.format(chunk_index=0, file_index=0), episodes)
    write_tasks(root / TASKS, tasks)
    stats = {key: array_stats(values, axes[key]) for key, values in columns.items()}
    for c in cameras:
        stats[camera_key(c)] = histogram_stats(np.sum(histograms[c], axis=0), len(frames))
    (root / STATS).write_text(json.dumps(to_json(stats), indent=4) + "\n")
    counts = {"episodes": len(bounds), "tasks": len(tasks)}
    return _info(
        frames, datasets, cameras, window_signals, features, fps, codec, k, left_out, counts
    )


def _episode_rows(
    bounds: list[tuple[int, int]],
    tasks: list[str],
    columns: dict[str, np.ndarray],
    axes: dict[str, Any],
    data_file: np.ndarray,
    videos: list[dict[str, Any]],
    histograms: dict[str, Any],
    cameras: list[str],
) -> list[dict[str, Any]]:
    """meta/episodes' row of each episode: its tasks, rows, files and statistics."""
    episodes = []
    for e, (a, b) in enumerate(bounds):
        row: dict[str, Any] = {
            "episode_index": e,
            "tasks": sorted({tasks[i] for i in columns["task_index"][a:b]}),
            "length": b - a,
            **{f"data/{n}": v for n, v in chunk_and_file(int(data_file[e])).items()},
            "dataset_from_index": a,
            "dataset_to_index": b,
            **videos[e],
        }
        for c in cameras:
            for name, v in histogram_stats(histograms[c][e], b - a).items():
                row[f"stats/{camera_key(c)}/{name}"] = v.tolist()
        for key, values in columns.items():
            for name, v in array_stats(values[a:b], axes[key]).items():
                row[f"stats/{key}/{name}"] = np.asarray(v).tolist()
        row["meta/episodes/chunk_index"], row["meta/episodes/file_index"] = 0, 0
        episodes.append(row)
    return episodes


def _info(
    frames: pd.DataFrame,
    datasets: list[Any],
    cameras: list[str],
    window_signals: list[str],
    features: dict[str, Any],
    fps: int,
    codec: str,
    k: int,
    left_out: dict[str, int],
    counts: dict[str, int],
) -> dict[str, Any]:
    """info.json: the dataset's totals (`counts`: episodes and tasks), layout and features, and
    drivelog's own part."""
    return {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": "car",
        "total_episodes": counts["episodes"],
        "total_frames": len(frames),
        "total_tasks": counts["tasks"],
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": DATA_FILE_MB,
        "video_files_size_in_mb": VIDEO_FILE_MB,
        "fps": fps,
        "splits": _splits(frames),
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH,
        "features": features,
        "drivelog": {
            "drivelog_version": __version__,
            "cameras": cameras,
            "video_codec": codec,
            "measured_fps": _measured_rate(frames),
            "signal_window": {
                "samples": k,
                "signals": window_signals,
                "samples_left_out": left_out,
            },
            "profile": {"vehicle": datasets[0].record["config"]["profile"]["vehicle"]},
        },
    }


def _add_index_columns(
    columns: dict[str, NDArray[Any]],
    command: NDArray[Any],
    bounds: list[tuple[int, int]],
    fps: int,
) -> list[str]:
    """LeRobot's own columns (timestamp, frame_index, episode_index, index, task_index), the
    episodes given by their row ranges; returns the task strings in task_index order."""
    lengths = [b - a for a, b in bounds]
    episode_index = np.repeat(np.arange(len(bounds)), lengths)
    frame_index = np.arange(len(command)) - np.repeat([a for a, _ in bounds], lengths)
    commands = command.astype(np.int64)
    used = sorted(set(commands.tolist()))
    columns["timestamp"] = (frame_index / fps).astype(np.float32)
    columns["frame_index"] = frame_index.astype(np.int64)
    columns["episode_index"] = episode_index.astype(np.int64)
    columns["index"] = np.arange(len(commands), dtype=np.int64)
    columns["task_index"] = np.searchsorted(used, commands).astype(np.int64)
    return [COMMAND_TASKS[c] for c in used]


def _data_files(columns: dict[str, NDArray[Any]], bounds: list[tuple[int, int]]) -> Any:
    """Each episode's data file: whole episodes in order, a new file before one would pass
    DATA_FILE_MB."""
    row_bytes = sum(v[:1].nbytes for v in columns.values())
    per_file = max(int(DATA_FILE_MB * 1e6 // max(row_bytes, 1)), 1)
    data_file = np.zeros(len(bounds), np.int64)
    in_file = 0
    for e, (a, b) in enumerate(bounds):
        data_file[e] = data_file[e - 1] if e else 0
        if in_file and in_file + (b - a) > per_file:
            data_file[e], in_file = data_file[e] + 1, 0
        in_file += b - a
    return data_file


def _encode(
    root: Path,
    frames: pd.DataFrame,
    datasets: list[Any],
    cameras: list[str],
    fps: int,
    cfg: LeRobotConfig,
    progress: Progress | None,
) -> tuple[list[dict[str, Any]], dict[str, list[NDArray[np.int64]]], tuple[int, int], str]:
    """Every camera's video, episode after episode, from the datasets' JPEGs (each ingest
    unit's image file read once). Returns each episode's video columns, each camera's pixel
    histograms per episode, the image size and the codec."""
    first = frames.iloc[0]
    picture = datasets[int(first["dataset"])].image(cameras[0], *first[KEY].tolist())
    size = (picture.shape[1], picture.shape[0])
    writers = {c: VideoWriter(root, camera_key(c), fps, size, cfg.crf) for c in cameras}
    images_of = UnitImages(cameras)
    videos: list[dict[str, Any]] = []
    histograms: dict[str, list[NDArray[np.int64]]] = {c: [] for c in cameras}
    if progress is not None:
        progress.start("export lerobot", len(frames))
    done = 0
    try:
        for _, episode in frames.groupby("episode", sort=False):
            video: dict[str, Any] = {}
            for c in cameras:
                video.update(writers[c].start_episode())
            for (index, key, unit), group in episode.groupby(
                ["dataset", "log", "unit"], sort=False
            ):
                images = images_of(datasets[int(index)].path, str(key), int(unit))
                for r in group["image_row"].to_numpy():
                    for c in cameras:
                        writers[c].add(decode_jpeg(bytes(images[c].iloc[int(r)])))
            for c in cameras:
                video.update(writers[c].end_episode())
                histograms[c].append(writers[c].histogram)
            videos.append(video)
            done += len(episode)
            if progress is not None:
                progress.update(done)
    finally:
        for w in writers.values():
            w.close()
    if progress is not None:
        progress.finish()
    return videos, histograms, size, writers[cameras[0]].codec


def _splits(frames: pd.DataFrame) -> dict[str, str]:
    """info.json's splits: each split's range of episode indices (train, then val, then test)."""
    episodes = frames.groupby("split", sort=False)["episode"].nunique()
    out, at = {}, 0
    for split in SPLITS:
        if split in episodes.index:
            out[split] = f"{at}:{at + int(episodes[split])}"
            at += int(episodes[split])
    return out


def _measured_rate(frames: pd.DataFrame) -> float | None:
    gaps = frames.groupby("episode")["timestamp_ns"].diff().dropna()
    return 1e9 / float(gaps.median()) if len(gaps) else None
