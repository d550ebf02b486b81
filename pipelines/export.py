"""`drivelog export`: datasets to train/val/test Parquet shards and a manifest."""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from dataclasses import asdict
from typing import Any

import numpy as np
import pandas as pd

from drivelog import __version__, atomic
from drivelog.config import ExportConfig
from drivelog.dataset import (
    IMAGE_LOCATION,
    ROUTES_RECORD,
    STAGE_MAKERS,
    UnitImages,
    open_dataset,
)
from drivelog.errors import DrivelogError
from drivelog.export import (
    SPLITS,
    add_targets,
    earliest_fraction,
    expert_frames,
    feature_stats,
    horizon_frames,
    near_takeover,
    previous_frame,
    takeovers,
    validation_episodes,
)
from drivelog.profile import CAMERA_ROLES
from drivelog.progress import Progress
from drivelog.shards import (
    FLOW_SOURCE,
    FORMAT,
    FORMAT_VERSION,
    MANIFEST,
    ROW_COLUMNS,
    ShardManifest,
    ShardWriter,
    is_shards,
    target_columns,
)
from drivelog.storage import StoragePath, parquet_file

log = logging.getLogger("drivelog.export")

PREVIOUS = ("previous_unit", "previous_row")  # where each row's previous front frame is


def unannotated(dataset: Any) -> list[str]:
    """What a dataset's later stages lack, in words naming the command that makes each."""
    missing = []
    for table, state in dataset.not_current().items():
        command, what = STAGE_MAKERS[table]
        made = {
            "none": "none",
            "stale": "made before its last ingest",
            "routes changed": "balanced within commands annotated again since",
        }[state]
        missing.append(f"{what}: {made} (drivelog {command} {dataset.path})")
    return missing


def load_datasets(
    paths: Sequence[StoragePath],
    first_episode: int,
    first_index: int = 0,
    *,
    allow_unannotated: bool = False,
) -> tuple[list[Any], pd.DataFrame, dict[str, int]]:
    """Datasets' frames with commands and weights, episodes renumbered to be unique.

    Raises:
        DrivelogError: a dataset without current route commands or balance weights, unless
            `allow_unannotated` (its frames are then straight, of weight 1, and counted).
    """
    datasets, tables = [], []
    filled = {"command": 0, "manoeuvre": 0, "weight": 0, "engaged": 0, "intervention": 0}
    for index, path in enumerate(paths, start=first_index):
        dataset = open_dataset(path)
        missing = unannotated(dataset)
        if missing and not allow_unannotated:
            raise DrivelogError(
                f"{path}: {'; '.join(missing)}; run what it names, or pass --allow-unannotated "
                "to export its frames as straight, of weight 1"
            )
        frames = dataset.frames()
        for column, default in (("command", 0), ("manoeuvre", -1), ("weight", 1.0)):
            if column not in frames:
                frames[column] = default
                filled[column] += len(frames)
        frames["dataset"] = index
        frames = previous_frame(frames)
        # Who drove: a person, in logs that do not say (demonstrations); where a log marks
        # only `engaged`, its takeovers are where it turns 0.
        if "engaged" not in frames:
            frames["engaged"] = 0.0
            filled["engaged"] += len(frames)
        if "intervention" not in frames:
            frames["intervention"] = takeovers(frames)
            filled["intervention"] += len(frames)
        frames["episode"] = frames["episode"] + first_episode
        first_episode = int(frames["episode"].max()) + 1 if len(frames) else first_episode
        datasets.append(dataset)
        tables.append(frames)
    return datasets, pd.concat(tables, ignore_index=True), filled


