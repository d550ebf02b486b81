"""The shard format: what `drivelog export` writes and every reader of SHARDS reads.

    SHARDS/
      manifest.json                the record: format, format_version, config, horizon_frames N,
                                   cameras, datasets, splits, schema, columns (docs/shards.md)
      train/shard-00000.parquet    one row per frame, in row groups of `rows_per_group`:
      val/shard-00000.parquet        ROW_COLUMNS, target_columns(N), one JPEG column per camera,
      test/shard-00000.parquet       and FLOW_SOURCE when exported with --flow

Each split's shards are listed in the manifest's `splits`, with its row count, episode count
and feature statistics. Only this module spells the names; readers go through `read_manifest`
(a ShardManifest), which refuses shards of another format version in one line.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

from drivelog.dataset import RECORD, open_dataset
from drivelog.errors import DrivelogError
from drivelog.records import is_record, read_versioned
from drivelog.storage import StoragePath, write_parquet_file

FORMAT = "drivelog-shards"
FORMAT_VERSION = 3  # 2: `engaged` and `intervention`; 3: `intervention` 5 is a stall
MANIFEST = "manifest.json"
#: Every row's frame, command, weight, expert values and who drove, before its targets and
#: images.
ROW_COLUMNS = (
    *("episode", "frame", "timestamp_ns", "command", "manoeuvre"),
    *("speed", "steering", "weight", "engaged", "intervention"),
)
FLOW_SOURCE = "front_previous"  # the JPEG of the front frame before, for optical flow


def target_columns(n: int) -> list[str]:
    """The motion-plan targets of a horizon of `n` frames: delta_k, speed_k, steering_k."""
    return [f"{name}_{k}" for name in ("delta", "speed", "steering") for k in range(n)]


def is_shards(folder: StoragePath) -> bool:
    """Whether a folder is shards that drivelog exported (its manifest says so)."""
    return is_record(folder / MANIFEST, FORMAT)


@dataclass(frozen=True)
class Split:
    """One split of the shards: its rows, episodes and shard files (relative to SHARDS)."""

    rows: int
    episodes: int
    shards: tuple[str, ...]
    #: Per column: count, mean, std, min, max over the split's rows (docs/shards.md).
    stats: dict[str, dict[str, float]]


@dataclass(frozen=True)
class ShardManifest:
    """What readers of SHARDS read of its manifest; `data` is the whole record as saved."""

    folder: StoragePath
    horizon_frames: int
    cameras: tuple[str, ...]
    #: The cameras' (width, height); None for shards without images or of mixed sizes.
    image_size: tuple[int, int] | None
    #: How far before a turn its command came on (None: shards from before it was recorded).
    command_onset_m: float | None
    columns: tuple[str, ...]
    splits: dict[str, Split]
    data: dict[str, Any]

    @classmethod
    def from_record(cls, folder: StoragePath, record: dict[str, Any]) -> ShardManifest:
        size, onset = record.get("image_size"), record.get("command_onset_m")
        return cls(
            folder=folder,
            horizon_frames=int(record["horizon_frames"]),
            cameras=tuple(record["cameras"]),
            image_size=(int(size[0]), int(size[1])) if size else None,
            command_onset_m=float(onset) if onset is not None else None,
            columns=tuple(record.get("columns", ())),
            splits={
                name: Split(int(s["rows"]), int(s["episodes"]), tuple(s["shards"]), s["stats"])
                for name, s in record["splits"].items()
            },
            data=record,
        )

    def rows(self, split: str) -> int:
        """The split's row count; 0 for a split the shards do not have."""
        return self.splits[split].rows if split in self.splits else 0

    @property
    def has_flow(self) -> bool:
        """Whether each row holds the front frame before it (exported with --flow)."""
        return FLOW_SOURCE in self.columns


def read_manifest(shards: StoragePath) -> ShardManifest:
    """The manifest of SHARDS.

    Raises:
        DrivelogError: no manifest, one that is not drivelog's, another format version, or a
            damaged one.
    """
    path = shards / MANIFEST
    record = read_versioned(
        path,
        FORMAT,
        FORMAT_VERSION,
        f"{path}: not the manifest of drivelog shards",
        f"{shards}: shards of format version {{found}}; this drivelog reads version "
        f"{FORMAT_VERSION}: export them again with it",
        missing=f"{shards}: no {MANIFEST}; make shards with drivelog export",
    )
    try:
        return ShardManifest.from_record(shards, record)
    except (KeyError, TypeError, ValueError, IndexError) as e:
        raise DrivelogError(f"{path}: damaged (a drivelog manifest without {e})") from None


class ShardWriter:
    """Writes one split's rows into shards of about `shard_mb` each."""

    def __init__(
        self,
        folder: StoragePath,
        split: str,
        images: list[str],
        shard_mb: float,
        rows_per_group: int,
    ) -> None:
        self.folder, self.split, self.images = folder, split, images
        self.shard_bytes, self.rows_per_group = shard_mb * 1e6, rows_per_group
        self.rows: list[pd.DataFrame] = []
        self.bytes = 0
        self.shards: list[str] = []

    def add(self, table: pd.DataFrame) -> None:
        """Add rows, a row group at a time, starting a new shard once the size is reached."""
        step = self.rows_per_group
        for start in range(0, len(table), step):
            chunk = table.iloc[start : start + step]
            self.rows.append(chunk)
            images = sum(int(chunk[c].map(len).sum()) for c in self.images)
            self.bytes += images + 4 * chunk.shape[1] * len(chunk)
            if self.bytes >= self.shard_bytes:
                self.flush()

    def flush(self) -> None:
        if not self.rows:
            return
        table = pd.concat(self.rows, ignore_index=True)
        name = f"{self.split}/shard-{len(self.shards):05d}.parquet"
        path = self.folder / name
        path.parent.mkdir(parents=True, exist_ok=True)
        write_parquet_file(
            path,
            table,
            row_group_offsets=self.rows_per_group,
            compression="UNCOMPRESSED",
            object_encoding={c: "bytes" for c in self.images},
            write_index=False,
            stats=False,
        )
        self.shards.append(name)
        self.rows, self.bytes = [], 0


#: What changed a dataset, by the key of its identity that changed.
_REDONE = {"sha256": "ingested", "routes_sha256": "annotated", "balance_sha256": "balanced"}


def refuse_stale(
    shards: StoragePath,
    manifest: ShardManifest,
    paths: list[Path] | None = None,
    advice: str = "export it again",
) -> None:
    """Refuse shards made from a dataset that has changed since (ingested, annotated or
    balanced again), by content; `paths` are where the datasets are now (default: where the
    manifest says they were, passing over one no longer there: shards moved elsewhere).

    Raises:
        DrivelogError: naming the dataset and what changed.
    """
    made = [*manifest.data["datasets"]["train"], *manifest.data["datasets"]["test"]]
    for saved, path in zip(made, paths or [Path(d["path"]) for d in made], strict=False):
        if not (path / RECORD).is_file():
            continue
        now = open_dataset(path).identity()
        changed = [key for key in now if key != "path" and key in saved and saved[key] != now[key]]
        if changed:
            raise DrivelogError(
                f"{shards}: made from {path}, which was "
                f"{' and '.join(_REDONE[k] for k in changed)} again since; {advice}"
            )
