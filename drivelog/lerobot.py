"""LeRobot v3 datasets (LeRobot's codebase version 3.0): the layout, features, stats, videos.

    OUT/meta/info.json                               fps, features, splits, paths
    OUT/meta/stats.json                              per feature: min, max, mean, std, quantiles
    OUT/meta/tasks.parquet                           the task strings (index) and their task_index
    OUT/meta/episodes/chunk-000/file-000.parquet     one row per episode: where its frames are
    OUT/data/chunk-000/file-NNN.parquet              one row per frame
    OUT/videos/observation.images.CAMERA/chunk-000/file-NNN.mp4   the episodes in order

Frames are on LeRobot's clock: `timestamp` is frame_index / fps and every video frame sits at
that time. The original times are the `timestamp_ns` feature. See docs/lerobot.md.
"""

from __future__ import annotations

import importlib.util
import json
import os
import string
import warnings
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from drivelog.errors import DrivelogError

CODEBASE_VERSION = "v3.0"
INFO, STATS, TASKS = "meta/info.json", "meta/stats.json", "meta/tasks.parquet"
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = "data/" + CHUNK_FILE + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE + ".mp4"
EPISODES_PATH = "meta/episodes/" + CHUNK_FILE + ".parquet"
CHUNKS_SIZE, DATA_FILE_MB, VIDEO_FILE_MB = 1000, 100, 200  # LeRobot's defaults
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
#: The task string of each route command code (0 straight, 1 left, 2 right).
COMMAND_TASKS = ("go straight", "turn left", "turn right")
#: observation.state: those of these signals that every dataset of the export has.
STATE_SIGNALS = ("speed", "steering", "throttle", "brake", "yaw_rate")
#: action: the frame's expert speed and steering; over the next N frames, the motion plan.
ACTION = ("speed", "steering")
#: The per-frame scalar features and their dtypes (weight: float64, the balance weight exactly).
SCALAR_FEATURES = (
    ("command", "int64"),
    ("manoeuvre", "int64"),
    ("weight", "float64"),
    ("engaged", "int64"),
    ("intervention", "int64"),
    ("timestamp_ns", "int64"),
)
INDEX_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
#: Encoders in order of preference and the codec name LeRobot's info gives: SVT-AV1 is what
#: LeRobot writes by default; H.264 and MPEG-4 Part 2 are what its PyAV decoder also reads.
ENCODERS = (("libsvtav1", "av1"), ("libx264", "h264"), ("mpeg4", "mpeg4"))


class LeRobotError(DrivelogError):
    """A LeRobot dataset cannot be written or read."""


def need_lerobot_packages() -> None:
    """Refuse in one line where PyAV or pyarrow is missing (the `lerobot` extra)."""
    missing = [name for name in ("av", "pyarrow") if importlib.util.find_spec(name) is None]
    if missing:
        raise LeRobotError(
            f"LeRobot datasets need {' and '.join(missing)}: pip install 'drivelog[lerobot]'"
        )


def camera_key(camera: str) -> str:
    return f"observation.images.{camera}"


