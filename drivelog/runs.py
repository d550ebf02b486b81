"""The run folder: what `drivelog train` writes, and evaluate, drive, view and the plans read.

RUN/run.json (the record: config, model, images, shards, status), RUN/metrics.jsonl (one JSON
object per logged step and per validation), RUN/checkpoints/step-NNNNNNNN.safetensors and
RUN/model.safetensors (the final checkpoint). This module alone spells those names; a stage
reads a run through `read_run` and `final_model`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from drivelog import atomic
from drivelog.errors import DrivelogError
from drivelog.records import is_record, read_versioned
from drivelog.storage import StoragePath, as_path

FORMAT = "drivelog-run"
#: 2: the model's channel multiplier is `channel_scale` (version 1 named it `width`).
FORMAT_VERSION = 2
RECORD = "run.json"
METRICS = "metrics.jsonl"
FINAL = "model.safetensors"
CHECKPOINTS = "checkpoints"
#: What `drivelog evaluate` adds: RUN/eval/SPLIT.json (metrics), SPLIT-predictions.parquet.
EVAL = "eval"
EVAL_FILES = (".json", "-predictions.parquet")


@dataclass(frozen=True)
class RunRecord:
    """What other stages read of a run's record; `data` is the whole record as saved."""

    folder: Path
    status: str
    steps_done: int
    model: dict[str, Any]
    config: dict[str, Any]
    #: The cameras the policy sees, and their size (None: a run from before the record held it).
    cameras: tuple[str, ...]
    image_size: tuple[int, int] | None
    #: The shards it was trained on, where they were when it trained (a path or a storage URL).
    shards: StoragePath
    data: dict[str, Any]

    @property
    def complete(self) -> bool:
        return self.status == "complete"


def has_record(run: StoragePath) -> bool:
    """Whether `run` holds a run record (of drivelog or not: `is_run` tells)."""
    return (run / RECORD).is_file()


def is_run(run: Path) -> bool:
    return is_record(run / RECORD, FORMAT)


def read_run(run: Path) -> RunRecord:
    """The record of the run in `run`.

    Raises:
        DrivelogError: no record there, one of something else, a damaged one, or one of a
            format version this drivelog does not read.
    """
    path = run / RECORD
    saved = read_versioned(
        path,
        FORMAT,
        FORMAT_VERSION,
        f"{path}: damaged (not a drivelog run record)",
        f"{path}: run format version {{found}}, this drivelog reads {FORMAT_VERSION}; train it "
        "again with drivelog train",
        missing=f"{run}: no {RECORD}; is it a drivelog train run?",
    )
    try:
        images = saved.get("images") or {}
        size = images.get("size")
        return RunRecord(
            folder=run,
            status=str(saved.get("status", "")),
            steps_done=int(saved.get("steps_done", 0)),
            model=dict(saved["model"]),
            config=dict(saved["config"]),
            cameras=tuple(images.get("cameras") or saved["model"].get("cameras", ())),
            image_size=(int(size[0]), int(size[1])) if size else None,
            shards=as_path(str(saved["shards"]["path"])),
            data=saved,
        )
    except (KeyError, TypeError, ValueError, IndexError) as e:
        raise DrivelogError(f"{path}: damaged (a drivelog run record without {e})") from None


def write_record(run: Path, record: dict[str, Any]) -> None:
    """Write the run's record (atomically); `header()` begins every record."""
    atomic.write_json(run / RECORD, record)


def header() -> dict[str, Any]:
    """The keys that make a record a drivelog run's, of this format version."""
    return {"format": FORMAT, "format_version": FORMAT_VERSION}


def final_model(run: Path) -> Path:
    """A run's final checkpoint; one clear error when the run is not finished."""
    path = run / FINAL
    if not path.is_file():
        raise DrivelogError(f"{run}: no {FINAL}; is it a finished drivelog train run?")
    return path


def evaluation_files(run: Path, split: str) -> tuple[Path, Path]:
    """Where `evaluate` writes a run's metrics and predictions for a split."""
    metrics, predictions = (run / EVAL / f"{split}{end}" for end in EVAL_FILES)
    return metrics, predictions


def checkpoint_path(run: Path, step: int) -> Path:
    return run / CHECKPOINTS / f"step-{step:08d}.safetensors"


def latest_checkpoint(run: Path) -> Path | None:
    found = sorted((run / CHECKPOINTS).glob("step-*.safetensors"))
    return found[-1] if found else None