def command_onset(datasets: list[Any]) -> float | None:
    """How far before a turn the datasets' route commands come on (annotate-routes'
    `lookahead_m`), None where none is annotated. A command must mean one thing in one training
    set, so datasets annotated with different onsets are refused."""
    onsets = set()
    for dataset in datasets:
        record = dataset.stage_record(ROUTES_RECORD)
        # Commands that came from elsewhere (drivelog import) have no onset of ours to say.
        onset = (record or {}).get("config", {}).get("lookahead_m")
        if onset is not None:
            onsets.add(float(onset))
    if len(onsets) > 1:
        shown = ", ".join(f"{v:g} m" for v in sorted(onsets))
        raise DrivelogError(
            f"the datasets' route commands come on at different distances before a turn "
            f"({shown}): run drivelog annotate-routes on them with one --lookahead"
        )
    return onsets.pop() if onsets else None


def _image_size(datasets: list[Any]) -> list[int] | None:
    sizes = {d.image_size for d in datasets}
    return list(sizes.pop()) if len(sizes) == 1 and None not in sizes else None


def common_cameras(datasets: list[Any]) -> list[str]:
    """The camera roles every dataset has; the front camera among them."""
    blind = [str(d.path) for d in datasets if not d.cameras]
    if blind:
        raise DrivelogError(
            f"{', '.join(blind)}: ingested without cameras (a profile with [clock] rate_hz), so "
            "there is no image to export; annotate-routes, balance, stats and view read it"
        )
    cameras = [c for c in CAMERA_ROLES if all(c in d.cameras for d in datasets)]
    if "front" not in cameras:
        raise DrivelogError("the datasets share no front camera")
    return cameras


def _write_split(
    folder: StoragePath,
    split: str,
    rows: pd.DataFrame,
    datasets: list[Any],
    cameras: list[str],
    cfg: ExportConfig,
    progress: Progress | None,
) -> list[str]:
    """Attach each row's JPEGs (read once per ingest unit) and write the split's shards.

    With cfg.flow, also the front JPEG of the frame before (which may lie in the unit before).
    """
    jpeg_columns = [*cameras, *([FLOW_SOURCE] if cfg.flow else [])]
    writer = ShardWriter(folder, split, jpeg_columns, cfg.shard_mb, cfg.rows_per_group)
    if progress is not None:
        progress.start(f"export {split}", len(rows))
    done = 0
    images_of = UnitImages(cameras)

    def unit_images(index: int, log: str, unit: int) -> pd.DataFrame:
        return images_of(datasets[index].path, log, unit)

    extra = [*IMAGE_LOCATION, "dataset", *PREVIOUS]
    for (index, log, unit), group in rows.groupby(["dataset", "log", "unit"], sort=False):
        images = unit_images(int(index), str(log), int(unit))
        part = group.drop(columns=extra).reset_index(drop=True)
        picked = images.iloc[group["image_row"].to_numpy()].reset_index(drop=True)
        for camera in cameras:
            part[camera] = [bytes(b) for b in picked[camera]]
        if cfg.flow:
            part[FLOW_SOURCE] = [
                bytes(unit_images(int(index), str(log), int(u))["front"].iloc[int(r)])
                for u, r in zip(group["previous_unit"], group["previous_row"], strict=True)
            ]
        writer.add(part)
        done += len(group)
        if progress is not None:
            progress.update(done)
    writer.flush()
    if progress is not None:
        progress.finish()
    return writer.shards


