"""`drivelog synth`: a sample drive as a log, with its vehicle profile, DBC and ground truth."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

from drivelog import __version__, atomic
from drivelog.config import FORMATS, LogFormat, SynthConfig
from drivelog.errors import DrivelogError
from drivelog.logs.write import SUFFIXES
from drivelog.progress import Progress
from drivelog.records import read_json
from drivelog.synth.log import (
    DBC_NAME,
    SyntheticDrive,
    dbc_path,
    profile_toml,
    write_log,
)


@dataclass(frozen=True)
class SynthOutputs:
    """Where the parts of a synthetic drive were written."""

    log: Path
    profile: Path
    truth: Path
    dbc: Path
    messages: int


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
) -> SynthOutputs:
    """Simulate the drive and write the log and its side files, each atomically."""
    log_format = format_for(out, fmt)
    atomic.refuse_existing(out, "synth", force, folder=None)
    atomic.refuse_unless_own(out, f"a drivelog synth log (no {side_paths(out)[1].name})", is_synth)
    if cfg.minutes <= 0 or cfg.camera_width < 16 or cfg.camera_height < 16:
        raise DrivelogError("--minutes must be positive and --camera-size at least 16x16")
    drive = SyntheticDrive(cfg)
    if progress is not None:
        progress.start(out.name, drive.front_frame_count)
    with atomic.atomic_path(out, same_name=log_format == "ros2") as tmp:
        messages = write_log(drive, tmp, log_format, progress.update if progress else None)
    if progress is not None:
        progress.finish()
    profile, truth, dbc = side_paths(out)
    atomic.write_bytes(dbc, dbc_path().read_bytes())
    atomic.write_text(profile, profile_toml(cfg, DBC_NAME))
    record = {"drivelog_version": __version__, "format": log_format, "config": asdict(cfg)}
    atomic.write_json(truth, {**record, **drive.ground_truth()})
    return SynthOutputs(out, profile, truth, dbc, messages)


__all__ = ["SynthOutputs", "format_for", "run_synth", "side_paths"]
