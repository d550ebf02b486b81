"""`drivelog synth`: a sample drive as a log, with its vehicle profile, DBC and ground truth."""

from __future__ import annotations

import os
from collections import deque
from collections.abc import Iterator
from concurrent.futures import Future
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from drivelog import __version__, atomic
from drivelog.config import FORMATS, LogFormat, SynthConfig
from drivelog.errors import DrivelogError
from drivelog.logs.write import SUFFIXES
from drivelog.progress import Progress
from drivelog.records import as_recorded, read_json
from drivelog.synth.log import (
    DBC_NAME,
    SyntheticDrive,
    dbc_path,
    profile_toml,
    write_log,
)
from pipelines.executor import forkserver_pool

#: Front frames per task when the cameras are rendered in worker processes (4 s at 15 Hz).
CHUNK_FRAMES = 60
#: Camera pixels to render (front frames x width x height) below which a drive renders in one
#: process by default: a minute at 160x90, about 5 s of rendering, where the workers take about
#: two to give their first frames.
PARALLEL_MIN_PIXELS = 900 * 160 * 90
_DRIVE: list[SyntheticDrive] = []  # the worker process's drive (set by _hold)


def _hold(drive: SyntheticDrive) -> None:
    import cv2

    cv2.setNumThreads(1)  # one process per core already
    _DRIVE[:] = [drive]


def _render(frames: range) -> list[Any]:
    return list(_DRIVE[0].camera_events(frames))


def parallel_camera_events(drive: SyntheticDrive, workers: int) -> Iterator[Any]:
    """`drive.camera_events()`, rendered in `workers` processes a chunk of front frames at a
    time and given back in order: the same events, so the same bytes. At most two chunks per
    worker are in flight (a slow writer holds no more than that in memory)."""
    n = drive.front_t.size
    chunks = [range(a, min(a + CHUNK_FRAMES, n)) for a in range(0, n, CHUNK_FRAMES)]
    with forkserver_pool(
        workers, ["pipelines.synth"], initializer=_hold, initargs=(drive,)
    ) as pool:
        pending: deque[Future[list[Any]]] = deque()
        for chunk in chunks:
            pending.append(pool.submit(_render, chunk))
            if len(pending) >= 2 * workers:
                yield from pending.popleft().result()
        while pending:
            yield from pending.popleft().result()


@dataclass(frozen=True)
class SynthOutputs:
    """Where the parts of a synthetic drive were written."""

    log: Path
    profile: Path
    truth: Path
    dbc: Path
    messages: int | None  # None: made by an earlier run, which counted them


def format_for(out: Path, fmt: str | None) -> LogFormat:
    """The format asked for, or the one the output's name implies (.mcap, .bag, else a folder)."""
    by_suffix = {".mcap": "mcap", ".bag": "ros1"}
    implied = by_suffix.get(out.suffix.lower(), "ros2")
    if fmt is None:
        return implied  # type: ignore[return-value]
    if fmt not in FORMATS:
        raise DrivelogError(f"unknown format '{fmt}'; choose one of {', '.join(FORMATS)}")
    if out.suffix and fmt != implied:
        raise DrivelogError(
            f"{out}: the name ends in '{out.suffix}' but --format is {fmt}; "
            f"name a {fmt} log '…{SUFFIXES[fmt] or ' (a folder, no suffix)'}'"
        )
    return fmt


def side_paths(out: Path) -> tuple[Path, Path, Path]:
    """The profile, ground-truth and DBC paths that go beside a synthetic log."""
    stem = out.name[: -len(out.suffix)] if out.suffix else out.name
    return (
        out.with_name(f"{stem}.profile.toml"),
        out.with_name(f"{stem}.truth.json"),
        out.with_name(DBC_NAME),
    )


def is_synth(out: Path) -> bool:
    """Whether a log is one `drivelog synth` wrote: its ground truth lies beside it."""
    truth = read_json(side_paths(out)[1])
    return (
        isinstance(truth, dict) and "drivelog_version" in truth and truth.get("format") in FORMATS
    )


@atomic.writes_to("out", "synth", folder=None)
def run_synth(
    out: Path,
    fmt: str | None,
    cfg: SynthConfig,
    *,
    force: bool = False,
    progress: Progress | None = None,
    workers: int | None = None,
) -> SynthOutputs:
    """Simulate the drive and write the log and its side files, each atomically; `workers`
    processes render the cameras (the log's bytes are the same for any number). None: one per
    core, for a drive of PARALLEL_MIN_PIXELS or more; one below that."""
    log_format = format_for(out, fmt)
    atomic.refuse_existing(out, "synth", force, folder=None)
    atomic.refuse_unless_own(out, f"a drivelog synth log (no {side_paths(out)[1].name})", is_synth)
    if cfg.minutes <= 0 or min(cfg.camera_size) < 16:
        raise DrivelogError("--minutes must be positive and --camera-size at least 16x16")
    drive = SyntheticDrive(cfg)
    if progress is not None:
        progress.start(out.name, drive.front_frame_count)
    with atomic.atomic_path(out, same_name=log_format == "ros2") as tmp:
        if workers is None:
            pixels = drive.front_t.size * cfg.camera_size[0] * cfg.camera_size[1]
            workers = (os.cpu_count() or 1) if pixels >= PARALLEL_MIN_PIXELS else 1
        cameras = parallel_camera_events(drive, workers) if workers > 1 else None
        on_frame = progress.update if progress else None
        messages = write_log(drive, tmp, log_format, on_frame, cameras=cameras)
    if progress is not None:
        progress.finish()
    profile, truth, dbc = side_paths(out)
    atomic.write_bytes(dbc, dbc_path().read_bytes())
    atomic.write_text(profile, profile_toml(cfg, DBC_NAME))
    record = {"drivelog_version": __version__, "format": log_format, "config": asdict(cfg)}
    atomic.write_json(truth, {**record, **drive.ground_truth()})
    return SynthOutputs(out, profile, truth, dbc, messages)


def made_by_synth(out: Path, cfg: SynthConfig) -> SynthOutputs | None:
    """The outputs of an earlier `run_synth(out, ..., cfg)` by this drivelog, where its record
    (the ground truth beside the log) says so; None otherwise."""
    profile, truth, dbc = side_paths(out)
    if not (is_synth(out) and out.exists() and profile.is_file() and dbc.is_file()):
        return None
    if read_json(truth).get("drivelog_version") != __version__ or not made_with(out, cfg):
        return None
    return SynthOutputs(out, profile, truth, dbc, None)


def made_with(out: Path, cfg: SynthConfig) -> bool:
    """Whether the synthetic drive OUT's record (its ground truth) holds these settings."""
    record = read_json(side_paths(out)[1])
    return isinstance(record, dict) and record.get("config") == as_recorded(asdict(cfg))


__all__ = ["SynthOutputs", "format_for", "made_by_synth", "made_with", "run_synth", "side_paths"]