@atomic.writes_to("out", "export", inputs=("train", "test"))
def run_export(
    train: Sequence[StoragePath],
    out: StoragePath,
    test: Sequence[StoragePath] | None = None,
    cfg: ExportConfig | None = None,
    progress: Progress | None = None,
) -> ShardManifest:
    """Export datasets to SHARDS (train and val from `train`, test from `test`); the manifest.

    Raises:
        DrivelogError: no training dataset, a dataset that cannot be read, or nothing to export.
    """
    cfg = cfg or ExportConfig()
    test = test or []
    if not train:
        raise DrivelogError("no training dataset given")
    if not 0 <= cfg.val_fraction < 1 or not 0 < cfg.data_fraction <= 1:
        raise DrivelogError("--val-fraction must be in [0, 1) and --data-fraction in (0, 1]")
    if cfg.takeover_weight <= 0 or cfg.takeover_window_s < 0:
        raise DrivelogError("--takeover-weight must be above 0 and --takeover-window at least 0")
    atomic.refuse_unless_own(out, f"drivelog shards (no {MANIFEST} of them)", is_shards)
    allow = {"allow_unannotated": cfg.allow_unannotated}
    train_sets, train_frames, filled = load_datasets(train, 0, **allow)
    test_sets, test_frames, test_filled = (
        load_datasets(test, int(train_frames["episode"].max()) + 1, len(train), **allow)
        if test
        else ([], pd.DataFrame(), {})
    )
    cameras = common_cameras(train_sets + test_sets)
    n = horizon_frames(train_frames, cfg.horizon_s)
    for frames in (train_frames, test_frames) if test else (train_frames,):
        frames["near_takeover"] = near_takeover(frames, cfg.takeover_window_s)
    train_frames, dropped = add_targets(train_frames, n)
    expert = (cfg.relabel, cfg.takeover_weight)
    train_frames, policy_frames = expert_frames(train_frames, n, *expert)
    val = validation_episodes(train_frames["episode"].to_numpy(), cfg.val_fraction, cfg.seed)
    if cfg.val_fraction > 0 and not val:
        log.warning(
            "only one training episode: the validation split is empty (splits are by episode)"
        )
    is_val = train_frames["episode"].isin(val)
    splits = {
        "train": earliest_fraction(train_frames[~is_val], cfg.data_fraction),
        "val": train_frames[is_val],
    }
    dropped_test, test_policy_frames = 0, dict[str, int]()
    if test:
        splits["test"], dropped_test = add_targets(test_frames, n)
        splits["test"], test_policy_frames = expert_frames(splits["test"], n, *expert)
    if len(splits["train"]) == 0:
        raise DrivelogError("no training frame has a full horizon in its episode")
    keep = list(ROW_COLUMNS)
    targets = target_columns(n)
    manifest: dict[str, Any] = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "drivelog_version": __version__,
        "config": asdict(cfg),
        "horizon_frames": n,
        "cameras": cameras,
        # The stored images' (width, height), where every dataset's is the same.
        "image_size": _image_size(train_sets + test_sets),
        "command_onset_m": command_onset(train_sets),
        "datasets": {
            "train": [d.identity() for d in train_sets],
            "test": [d.identity() for d in test_sets],
        },
        "filled_defaults": {"train": filled, "test": test_filled},
        "dropped_without_horizon": {"train_and_val": dropped, "test": dropped_test},
        "policy_frames": {"train_and_val": policy_frames, "test": test_policy_frames},
        "splits": {},
    }
    with atomic.atomic_path(out) as tmp:
        tmp.mkdir(parents=True)
        for split in SPLITS:
            if split not in splits:
                continue
            rows = splits[split][[*keep, *targets, "dataset", *IMAGE_LOCATION, *PREVIOUS]]
            rows = rows.astype(
                {
                    "command": np.int8,
                    "manoeuvre": np.int32,
                    "engaged": np.int8,
                    "intervention": np.int8,
                    "weight": np.float32,
                    "speed": np.float32,
                    "steering": np.float32,
                }
            )
            shards = (
                _write_split(tmp, split, rows, train_sets + test_sets, cameras, cfg, progress)
                if len(rows)
                else []
            )
            manifest["splits"][split] = {
                "rows": len(rows),
                "episodes": int(rows["episode"].nunique()),
                "shards": shards,
                "stats": feature_stats(rows, ["speed", "steering", "weight", "command", *targets]),
            }
        manifest["schema"] = _schema(tmp, manifest)
        manifest["columns"] = list(manifest["schema"])
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
    return ShardManifest.from_record(out, manifest)


def _schema(folder: StoragePath, manifest: dict[str, Any]) -> dict[str, str]:
    for split in manifest["splits"].values():
        if split["shards"]:
            pf = parquet_file(folder / split["shards"][0])
            return {name: str(dtype) for name, dtype in pf.dtypes.items()}
    return {}