def chunk_and_file(n: int) -> dict[str, int]:
    """The n-th file of a kind as LeRobot numbers it: up to CHUNKS_SIZE files per chunk."""
    return {"chunk_index": n // CHUNKS_SIZE, "file_index": n % CHUNKS_SIZE}


def video_encoder() -> tuple[str, str]:
    """The first of ENCODERS that this PyAV has: (encoder, codec name)."""
    import av

    for encoder, codec in ENCODERS:
        if encoder in av.codecs_available:
            try:
                av.codec.Codec(encoder, "w")
            except (ValueError, av.error.FFmpegError):  # listed, but not an encoder here
                continue
            return encoder, codec
    raise LeRobotError("this PyAV has no AV1, H.264 or MPEG-4 encoder")


def vector_features(
    signals: list[str], window: int, position: tuple[str, str] | None
) -> dict[str, dict[str, Any]]:
    """The non-video features of a drivelog export."""
    state = [s for s in STATE_SIGNALS if s in signals]
    features: dict[str, dict[str, Any]] = {
        "observation.state": {"dtype": "float32", "shape": [len(state)], "names": state},
        "action": {"dtype": "float32", "shape": [len(ACTION)], "names": list(ACTION)},
    }
    if position is not None:
        features["observation.position"] = {
            "dtype": "float64",
            "shape": [2],
            "names": list(position),
        }
    if window:
        for key in ("observation.signal_window", "observation.signal_window_age"):
            features[key] = {"dtype": "float32", "shape": [window, len(signals)], "names": signals}
    for key, dtype in SCALAR_FEATURES:
        features[key] = {"dtype": dtype, "shape": [1], "names": None}
    return features


def video_feature(height: int, width: int, fps: int, codec: str) -> dict[str, Any]:
    return {
        "dtype": "video",
        "shape": [height, width, 3],
        "names": ["height", "width", "channels"],
        "info": {
            "video.height": height,
            "video.width": width,
            "video.codec": codec,
            "video.pix_fmt": "yuv420p",
            "video.is_depth_map": False,
            "video.fps": fps,
            "video.channels": 3,
            "has_audio": False,
        },
    }


def array_stats(values: NDArray[Any], axes: tuple[int, ...] = (0,)) -> dict[str, NDArray[Any]]:
    """LeRobot's statistics of one feature over `axes` (the frames, and a window's rows): min,
    max, mean, std, count (frames) and the quantiles, exact. NaN (a missing position fix) is
    left out of each; a column of NaN only has NaN statistics."""
    v = np.asarray(values, dtype=np.float64)
    if v.ndim == 1:
        v = v[:, None]
    kept = [v.shape[i] for i in range(v.ndim) if i not in axes]
    flat = np.moveaxis(v, axes, tuple(range(len(axes)))).reshape(-1, *kept)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns
        stats = {
            "min": np.nanmin(flat, axis=0),
            "max": np.nanmax(flat, axis=0),
            "mean": np.nanmean(flat, axis=0),
            "std": np.nanstd(flat, axis=0),
            "count": np.asarray([len(values)]),
        }
        quantiles = np.nanquantile(flat, QUANTILES, axis=0)
    for q, value in zip(QUANTILES, quantiles, strict=True):
        stats[f"q{round(q * 100):02d}"] = value
    return stats


def histogram_stats(histogram: NDArray[np.int64], frames: int) -> dict[str, NDArray[Any]]:
    """LeRobot's statistics of a camera from per-channel histograms of 8-bit pixel values
    (3, 256): exact, in [0, 1], shaped (3, 1, 1)."""
    levels = np.arange(256, dtype=np.float64) / 255.0
    total = histogram.sum(axis=1, keepdims=True).astype(np.float64)
    mean = (histogram * levels).sum(axis=1) / total[:, 0]
    var = (histogram * levels**2).sum(axis=1) / total[:, 0] - mean**2
    cumulative = np.cumsum(histogram, axis=1) / total
    present = histogram > 0
    stats = {
        "min": levels[present.argmax(axis=1)],
        "max": levels[255 - present[:, ::-1].argmax(axis=1)],
        "mean": mean,
        "std": np.sqrt(np.maximum(var, 0.0)),
    }
    for q in QUANTILES:
        stats[f"q{round(q * 100):02d}"] = levels[(cumulative >= q).argmax(axis=1)]
    out: dict[str, NDArray[Any]] = {k: v.reshape(3, 1, 1) for k, v in stats.items()}
    out["count"] = np.asarray([frames])
    return out


def to_json(stats: dict[str, dict[str, NDArray[Any]]]) -> dict[str, dict[str, Any]]:
    return {k: {name: np.asarray(v).tolist() for name, v in s.items()} for k, s in stats.items()}


class VideoWriter:
    """One camera's MP4 files: the frames of consecutive episodes at `fps`, every frame at
    frame / fps. A new file starts at an episode once the current one passes `file_mb`."""

    def __init__(
        self,
        root: Path,
        key: str,
        fps: int,
        size: tuple[int, int],
        crf: int,
        file_mb: float = VIDEO_FILE_MB,
    ) -> None:
        self.root, self.key, self.fps, self.size, self.crf = root, key, fps, size, crf
        self.encoder, self.codec = video_encoder()
        self.file_mb = file_mb
        self.files, self.frames = 0, 0
        self.container: Any = None
        self.stream: Any = None
        self.histogram = np.zeros((3, 256), np.int64)

    @property
    def path(self) -> Path:
        return self.root / VIDEO_PATH.format(video_key=self.key, **chunk_and_file(self.files - 1))

    def _open(self) -> None:
        import av

        self.files += 1
        self.frames = 0
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.container = av.open(str(self.path), "w")
        # LeRobot's settings: a key frame every 2 frames (fast random access), and SVT-AV1's
        # fastest preset.
        options = {"g": "2", "crf": str(self.crf)}
        if self.encoder == "libsvtav1":
            options["preset"] = "12"
        os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1's banner: errors only, unless asked
        self.stream = self.container.add_stream(self.encoder, rate=self.fps, options=options)
        self.stream.width, self.stream.height = self.size
        self.stream.pix_fmt = "yuv420p"

    def start_episode(self) -> dict[str, Any]:
        """Where the next episode goes: its file's chunk and index, and its start time."""
        if self.container is None or self.path.stat().st_size > self.file_mb * 1e6:
            self.close()
            self._open()
        self.histogram = np.zeros((3, 256), np.int64)
        where = chunk_and_file(self.files - 1)
        return {
            f"videos/{self.key}/chunk_index": where["chunk_index"],
            f"videos/{self.key}/file_index": where["file_index"],
            f"videos/{self.key}/from_timestamp": self.frames / self.fps,
        }

    def add(self, rgb: NDArray[np.uint8]) -> None:
        import av

        if (rgb.shape[1], rgb.shape[0]) != self.size:
            raise LeRobotError(
                f"{self.key}: an image of {rgb.shape[1]}x{rgb.shape[0]} among "
                f"{self.size[0]}x{self.size[1]} ones: the datasets' image sizes differ"
            )
        for channel in range(3):
            self.histogram[channel] += np.bincount(rgb[:, :, channel].ravel(), minlength=256)
        frame = av.VideoFrame.from_ndarray(rgb, format="rgb24")
        frame.pts, frame.time_base = self.frames, Fraction(1, self.fps)
        self.container.mux(self.stream.encode(frame))
        self.frames += 1

    def end_episode(self) -> dict[str, Any]:
        return {f"videos/{self.key}/to_timestamp": self.frames / self.fps}

    def close(self) -> None:
        """Flush the encoder and close the current file (if one is open)."""
        if self.container is not None:
            self.container.mux(self.stream.encode(None))
            self.container.close()
            self.container = None


def arrow_column(values: NDArray[Any], dtype: str) -> Any:
    """A feature's column as LeRobot stores it: a value per frame, a fixed-size list for a
    vector, a list of lists for a matrix (what `datasets` reads as Array2D)."""
    import pyarrow as pa

    v = np.ascontiguousarray(values, dtype=np.dtype(dtype))
    if v.ndim == 1:
        return pa.array(v)
    if v.ndim == 2:
        return pa.FixedSizeListArray.from_arrays(pa.array(v.ravel()), v.shape[1])
    n, rows, cols = v.shape
    inner = pa.ListArray.from_arrays(
        pa.array(np.arange(0, n * rows * cols + 1, cols, dtype=np.int32)), pa.array(v.ravel())
    )
    outer = np.arange(0, n * rows + 1, rows, dtype=np.int32)
    return pa.ListArray.from_arrays(pa.array(outer), inner)


def write_table(path: Path, columns: dict[str, Any]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table(columns), path, compression="snappy")


def write_rows(path: Path, rows: list[dict[str, Any]]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(rows), path, compression="snappy")


def write_tasks(path: Path, tasks: list[str]) -> None:
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pd.DataFrame({"task_index": np.arange(len(tasks), dtype=np.int64)}, index=tasks)
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pandas(table), path)


