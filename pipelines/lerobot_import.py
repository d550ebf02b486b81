"""`drivelog import`: a LeRobot v3 dataset to a drivelog dataset (docs/lerobot.md).

The LeRobot dataset becomes one log of the drivelog dataset; each of its episodes an episode
and an image unit. Route commands (from `command`, or from drivelog's task strings) and
balance weights (`weight`) become the annotate-routes and balance tables, so the dataset can
be exported and trained on at once, or annotated and balanced again.
"""

from __future__ import annotations

import hashlib
import logging
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import simplejpeg

from drivelog import __version__, atomic
from drivelog.config import ImportConfig
from drivelog.dataset import (
    BALANCE,
    BALANCE_RECORD,
    FORMAT,
    FORMAT_VERSION,
    FRAMES,
    LOG_RECORD,
    LOGS,
    RECORD,
    ROUTES,
    ROUTES_RECORD,
    image_file,
    open_dataset,
    signal_file,
    write_parquet,
)
from drivelog.lerobot import (
    COMMAND_TASKS,
    INFO,
    STATE_SIGNALS,
    LeRobotError,
    VideoFrames,
    camera_key,
    need_lerobot_packages,
    read_columns,
    read_episodes,
    read_info,
    read_tasks,
)
from drivelog.profile import CAMERA_ROLES, VehicleConfig, load_profile
from drivelog.progress import Progress
from drivelog.records import fingerprint, read_json
from drivelog.routes import COMMANDS

log = logging.getLogger("drivelog.import")


EPISODE_GAP_NS = 3_600 * 10**9  # between episodes without their own times: an hour apart


def _is_import(path: Any) -> bool:
    record = read_json(path / RECORD)
    return isinstance(record, dict) and record.get("stage") == "import"


def _cameras(features: dict[str, Any], given: dict[str, str]) -> dict[str, str]:
    """Each camera role's video feature: as given, else drivelog's own keys."""
    videos = [k for k, f in features.items() if f.get("dtype") == "video"]
    has = f"it has {', '.join(videos) or 'no video'}"
    for role, key in given.items():
        if role not in CAMERA_ROLES:
            raise LeRobotError(f"--camera {role}={key}: a role is one of {', '.join(CAMERA_ROLES)}")
        if key not in videos:
            raise LeRobotError(f"--camera {role}={key}: no such video feature ({has})")
    cameras = dict(given) or {r: camera_key(r) for r in CAMERA_ROLES if camera_key(r) in videos}
    if "front" not in cameras:
        raise LeRobotError(
            f"no video feature for the front camera ({has}): give --camera front=KEY"
        )
    return cameras


def _signals(features: dict[str, Any], given: dict[str, str]) -> dict[str, tuple[str, int]]:
    """Each signal's feature and index: as given (FEATURE or FEATURE:INDEX, INDEX a number or
    one of the feature's names), else the vector feature whose names hold it."""
    out: dict[str, tuple[str, int]] = {}
    for name, spec in given.items():
        key, _, index = spec.partition(":")
        if name not in STATE_SIGNALS:
            raise LeRobotError(
                f"--signal {name}={spec}: a signal is one of {', '.join(STATE_SIGNALS)}"
            )
        if key not in features:
            raise LeRobotError(f"--signal {name}={spec}: no feature {key}")
        names = features[key].get("names") or []
        size = int(np.prod(features[key].get("shape") or [1]))
        position = names.index(index) if index in names else int(index) if index.isdigit() else -1
        if index and not 0 <= position < size:
            raise LeRobotError(f"--signal {name}={spec}: {key} has no {index!r} ({size} values)")
        out[name] = (key, max(position, 0))
    for key, feature in features.items():
        if not key.startswith("observation.") or feature.get("dtype") not in ("float32", "float64"):
            continue
        names = feature.get("names")
        if isinstance(names, list) and len(feature.get("shape", [])) == 1:
            for i, n in enumerate(names):
                if n in STATE_SIGNALS and n not in out:
                    out[n] = (key, i)
    missing = [n for n in ("speed", "steering") if n not in out]
    if missing:
        raise LeRobotError(
            f"no feature names {' or '.join(missing)}: give --signal speed=FEATURE:INDEX and "
            "--signal steering=FEATURE:INDEX"
        )
    return out


def _profile(info: dict[str, Any], cfg: ImportConfig) -> dict[str, Any]:
    if cfg.profile is not None:
        return load_profile(Path(cfg.profile)).to_dict()
    saved = info.get("drivelog", {}).get("profile")
    if isinstance(saved, dict) and "vehicle" in saved:
        return saved
    log.warning("no vehicle profile: dead reckoning takes the default vehicle; --profile gives one")
    return {"vehicle": asdict(VehicleConfig())}


#: Columns a LeRobot dataset may hold beyond LeRobot's own: read where they are there.
OPTIONAL_COLUMNS = (
    "timestamp_ns",
    "command",
    "manoeuvre",
    "weight",
    "engaged",
    "intervention",
    "observation.position",
    "observation.signal_window",
    "observation.signal_window_age",
)


