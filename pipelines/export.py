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
    UnitImages,
)
from drivelog.errors import DrivelogError
from drivelog.export import (
    SPLITS,
    add_targets,
    command_onset,
    common_cameras,
    common_image_size,
    expert_frames,
    feature_stats,
    horizon_frames,
    load_datasets,
    near_takeover,
    train_and_val,
)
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


def _check(cfg: ExportConfig) -> None:
    """The settings a caller other than the command line (which checks ranges) may get wrong."""
    if not 0 <= cfg.val_fraction < 1 or not 0 < cfg.data_fraction <= 1:
        raise DrivelogError("--val-fraction must be in [0, 1) and --data-fraction in (0, 1]")
    if cfg.takeover_weight <= 0 or cfg.takeover_window_s < 0:
        raise DrivelogError("--takeover-weight must be above 0 and --takeover-window at least 0")


def _write_shards(
    tmp: StoragePath,
    manifest: dict[str, Any],
    splits: dict[str, pd.DataFrame],
    datasets: list[Any],
    cfg: ExportConfig,
    progress: Progress | None,
) -> None:
    """Every split's shards into the folder `tmp`, and the manifest last (its splits and schema
    filled in here)."""
    keep, targets = list(ROW_COLUMNS), target_columns(manifest["horizon_frames"])
    cameras = manifest["cameras"]
    tmp.mkdir(parents=True)
    for split in SPLITS:
        if split not in splits:
            continue
        rows = splits[split][[*keep, *targets, "dataset", *IMAGE_LOCATION, *PREVIOUS]]
        rows = rows.astype(ROW_TYPES)
        shards = (
            _write_split(tmp, split, rows, datasets, cameras, cfg, progress) if len(rows) else []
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


#: The stored types of the shards' row columns.
ROW_TYPES = {
    "command": np.int8,
    "manoeuvre": np.int32,
    "engaged": np.int8,
    "intervention": np.int8,
    "weight": np.float32,
    "speed": np.float32,
    "steering": np.float32,
}


def _splits(
    train_frames: pd.DataFrame, test_frames: pd.DataFrame | None, n: int, cfg: ExportConfig
) -> tuple[dict[str, pd.DataFrame], dict[str, Any]]:
    """The train and val rows (split by episode) and the test rows, each with its targets; and
    for the manifest, the frames dropped without a full horizon and those a policy drove.

    Raises:
        DrivelogError: no training frame has a full horizon.
    """
    train_frames, dropped = add_targets(train_frames, n)
    expert = (cfg.relabel, cfg.takeover_weight)
    train_frames, policy_frames = expert_frames(train_frames, n, *expert)
    fractions = (cfg.val_fraction, cfg.seed, cfg.data_fraction)
    splits = dict(zip(("train", "val"), train_and_val(train_frames, *fractions), strict=True))
    dropped_test, test_policy_frames = 0, dict[str, int]()
    if test_frames is not None:
        splits["test"], dropped_test = add_targets(test_frames, n)
        splits["test"], test_policy_frames = expert_frames(splits["test"], n, *expert)
    if len(splits["train"]) == 0:
        raise DrivelogError("no training frame has a full horizon in its episode")
    return splits, {
        "dropped_without_horizon": {"train_and_val": dropped, "test": dropped_test},
        "policy_frames": {"train_and_val": policy_frames, "test": test_policy_frames},
    }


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
    _check(cfg)
    atomic.refuse_unless_own(out, f"drivelog shards (no {MANIFEST} of them)", is_shards)
    allow = {"allow_unannotated": cfg.allow_unannotated}
    train_sets, train_frames, filled = load_datasets(train, 0, **allow)
    test_sets, test_frames, test_filled = (
        load_datasets(test, int(train_frames["episode"].max()) + 1, len(train), **allow)
        if test
        else ([], pd.DataFrame(), {})
    )
    cameras = common_cameras(train_sets + test_sets)
    image_size = common_image_size(train_sets + test_sets)
    n = horizon_frames(train_frames, cfg.horizon_s)
    for frames in (train_frames, test_frames) if test else (train_frames,):
        frames["near_takeover"] = near_takeover(frames, cfg.takeover_window_s)
    splits, counts = _splits(train_frames, test_frames if test else None, n, cfg)
    manifest: dict[str, Any] = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "drivelog_version": __version__,
        "config": asdict(cfg),
        "horizon_frames": n,
        "cameras": cameras,
        # The stored images' (width, height), where every dataset's is known.
        "image_size": image_size,
        "command_onset_m": command_onset(train_sets),
        "datasets": {
            "train": [d.identity() for d in train_sets],
            "test": [d.identity() for d in test_sets],
        },
        "filled_defaults": {"train": filled, "test": test_filled},
        **counts,
        "splits": {},
    }
    with atomic.atomic_path(out) as tmp:
        _write_shards(tmp, manifest, splits, train_sets + test_sets, cfg, progress)
    return ShardManifest.from_record(out, manifest)


def _schema(folder: StoragePath, manifest: dict[str, Any]) -> dict[str, str]:
    for split in manifest["splits"].values():
        if split["shards"]:
            pf = parquet_file(folder / split["shards"][0])
            return {name: str(dtype) for name, dtype in pf.dtypes.items()}
    return {}