def read_info(root: Path) -> dict[str, Any]:
    """A LeRobot dataset's info.json, checked to be of codebase version 3.

    Raises:
        LeRobotError: no info.json, or another version.
    """
    path = root / INFO
    if not path.is_file():
        raise LeRobotError(f"{root}: not a LeRobot dataset (no {INFO})")
    try:
        info = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as err:
        raise LeRobotError(f"{path}: not JSON ({err})") from None
    if not isinstance(info, dict):
        raise LeRobotError(f"{path}: not a JSON object")
    version = str(info.get("codebase_version", ""))
    if not version.startswith("v3."):
        raise LeRobotError(
            f"{root}: a LeRobot dataset of codebase version {version or '?'}; drivelog reads "
            "v3.0 (LeRobot's convert_dataset_v21_to_v30 converts older ones)"
        )
    fps = info.get("fps")
    if isinstance(fps, bool) or not isinstance(fps, int) or not 1 <= fps <= 1000:
        raise LeRobotError(f"{path}: fps must be a whole number from 1 to 1000, got {fps!r:.40}")
    features = info.get("features")
    if not isinstance(features, dict) or not all(isinstance(f, dict) for f in features.values()):
        raise LeRobotError(f"{path}: features must be an object of feature objects")
    _check_template(path, str(info.get("video_path") or VIDEO_PATH))
    return info


#: The fields a LeRobot video path template may name: plain names, filled with plain values.
TEMPLATE_FIELDS = {"video_key", "chunk_index", "file_index"}


def _check_template(path: Path, template: str) -> None:
    """A video path template fills only TEMPLATE_FIELDS (no attribute or item access, which
    str.format would evaluate) and names a file inside the dataset."""
    try:
        fields = [name for _, name, _, _ in string.Formatter().parse(template) if name is not None]
    except ValueError as err:
        raise LeRobotError(
            f"{path}: video_path {template!r:.60} is not a template ({err})"
        ) from None
    for name in fields:
        if name not in TEMPLATE_FIELDS:
            raise LeRobotError(
                f"{path}: video_path names {{{name}}}; a template may name only "
                f"{', '.join(sorted(TEMPLATE_FIELDS))}"
            )
    inside(path.parent.parent, template.format(video_key="k", chunk_index=0, file_index=0))