def _frames(
    data: dict[str, np.ndarray], features: dict[str, Any], signals: dict[str, tuple[str, int]]
) -> pd.DataFrame:
    """The frame table of the dataset's rows: episode, frame, time, the state signals, the
    position, who drove (where any frame was driven), and where each frame's images lie."""
    n = len(data["timestamp"])
    episode = data["episode_index"].reshape(n).astype(np.int32)
    frame = data["frame_index"].reshape(n).astype(np.int32)
    frames = pd.DataFrame({"log_episode": episode, "frame": frame})
    if "timestamp_ns" in data:
        frames["timestamp_ns"] = data["timestamp_ns"].reshape(n).astype(np.int64)
    else:
        seconds = data["timestamp"].reshape(n).astype(np.float64)
        frames["timestamp_ns"] = (
            episode.astype(np.int64) * EPISODE_GAP_NS + np.round(seconds * 1e9)
        ).astype(np.int64)
    for name in STATE_SIGNALS:
        if name in signals:
            key, index = signals[name]
            values = data[key]
            frames[name] = (values[:, index] if values.ndim == 2 else values).astype(np.float64)
    if "observation.position" in data:
        names = features["observation.position"].get("names") or ["x", "y"]
        for i, name in enumerate(("lat", "lon") if names == ["lat", "lon"] else ("x", "y")):
            frames[name] = data["observation.position"][:, i].astype(np.float64)
    engaged = data.get("engaged", np.zeros(n)).reshape(n)
    intervention = data.get("intervention", np.full(n, -1)).reshape(n)
    if (engaged > 0).any() or (intervention >= 0).any():
        frames["engaged"], frames["intervention"] = (
            engaged.astype(float),
            intervention.astype(float),
        )
    frames["unit"] = episode
    frames["image_row"] = frame
    return frames


@atomic.writes_to("out", "import", inputs=("source",))
def run_import(
    source: Path, out: Path, cfg: ImportConfig | None = None, progress: Progress | None = None
) -> dict[str, Any]:
    """Read the LeRobot v3 dataset `source` into a new drivelog dataset `out`; its record.

    Raises:
        DrivelogError: not a LeRobot v3 dataset, features that do not map, a damaged video, or
            an output that is not drivelog's.
    """
    need_lerobot_packages()
    cfg = cfg or ImportConfig()
    info = read_info(source)
    features: dict[str, Any] = info["features"]
    cameras = _cameras(features, cfg.cameras)
    signals = _signals(features, cfg.signals)
    atomic.refuse_unless_own(
        out, "a dataset of drivelog import (no dataset.json of one)", _is_import
    )
    extra = [k for k in OPTIONAL_COLUMNS if k in features]
    keys = sorted({k for k, _ in signals.values()} | {"timestamp", "frame_index", "episode_index"})
    data = read_columns(source, [*keys, "task_index", *extra])
    episodes = read_episodes(source)
    frames = _frames(data, features, signals)
    key = (
        f"{source.resolve().name}-{hashlib.sha256(str(source.resolve()).encode()).hexdigest()[:8]}"
    )
    with atomic.atomic_path(out) as tmp:
        tmp.mkdir(parents=True)
        _write_images(tmp, key, source, info, cameras, episodes, frames, cfg, progress)
        if "observation.signal_window" in data:
            _write_samples(tmp, key, features, frames, data)
        record = _write_dataset(tmp, key, source, info, cameras, frames, cfg)
        _write_stages(tmp, info, data, frames, read_tasks(source))
    return record


def _write_images(
    root: Path,
    key: str,
    source: Path,
    info: dict[str, Any],
    cameras: dict[str, str],
    episodes: list[dict[str, Any]],
    frames: pd.DataFrame,
    cfg: ImportConfig,
    progress: Progress | None,
) -> None:
    """Each episode's frames of every camera as JPEGs: one image unit per episode."""
    videos = {role: VideoFrames(source, info, k) for role, k in cameras.items()}
    times = frames.groupby("log_episode")["timestamp_ns"]
    if progress is not None:
        progress.start("import", len(frames))
    done = 0
    try:
        for episode in episodes:
            e = int(episode["episode_index"])
            table: dict[str, Any] = {"timestamp_ns": times.get_group(e).to_numpy()}
            for role, video in videos.items():
                table[role] = [
                    simplejpeg.encode_jpeg(rgb, cfg.jpeg_quality, colorspace="RGB")
                    for rgb in video.episode(episode)
                ]
            write_parquet(root / image_file(key, e), pd.DataFrame(table), binary=tuple(videos))
            done += int(episode["length"])
            if progress is not None:
                progress.update(done)
    finally:
        for video in videos.values():
            video.close()
    if progress is not None:
        progress.finish()


