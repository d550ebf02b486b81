"""The dataset format: a frame table and camera images as Parquet (fastparquet), with a record.

    DATASET/
      dataset.json              the record: format, profile, inputs, counts, drops by reason
      frames.parquet            every kept frame of every log (global episode ids)
      logs/KEY/record.json      one log's record: its fingerprint, counts and drops
      logs/KEY/frames.parquet   that log's frames (episode ids local to the log)
      logs/KEY/images/NNNNN.parquet   its images, one file per ingest unit (about 20 s)
      logs/KEY/signals/NNNNN.parquet  its signals' raw samples at their own rates, per unit

Later stages add their own tables beside frames.parquet, keyed by (episode, frame), and
`Dataset.frames()` joins them. See docs/dataset.md.
"""

from __future__ import annotations

import json
import logging
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from drivelog import atomic
from drivelog.errors import DrivelogError
from drivelog.images import decode_jpeg, jpeg_size
from drivelog.records import config_hash, files_hash, read_json
from drivelog.storage import StoragePath, as_path, parquet_file, write_parquet_file

log = logging.getLogger(__name__)

FORMAT = "drivelog-dataset"
FORMAT_VERSION = 1
RECORD = "dataset.json"
FRAMES = "frames.parquet"
#: Later stages' tables and records, keyed by (episode, frame); `frames()` joins the tables.
BALANCE, BALANCE_RECORD = "balance.parquet", "balance.json"
ROUTES, ROUTES_RECORD = "routes.parquet", "routes.json"
STAGE_TABLES = (
    (ROUTES, ROUTES_RECORD, ("command", "manoeuvre")),
    (BALANCE, BALANCE_RECORD, ("weight",)),
)
#: The command that makes each later stage's table, and what the table holds, in words.
STAGE_MAKERS = {ROUTES: ("annotate-routes", "route commands"), BALANCE: ("balance", "weights")}
LOGS = "logs"
#: Each log's record in LOGS/<key>/: what ingest read and wrote of it (skip and resume).
LOG_RECORD = "record.json"
KEY = ["episode", "frame"]
#: Where a frame's images are: its log's folder, the ingest unit's image file, the row in it.
IMAGE_LOCATION = ("log", "unit", "image_row")


class DatasetError(DrivelogError):
    """A dataset folder is missing, incomplete or of another format version."""


def write_parquet(path: StoragePath, table: pd.DataFrame, *, binary: tuple[str, ...] = ()) -> None:
    """Write a table atomically with fastparquet; `binary` columns hold bytes (JPEGs)."""
    with atomic.atomic_path(path) as tmp:
        write_parquet_file(
            tmp,
            table,
            compression="UNCOMPRESSED" if binary else "ZSTD",
            object_encoding={c: "bytes" for c in binary} or "infer",
            write_index=False,
            stats=False if binary else "auto",
        )


def read_parquet(path: StoragePath, columns: list[str] | None = None) -> pd.DataFrame:
    return parquet_file(path).to_pandas(columns=columns)


def label_column(kind: str) -> str:
    """The image column of the front camera's label of `kind` (depth, segmentation, flow)."""
    return f"front_{kind}"


#: Where synth's optical-flow label is: the flow from the frame before to this one.
FLOW_LABEL = label_column("flow")


def image_file(log_key: str, unit: int) -> str:
    """The image file of one ingest unit, relative to the dataset folder."""
    return f"{LOGS}/{log_key}/images/{unit:05d}.parquet"


def signal_file(log_key: str, unit: int) -> str:
    """The raw signal samples of one ingest unit, relative to the dataset folder."""
    return f"{LOGS}/{log_key}/signals/{unit:05d}.parquet"


SignalSamples = dict[str, tuple[NDArray[np.int64], NDArray[np.float64]]]


class UnitImages:
    """The stored images of ingest units, read a whole unit file at a time.

    Readers walk frames in (episode, frame) order, so rows come unit by unit: each unit's file
    is read once. The last `keep` units stay in memory (2: a row's previous frame may lie in
    the unit before).
    """

    def __init__(self, cameras: list[str], keep: int = 2) -> None:
        self.cameras, self.keep = cameras, keep
        self.units: dict[tuple[str, str, int], pd.DataFrame] = {}

    def __call__(self, dataset: StoragePath, log_key: str, unit: int) -> pd.DataFrame:
        key = (str(dataset), log_key, unit)
        if key not in self.units:
            if len(self.units) >= self.keep:
                self.units.pop(next(iter(self.units)))
            self.units[key] = read_parquet(dataset / image_file(log_key, unit), self.cameras)
        return self.units[key]