def inside(root: Path, relative: str) -> Path:
    """`root / relative`, refused if it leaves `root` (`..`, an absolute path, a link out).

    Raises:
        LeRobotError: it leaves.
    """
    target = (root / relative).resolve()
    if not target.is_relative_to(root.resolve()):
        raise LeRobotError(f"{root}: {relative!r:.80} leads out of the dataset")
    return target


def is_drivelog_export(root: Any) -> bool:
    """Whether a folder is a LeRobot dataset that drivelog wrote (its info.json says so)."""
    try:
        info = json.loads((root / INFO).read_text())
    except (OSError, ValueError):
        return False
    return isinstance(info, dict) and isinstance(info.get("drivelog"), dict)


def read_columns(root: Path, keys: list[str]) -> dict[str, NDArray[Any]]:
    """The frames' values of `keys` from every data file, in `index` order: (frames, ...)
    arrays, a vector feature as (frames, n), a matrix as (frames, rows, columns)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    paths = sorted((root / "data").glob("*/*.parquet"))
    if not paths:
        raise LeRobotError(f"{root}: no data files under data/")
    tables = [pq.read_table(p, columns=[*keys, "index"]) for p in paths]
    table = pa.concat_tables(tables).sort_by("index")
    out: dict[str, NDArray[Any]] = {}
    for key in keys:
        column = table.column(key).combine_chunks()
        if hasattr(column, "storage"):  # an extension type (datasets' Array2D): its lists
            column = column.storage
        shape: list[int] = []
        while pa.types.is_list(column.type) or pa.types.is_fixed_size_list(column.type):
            sizes = np.diff(column.offsets.to_numpy()) if hasattr(column, "offsets") else None
            width = column.type.list_size if sizes is None else int(sizes[0]) if len(sizes) else 0
            shape.append(width)
            column = column.flatten()
        out[key] = column.to_numpy(zero_copy_only=False).reshape(len(table), *shape)
    return out


def read_episodes(root: Path) -> list[dict[str, Any]]:
    """The episodes' rows (without their stats), in episode_index order."""
    import pyarrow.parquet as pq

    paths = sorted((root / "meta" / "episodes").glob("*/*.parquet"))
    if not paths:
        raise LeRobotError(f"{root}: no episode files under meta/episodes/")
    rows: list[dict[str, Any]] = []
    for path in paths:
        names = [n for n in pq.read_schema(path).names if not n.startswith("stats/")]
        rows += pq.read_table(path, columns=names).to_pylist()
    return sorted(rows, key=lambda r: int(r["episode_index"]))


def read_tasks(root: Path) -> list[str]:
    """The task strings by task_index."""
    import pyarrow.parquet as pq

    table = pq.read_table(root / TASKS).to_pandas()
    if "task" in table.columns:  # a column rather than the index
        table = table.set_index("task")
    return [str(t) for t in table.sort_values("task_index").index]


class VideoFrames:
    """One camera's frames, file by file, read in order: the episodes of a file come one after
    another, so each file is decoded once, start to end."""

    def __init__(self, root: Path, info: dict[str, Any], key: str) -> None:
        self.root, self.key, self.fps = root, key, int(info["fps"])
        self.template = str(info.get("video_path") or VIDEO_PATH)
        self.opened: tuple[int, int] | None = None
        self.container: Any = None
        self.frames: Any = None

    def episode(self, episode: dict[str, Any]) -> list[NDArray[np.uint8]]:
        """The episode's frames as RGB arrays, `length` of them from its from_timestamp."""
        import av

        where = (
            int(episode[f"videos/{self.key}/chunk_index"]),
            int(episode[f"videos/{self.key}/file_index"]),
        )
        if where != self.opened:
            self.close()
            path = inside(
                self.root,
                self.template.format(video_key=self.key, chunk_index=where[0], file_index=where[1]),
            )
            try:
                self.container = av.open(str(path))
            except (OSError, av.error.FFmpegError) as err:
                raise LeRobotError(f"{path}: cannot be read as a video ({err})") from None
            stream = self.container.streams.video[0]
            self.frames = (
                (float(f.pts * stream.time_base), f) for f in self.container.decode(stream)
            )
            self.opened = where
        start = float(episode[f"videos/{self.key}/from_timestamp"]) - 0.5 / self.fps
        out: list[NDArray[np.uint8]] = []
        for seconds, frame in self.frames:
            if seconds < start:
                continue
            out.append(frame.to_ndarray(format="rgb24"))
            if len(out) == int(episode["length"]):
                return out
        raise LeRobotError(
            f"{self.key}: the video ends {int(episode['length']) - len(out)} frames before the "
            f"end of episode {episode['episode_index']}"
        )

    def close(self) -> None:
        if self.container is not None:
            self.container.close()
            self.container, self.opened = None, None