def _write_samples(
    root: Path, key: str, features: dict[str, Any], frames: pd.DataFrame, data: dict[str, Any]
) -> None:
    """The raw signal samples that the frames' windows hold, each once (a sample lies in
    several frames' windows; its time comes back within a microsecond)."""
    names = features["observation.signal_window"].get("names") or []
    t = frames["timestamp_ns"].to_numpy(np.int64)
    parts = []
    for s, name in enumerate(names):
        ages = data["observation.signal_window_age"][:, :, s].astype(np.float64)
        values = data["observation.signal_window"][:, :, s].astype(np.float64)
        sample_t = (t[:, None] - np.round(ages * 1e9)).astype(np.int64).ravel()
        order = np.argsort(sample_t, kind="stable")
        sample_t, sample_v = sample_t[order], values.ravel()[order]
        valid = np.isfinite(sample_v)
        sample_t, sample_v = sample_t[valid], sample_v[valid]
        fresh = np.r_[True, np.diff(sample_t) > 1_000] if len(sample_t) else np.zeros(0, bool)
        parts.append(
            pd.DataFrame(
                {"signal": name, "timestamp_ns": sample_t[fresh], "value": sample_v[fresh]}
            )
        )
    write_parquet(root / signal_file(key, 0), pd.concat(parts, ignore_index=True))


def _write_dataset(
    root: Path,
    key: str,
    source: Path,
    info: dict[str, Any],
    cameras: dict[str, str],
    frames: pd.DataFrame,
    cfg: ImportConfig,
) -> dict[str, Any]:
    episodes = int(frames["log_episode"].max()) + 1 if len(frames) else 0
    log_record = {
        "log": str(source.resolve()),
        "key": key,
        "fingerprint": fingerprint(source / INFO),
        "front_frames": len(frames),
        "kept_frames": len(frames),
        "episodes": episodes,
        "dropped": {},
        "nan_samples": {},
        "missing_labels": {},
        "units": episodes,
        "damage": None,
    }
    write_parquet(root / LOGS / key / FRAMES, frames)
    atomic.write_json(root / LOGS / key / LOG_RECORD, log_record)
    table = frames.rename(columns={"log_episode": "episode"})
    table.insert(len(table.columns) - 2, "log", key)
    write_parquet(root / FRAMES, table)
    record = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "drivelog_version": __version__,
        "stage": "import",
        "config": {
            "source": str(source.resolve()),
            "lerobot": {"codebase_version": info["codebase_version"], "fps": info["fps"]},
            "import": asdict(cfg),
            "profile": _profile(info, cfg),
        },
        "cameras": [r for r in CAMERA_ROLES if r in cameras],
        "labels": {"kinds": [], "segmentation_classes": 0},
        "columns": list(table.columns),
        "inputs": [log_record["fingerprint"]],
        "logs": {key: log_record},
        "failed": {},
        "tracebacks": {},
        "counts": {
            "logs": 1,
            "front_frames": len(frames),
            "kept_frames": len(frames),
            "episodes": episodes,
            "dropped": {},
        },
    }
    atomic.write_json(root / RECORD, record)
    return record


def _write_stages(
    root: Path,
    info: dict[str, Any],
    data: dict[str, Any],
    frames: pd.DataFrame,
    tasks: list[str],
) -> None:
    """The route commands and weights the LeRobot dataset carries, as the annotate-routes and
    balance tables (made from this very dataset, so that it reads them at once)."""
    dataset = open_dataset(root)
    n = len(frames)
    keys = frames[["log_episode", "frame"]].rename(columns={"log_episode": "episode"})
    # drivelog's own export fills a command or weight that no dataset had: none to import.
    filled = info.get("drivelog", {}).get("filled_defaults", {})
    filled_all = {
        name: bool(filled) and sum(int(p.get(name, 0)) for p in filled.values()) >= n
        for name in ("command", "weight")
    }
    command = None
    if "command" in data and not filled_all["command"]:
        command = data["command"].reshape(n)
    elif all(t in COMMAND_TASKS for t in tasks) and not filled_all["command"]:
        command = np.asarray([COMMAND_TASKS.index(tasks[i]) for i in data["task_index"].reshape(n)])

    def write(stage: str, files: tuple[str, str], columns: dict[str, Any], **facts: Any) -> None:
        config = {"source": "lerobot"}
        record = {
            "stage": stage,
            "drivelog_version": __version__,
            "config": config,
            "stage_sha256": dataset.stage_sha(config),
            **facts,
        }
        dataset.write_stage(files[0], keys.assign(**columns), files[1], record)

    if command is not None:
        manoeuvre = data["manoeuvre"].reshape(n) if "manoeuvre" in data else np.full(n, -1)
        write(
            "annotate-routes",
            (ROUTES, ROUTES_RECORD),
            {"command": command.astype(np.int8), "manoeuvre": manoeuvre.astype(np.int32)},
            frames={t: int((command == i).sum()) for i, t in enumerate(COMMANDS)},
        )
    if "weight" in data and not filled_all["weight"]:
        weight = data["weight"].reshape(n).astype(np.float64)
        write(
            "balance",
            (BALANCE, BALANCE_RECORD),
            {"weight": weight},
            frames=n,
            total_weight=float(weight.sum()),
        )