class Dataset:
    """A dataset written by `drivelog ingest`; open one with `open_dataset`."""

    def __init__(self, path: StoragePath) -> None:
        self.path = path
        record_path = path / RECORD
        self.record_path = record_path
        if not record_path.is_file():
            raise DatasetError(f"{path}: not a drivelog dataset (no {RECORD}); run drivelog ingest")
        record = json.loads(record_path.read_text())
        if record.get("format") != FORMAT or record.get("format_version") != FORMAT_VERSION:
            raise DatasetError(
                f"{path}: dataset format {record.get('format')} v{record.get('format_version')}; "
                f"this drivelog reads {FORMAT} v{FORMAT_VERSION}: ingest again"
            )
        self.record: dict[str, Any] = record

    def image_files(self) -> list[StoragePath]:
        """Every ingest unit's image file, by log key and unit."""
        found = (self.path / LOGS).glob("*/images/*.parquet")
        return sorted(found, key=lambda p: tuple(p.parts))

    @property
    def cameras(self) -> list[str]:
        return list(self.record["cameras"])

    @cached_property
    def image_size(self) -> tuple[int, int] | None:
        """(width, height) of the stored images: the profile's [images], else (an imported
        dataset) its first image's; None without cameras or frames."""
        if not self.cameras:
            return None
        images = self.record.get("config", {}).get("profile", {}).get("images")
        if isinstance(images, dict) and {"width", "height"} <= images.keys():
            return int(images["width"]), int(images["height"])
        if not len(self._frames):
            return None
        first = self._frames.iloc[0]
        return jpeg_size(
            self.image_bytes(self.cameras[0], int(first["episode"]), int(first["frame"]))
        )

    @property
    def labels(self) -> list[str]:
        """The front camera's label kinds the dataset holds (depth, segmentation)."""
        return list(self.record.get("labels", {}).get("kinds", []))

    @property
    def segmentation_classes(self) -> int:
        return int(self.record.get("labels", {}).get("segmentation_classes", 0))

    @cached_property
    def _frames(self) -> pd.DataFrame:
        return read_parquet(self.path / FRAMES)

    def stage_sha(self, config: Any) -> str:
        """What ties a later stage's outputs to its configuration and to this very dataset."""
        return config_hash({"config": config, "dataset": self._record_sha})

    def stage_record(self, name: str) -> dict[str, Any] | None:
        """A later stage's record, if it was made from this very dataset (else None)."""
        record = read_json(self.path / name)
        if not isinstance(record, dict):
            return None
        return (
            record if record.get("stage_sha256") == self.stage_sha(record.get("config")) else None
        )

    def current_stage(self, table: str, record: str, config: Any) -> dict[str, Any] | None:
        """A later stage's record if its table is there and it was made with `config` from this
        dataset: the stage need not run again. Else None."""
        old = self.stage_record(record)
        if old is None or old["stage_sha256"] != self.stage_sha(config):
            return None
        return old if (self.path / table).is_file() else None

    def identity(self) -> dict[str, Any]:
        """What a shard manifest says of a dataset it was made from: its path, the hash of its
        record, and the stage hashes of the route commands and weights it had then (None where
        absent), so that a reader can tell shards whose datasets changed since."""
        stages = {}
        for name, record in (("routes", ROUTES_RECORD), ("balance", BALANCE_RECORD)):
            made = self.stage_record(record)
            stages[f"{name}_sha256"] = made["stage_sha256"] if made is not None else None
        return {"path": str(self.path.resolve()), "sha256": self._record_sha, **stages}

    def not_current(self) -> dict[str, str]:
        """Each later stage's table that this dataset lacks, with why: "none" (the stage never
        ran), "stale" (it ran on the dataset before its last ingest) or "routes changed" (weights
        balanced within each command, from route commands annotated again since)."""
        records = {table: self.stage_record(record) for table, record, _ in STAGE_TABLES}
        missing = {
            table: "stale" if (self.path / table).is_file() else "none"
            for table, record in records.items()
            if record is None
        }
        made_from = (records[BALANCE] or {}).get("config", {}).get("routes_sha256", False)
        if made_from is not False and made_from != (records[ROUTES] or {}).get("stage_sha256"):
            missing[BALANCE] = "routes changed"  # balanced within commands annotated again since
        return missing

    def write_stage(self, table: str, frames: pd.DataFrame, record: str, data: Any) -> None:
        """Write a later stage's table, then its record: a record is there only for a whole
        table, and both are written atomically."""
        write_parquet(self.path / table, frames)
        atomic.write_json(self.path / record, data)

    @cached_property
    def _record_sha(self) -> str:
        return files_hash([self.record_path])

    def frames(self, join: bool = True) -> pd.DataFrame:
        """The frame table: one row per kept frame, in (episode, frame) order.

        Columns: episode, frame, timestamp_ns, the profile's signals (speed, steering, and
        throttle, brake, yaw_rate where present), the position (lat, lon, or x, y from odometry)
        where the profile has one, and log, unit, image_row (where its images are). With `join`,
        the later stages' columns too, where they have run on this dataset: command and
        manoeuvre (annotate-routes), weight (balance).
        """
        frames = self._frames.copy()
        if not join:
            return frames
        for table, record, columns in STAGE_TABLES:
            if not (self.path / table).is_file():
                continue
            if self.stage_record(record) is None:
                log.warning(
                    "%s: %s was made from an earlier ingest and is left out; run its stage again",
                    self.path,
                    table,
                )
                continue
            extra = read_parquet(self.path / table, columns=[*KEY, *columns])
            frames = frames.merge(extra, on=KEY, how="left", validate="one_to_one")
        return frames

    def has_signal_samples(self) -> bool:
        """Whether every log kept its raw signal samples (those ingested before did not)."""
        return all(
            (self.path / signal_file(key, 0)).is_file() for key in self.record.get("logs", {})
        )

    def signal_samples(self, log_key: str) -> SignalSamples:
        """One log's raw signal samples, each signal's (times, values) sorted by time: every
        valid sample the log holds, at the signal's own rate (100 Hz CAN, not 15 Hz frames)."""
        units = int(self.record["logs"][log_key]["units"])
        parts = [
            read_parquet(self.path / signal_file(log_key, u))
            for u in range(units)
            if (self.path / signal_file(log_key, u)).is_file()
        ]
        table = pd.concat(parts, ignore_index=True) if parts else pd.DataFrame()
        out: SignalSamples = {}
        for name, group in table.groupby("signal", sort=True, observed=True) if len(table) else ():
            order = np.argsort(group["timestamp_ns"].to_numpy(), kind="stable")
            out[str(name)] = (
                group["timestamp_ns"].to_numpy(np.int64)[order],
                group["value"].to_numpy(np.float64)[order],
            )
        return out

    def _locate(self, episode: int, frame: int) -> tuple[str, int, int]:
        table = self._frames
        rows = np.flatnonzero(
            (table["episode"].to_numpy() == episode) & (table["frame"].to_numpy() == frame)
        )
        if len(rows) == 0:
            raise DatasetError(f"{self.path}: no frame {frame} in episode {episode}")
        row = table.iloc[int(rows[0])]
        log_key, unit, image_row = (row[c] for c in IMAGE_LOCATION)
        return str(log_key), int(unit), int(image_row)

    def image_bytes(self, camera: str, episode: int, frame: int) -> bytes:
        """One stored image as JPEG bytes."""
        if camera not in self.cameras:
            raise DatasetError(
                f"{self.path}: no camera '{camera}'; it has {', '.join(self.cameras)}"
            )
        log_key, unit, row = self._locate(episode, frame)
        table = read_parquet(self.path / image_file(log_key, unit), columns=[camera])
        return bytes(table[camera].iloc[row])

    def image(self, camera: str, episode: int, frame: int) -> NDArray[np.uint8]:
        """One stored image, decoded to an RGB array (height, width, 3)."""
        return decode_jpeg(self.image_bytes(camera, episode, frame))


def open_dataset(path: str | Path | StoragePath) -> Dataset:
    """Open a dataset folder, local or at an fsspec URL (drivelog.storage).

    Raises:
        DatasetError: the folder is not a complete dataset of this format version.
    """
    return Dataset(as_path(path))
