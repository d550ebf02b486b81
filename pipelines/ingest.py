"""`drivelog ingest`: logs to a dataset of synchronised frames, in parallel, resumable.

Each log is cut into units (`drivelog.ingest`); units run across worker processes and write
their own image files; when all units of a log are done its frame table and record are written.
A log whose record matches its fingerprint and the profile is skipped on a re-run. The dataset's
frame table and record are rebuilt from the logs' at the end. Every file is written atomically,
so a run killed halfway and started again finishes with no duplicate and no half-written file.
"""

from __future__ import annotations

import bisect
import dataclasses
import gc
import hashlib
import itertools
import logging
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pandas as pd

from drivelog import __version__, atomic
from drivelog.dataset import (
    FORMAT,
    FORMAT_VERSION,
    FRAMES,
    IMAGE_LOCATION,
    LOG_RECORD,
    LOGS,
    RECORD,
    STAGE_MAKERS,
    image_file,
    open_dataset,
    read_parquet,
    signal_file,
    write_parquet,
)
from drivelog.errors import DrivelogError
from drivelog.images import image_size
from drivelog.ingest import (
    FAR_SPAN_NS,
    Unit,
    UnitAssembler,
    UnitResult,
    front_clusters,
    plan_units,
    profile_and_dbc,
)
from drivelog.logs import LogReader, open_log
from drivelog.profile import CAMERA_ROLES, VehicleProfile, load_profile
from drivelog.progress import Progress, counted
from drivelog.records import config_hash, files_hash, fingerprint, read_json
from drivelog.storage import StoragePath, as_path, in_this_process, remove
from drivelog.sync import split_episodes
from pipelines.config import IngestConfig
from pipelines.executor import Executor, Failure, open_executor

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class _Task:
    log: str
    profile: str
    out: str
    key: str
    units: tuple[Unit, ...]
    ranged: bool  # read only each unit's own log-time range


@dataclass
class _TaskResult:
    key: str
    results: list[UnitResult]
    damage: str | None = None
    error: str | None = None


def log_key(path: Path) -> str:
    """A stable folder name for a log: its name and a hash of its absolute path."""
    digest = hashlib.sha256(str(path.resolve()).encode()).hexdigest()[:8]
    stem = path.name[: -len(path.suffix)] if path.suffix else path.name
    return f"{stem}-{digest}"


def _run_task(task: _Task) -> _TaskResult:
    """Ingest some units of one log (in a worker process)."""
    # A unit allocates many small objects (one per message) that all live until it finishes:
    # the cyclic garbage collector would only rescan them, over and over.
    gc.disable()
    try:
        profile, dbcs = profile_and_dbc(task.profile)
        out = as_path(task.out)

        def write_images(unit: Unit, stamps: np.ndarray, images: dict[str, list[bytes]]) -> None:
            table = pd.DataFrame({"timestamp_ns": stamps, **images})
            write_parquet(out / image_file(task.key, unit.index), table, binary=tuple(images))

        def write_signals(unit: Unit, samples: dict[str, np.ndarray]) -> None:
            table = pd.DataFrame(samples).astype({"signal": "category"})  # half the write time
            write_parquet(out / signal_file(task.key, unit.index), table)

        with open_log(task.log) as log:
            types = {t: info.msgtype for t, info in log.topics().items()}
            assembler = UnitAssembler(
                profile, dbcs, types, list(task.units), write_images, write_signals
            )
            if task.ranged:
                start, end = assembler.read_range(task.units[0])
                messages = log.messages(assembler.topics(), start_ns=start, end_ns=end)
            else:
                messages = log.messages(assembler.topics())
            results = list(assembler.run(messages))
            return _TaskResult(task.key, results, damage=log.damage)
    except DrivelogError as err:
        return _TaskResult(task.key, [], error=str(err))
    except OSError as err:  # a full or read-only disk, a log that cannot be read
        where = err.filename or f"cannot write {task.out}"
        return _TaskResult(task.key, [], error=f"{where}: {err.strerror or err}")
    finally:
        gc.enable()


#: What the forkserver imports before it forks the workers: the stage, and the modules its
#: tasks import only when first used (cantools for the DBCs, fastparquet and fsspec for the
#: writes, the MCAP decoders). Each worker's first unit imported them itself: half a second
#: a worker, a tenth of a 45-s log's ingest on two workers (benchmarks/bench_ingest.py).
WORKER_PRELOAD = [
    "pipelines.ingest",
    "cantools",
    "fastparquet",
    "fsspec",
    "mcap_ros2.decoder",
    "mcap_protobuf.decoder",
]


def _worker_init() -> None:
    import cv2

    cv2.setNumThreads(1)  # one process per core already


def _owned_logs(out: StoragePath) -> set[str]:
    """The folders under DATASET/logs that this stage wrote, by its records: those the dataset
    record lists, and those that hold a log record of this stage. Nothing else is touched."""
    previous = read_json(out / RECORD) or {}
    owned = {*previous.get("logs", {}), *previous.get("failed", {})}
    if (out / LOGS).is_dir():
        for folder in (out / LOGS).iterdir():
            record = read_json(folder / LOG_RECORD)
            if isinstance(record, dict) and {"fingerprint", "stage_sha256"} <= record.keys():
                owned.add(folder.name)
    return owned


def _ingests(out: StoragePath) -> bool:
    """Whether ingest may write into a folder: a dataset's (its record), or one that holds only
    a `logs/` folder and temporaries (a killed first ingest's, or beside the user's own logs)."""
    if (out / RECORD).is_file():
        return True
    return all(p.name == LOGS or atomic.TEMPORARY.match(p.name) for p in out.iterdir())


def _refuse_foreign_dataset_files(out: StoragePath) -> None:
    """Ingest writes DATASET/dataset.json and frames.parquet: refuse, before any work, if
    either is there and the dataset record there is not drivelog's."""
    previous = read_json(out / RECORD)
    if isinstance(previous, dict) and previous.get("format") == FORMAT:
        return
    for name in (RECORD, FRAMES):
        if (out / name).exists():
            raise DrivelogError(
                f"{out / name}: not drivelog's (no dataset record of drivelog's beside it); "
                "ingest writes its dataset there, so give another --out"
            )


def _clean_partial_files(out: StoragePath, keys: set[str]) -> None:
    """Remove what a killed run left: the atomic writer's temporary files and folders beside
    the dataset's own files and in the log folders `keys`, and nowhere else."""
    beside: list[tuple[StoragePath, set[str]]] = [(out, {FRAMES, RECORD}), (out / LOGS, keys)]
    found: list[StoragePath] = []
    for folder, targets in beside:
        if folder.is_dir():
            found += [
                p
                for p in folder.iterdir()
                if (m := atomic.TEMPORARY.match(p.name)) and m["target"] in targets
            ]
    for key in keys:
        if (out / LOGS / key).is_dir():
            found += [p for p in (out / LOGS / key).rglob(".*") if atomic.TEMPORARY.match(p.name)]
    for path in sorted(found, key=lambda p: tuple(p.parts), reverse=True):
        remove(path)


@dataclass
class _LogPlan:
    path: Path
    key: str
    fingerprint: dict[str, Any]
    units: list[Unit]
    ranged: bool  # the log has a time index: each unit reads only its own range
    results: list[UnitResult] = field(default_factory=list)
    damage: str | None = None
    error: str | None = None
    traceback: str | None = None  # the error was a bug in drivelog, raised here
    tasks_left: int = 0
    far_off: int = 0  # front frames at far-off log times, never read (front_clusters)
    far_messages: int = 0  # messages of any topic at far-off log times, never read


def _log_frames(plan: _LogPlan, max_gap_ns: int) -> tuple[pd.DataFrame, dict[str, Any]]:
    """A log's frame table (episodes split at gaps) and its record, from its units' results."""
    results = sorted(plan.results, key=lambda r: r.unit)
    parts = []
    for r in results:
        if r.kept:
            part = pd.DataFrame(r.columns)
            part["unit"] = np.int32(r.unit)
            part["image_row"] = np.arange(r.kept, dtype=np.int32)
            parts.append(part)
    frames = pd.concat(parts, ignore_index=True) if parts else pd.DataFrame({"timestamp_ns": []})
    episode, frame = split_episodes(frames["timestamp_ns"].to_numpy(np.int64), max_gap_ns)
    frames.insert(0, "log_episode", episode.astype(np.int32))
    frames.insert(1, "frame", frame.astype(np.int32))
    drops: Counter[str] = Counter()
    nans: Counter[str] = Counter()
    missing: Counter[str] = Counter()
    if plan.far_off:
        drops["far_off_time"] = plan.far_off
    for r in results:
        drops.update(r.drops)
        nans.update(r.nan_samples)
        missing.update(r.missing_labels)
    record = {
        "log": str(plan.path),
        "key": plan.key,
        "fingerprint": plan.fingerprint,
        "front_frames": sum(r.front_frames for r in results) + plan.far_off,
        "kept_frames": len(frames),
        "episodes": int(episode.max() + 1) if len(episode) else 0,
        "dropped": dict(sorted(drops.items())),
        "nan_samples": dict(sorted(nans.items())),
        "missing_labels": dict(sorted(missing.items())),
        "units": len(results),
        "far_off_messages": plan.far_messages,
        "damage": plan.damage,
    }
    return frames, record


def _drop_summary(record: dict[str, Any]) -> str:
    """Why a log's frames were dropped, largest count first, in words."""
    front = record["front_frames"]
    if not front:
        return "its front camera has no frame"
    reasons = sorted(record["dropped"].items(), key=lambda item: -item[1])
    return f"{front} front frames; dropped: " + ", ".join(f"{n} {why}" for why, n in reasons)


class _IngestProgress:
    """Per log and overall: frames, frames/s and time left, from finished units."""

    def __init__(self, progress: Progress | None, plans: list[_LogPlan]) -> None:
        self.progress, self.plans = progress, plans
        self.t0 = time.monotonic()
        self.first_seen: dict[str, float] = {}

    def update(self, plan: _LogPlan, final: bool = False) -> None:
        if self.progress is None:
            return
        now = time.monotonic()
        elapsed = max(now - self.t0, 1e-9)
        done_units = sum(len(p.results) for p in self.plans)
        all_units = sum(len(p.units) for p in self.plans)
        frames = sum(r.front_frames for p in self.plans for r in p.results)
        per_unit = elapsed / max(done_units, 1)
        left = per_unit * (all_units - done_units)
        overall = (
            f"{frames} frames, {frames / elapsed:.0f} frames/s, "
            f"{done_units}/{all_units} units, {left:.0f} s left"
        )
        if len(self.plans) == 1:  # the log is all the logs: said once
            text = f"{plan.path.name}: {overall}"
        else:
            log_elapsed = max(now - self.first_seen.setdefault(plan.key, self.t0), 1e-9)
            log_frames = sum(r.front_frames for r in plan.results)
            log_left = per_unit * (len(plan.units) - len(plan.results))
            text = (
                f"{plan.path.name}: {log_frames} frames, {log_frames / log_elapsed:.0f} "
                f"frames/s, {len(plan.results)}/{len(plan.units)} units, {log_left:.0f} s left"
                f" | all logs: {overall}"
            )
        self.progress.show(text, done_units / max(all_units, 1), final=final)


MIN_UNIT_NS = 5_000_000_000


class _Planned(NamedTuple):
    units: list[Unit]
    indexed: bool
    far_off: int  # front frames at far-off times, dropped (`front_clusters`)
    far_messages: int  # messages of any topic at far-off times, not read
    damage: str | None  # what planning found (a stream cut short: the same words as info's)


def _plan_log(path: Path, profile: VehicleProfile, unit_ns: int, workers: int) -> _Planned:
    """Check the log against the profile and cut it into units.

    A short log gets shorter units (down to 5 s), at least two per worker, so that every worker
    has work to the end.
    """
    with open_log(path) as log:
        profile.check_topics(log.topics(), str(path))
        _warn_if_stretched(path, log, profile)
        span = log.time_span_ns()
        clusters, far_off, far_messages = None, 0, 0
        if span is not None and span[1] - span[0] > FAR_SPAN_NS:
            clusters, far_off, far_messages = _front_clusters(log, profile.clock_topic, span)
            logger.warning(
                "%s: its messages span %s; units are planned over its front frames' %s, and "
                "%s at far-off times not read (%d of them front frames, dropped)",
                path,
                _duration(span[1] - span[0]),
                _duration(sum(b - a for a, b in clusters)),
                counted(far_messages, "message"),
                far_off,
            )
            span = (clusters[0][0], clusters[-1][1]) if clusters else None
        if span is not None and workers > 1:
            shortest = -(-(span[1] - span[0] + 1) // (2 * workers))  # two units per worker
            unit_ns = max(min(unit_ns, shortest), MIN_UNIT_NS)
        units = plan_units(span, unit_ns, clusters or None)
        return _Planned(units, log.indexed, far_off, far_messages, log.damage)


#: Messages this far outside every stretch of driving are far off: never read, counted.
FAR_MARGIN_NS = 60 * 10**9


def _warn_if_stretched(path: Path, log: LogReader, profile: VehicleProfile) -> None:
    """Say when the front camera's shape is not the stored images' (a 4:3 camera at 320x180):
    its images are stretched to fit, which the model would learn."""
    if not profile.cameras.front:
        return
    first = next(iter(log.messages([profile.cameras.front])), None)
    size = image_size(first.message) if first is not None else None
    width, height = profile.images.width, profile.images.height
    if size is None or not size[1] or abs(size[0] / size[1] / (width / height) - 1) <= 0.02:
        return
    logger.warning(
        "%s: the front camera's images are %dx%d, stored at %dx%d: stretched to another shape; "
        "set [images] width and height in the profile to keep theirs",
        path,
        *size,
        width,
        height,
    )


def _front_clusters(
    log: LogReader, topic: str, span: tuple[int, int]
) -> tuple[list[tuple[int, int]], int, int]:
    """`front_clusters` through the log's index (or, where it has none, from one pass over its
    messages' log times); also how many messages of any topic lie further than FAR_MARGIN_NS
    outside every stretch kept."""
    if log.indexed:

        def times(topics: list[str] | None, lo: int, hi: int) -> Iterator[int]:
            for message in log.messages(topics, decode=False, start_ns=lo, end_ns=hi):
                yield message.log_time_ns

    else:
        every: dict[str | None, list[int]] = {topic: [], None: []}
        for message in log.messages(decode=False):
            every[None].append(message.log_time_ns)
            if message.topic == topic:
                every[topic].append(message.log_time_ns)
        for found in every.values():
            found.sort()

        def times(topics: list[str] | None, lo: int, hi: int) -> Iterator[int]:
            found = every[topics[0] if topics else None]
            yield from found[bisect.bisect_left(found, lo) : bisect.bisect_left(found, hi)]

    def first_in(lo: int, hi: int) -> int | None:
        return next(times([topic], lo, hi), None)

    def count_in(lo: int, hi: int, cap: int) -> int:
        return sum(1 for _ in itertools.islice(times([topic], lo, hi), cap))

    kept, far_frames = front_clusters(first_in, count_in, span)
    edges = [span[0]]
    for lo, hi in kept:
        edges += [lo - FAR_MARGIN_NS, hi + FAR_MARGIN_NS + 1]
    edges.append(span[1] + 1)
    gaps = [(lo, hi) for lo, hi in zip(edges[::2], edges[1::2], strict=True) if lo < hi]
    far_messages = sum(sum(1 for _ in times(None, lo, hi)) for lo, hi in gaps)
    return kept, far_frames, far_messages


def _duration(ns: int) -> str:
    days = ns / 86_400e9
    return f"{days:.3g} days" if days >= 1 else f"{ns / 1e9:.0f} s"


def run_ingest(
    logs: list[Path],
    profile_path: Path,
    out: StoragePath,
    cfg: IngestConfig | None = None,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Ingest `logs` into the dataset folder `out`; returns the dataset record.

    Raises:
        DrivelogError: the profile is invalid, or no log could be ingested; a log that fails
            while others succeed is reported in the record (and by the CLI) instead.
    """
    cfg = cfg or IngestConfig()
    if not logs:
        raise DrivelogError("no logs given")
    if in_this_process(out):  # workers would write into their own memory, and it would be lost
        if cfg.executor != "local":
            raise DrivelogError(f"{out}: a memory:// dataset cannot be written by Ray workers")
        cfg = dataclasses.replace(cfg, workers=1)
    with (
        open_executor(cfg.executor_config(), WORKER_PRELOAD, _worker_init) as executor,
        atomic.sole_writer(out, "ingest", inputs=[logs, profile_path]),
    ):
        return _ingest(logs, profile_path, out, cfg, executor, progress)


def _stage(profile: VehicleProfile, cfg: IngestConfig) -> tuple[dict[str, Any], str]:
    """The stage's settings as the record keeps them, and the hash a log's record must match
    to be kept: the settings, the profile's and DBC files' bytes, the format."""
    dbc_files = [bus.dbc_path(profile.path) for bus in profile.can]
    stage_config = {"unit_s": cfg.unit_s, "profile": profile.to_dict()}
    profile_sha = files_hash([profile.path, *dbc_files])
    # "signal_samples": logs ingested before each unit kept its raw samples are ingested again.
    stage_sha = config_hash(
        {
            "stage": stage_config,
            "files": profile_sha,
            "format": FORMAT_VERSION,
            "signal_samples": True,
        }
    )
    return stage_config, stage_sha


def _plans(
    logs: list[Path],
    out: StoragePath,
    cfg: IngestConfig,
    resolved: Any,
    stage_sha: str,
    workers: int,
    progress: Progress | None,
    records: dict[str, dict[str, Any]],
) -> list[_LogPlan]:
    """Each log's plan of units to ingest; a log ingested before from the same file, profile
    and settings is kept (its record into `records`), and a log that cannot be planned is a
    failed plan (or, alone, the error).

    Raises:
        DrivelogError: a log that does not exist, or the only log cannot be read.
    """
    plans: list[_LogPlan] = []
    for path in logs:
        if not path.exists():
            raise DrivelogError(f"{path}: no such file or folder")
    for path in logs:
        key = log_key(path)
        print_ = fingerprint(path)
        old = read_json(out / LOGS / key / LOG_RECORD)
        if (
            not cfg.force
            and old
            and old.get("fingerprint") == print_
            and old.get("stage_sha256") == stage_sha
        ):
            records[key] = old
            if progress is not None:  # said once: a rerun that does nothing looks like a hang
                progress.say(
                    f"{path}: unchanged since it was ingested (same file, profile and settings); "
                    "kept as it was (--force ingests it again)"
                )
            continue
        try:
            planned = _plan_log(path, resolved, int(cfg.unit_s * 1e9), workers)
        except DrivelogError as err:
            if len(logs) == 1:
                raise  # nothing else to ingest; the dataset is left as it was
            plans.append(_LogPlan(path, key, print_, [], ranged=True, error=str(err)))
            continue  # the others go on; its old folder goes with the failed ones below
        remove(out / LOGS / key)
        plan = _LogPlan(
            path,
            key,
            print_,
            planned.units,
            planned.indexed,
            far_off=planned.far_off,
            far_messages=planned.far_messages,
        )
        plan.damage = planned.damage
        plan.tasks_left = len(planned.units) if planned.indexed else 1
        plans.append(plan)
    return plans


def _tasks(plans: list[_LogPlan], profile_path: Path, out: StoragePath) -> list[_Task]:
    """A task per unit of a log read by ranges, and one per log read whole."""
    return [
        _Task(str(p.path), str(profile_path), str(out), p.key, (u,), True)
        for p in plans
        if p.ranged
        for u in p.units
    ] + [
        _Task(str(p.path), str(profile_path), str(out), p.key, tuple(p.units), False)
        for p in plans
        if not p.ranged
    ]


def _finish_log(
    plan: _LogPlan,
    out: StoragePath,
    max_gap_ns: int,
    stage_sha: str,
    records: dict[str, dict[str, Any]],
) -> None:
    """A log whose every unit came back: its frames and record written (into `records` too),
    warnings for damage and disorder; or, where no frame was kept, the plan's error."""
    frames, record = _log_frames(plan, max_gap_ns)
    if plan.damage:
        logger.warning(
            "%s; %d of %d front frames kept",
            plan.damage,
            record["kept_frames"],
            record["front_frames"],
        )
    disordered = record["dropped"].get("out_of_order", 0)
    if disordered:
        logger.warning(
            "%s: %d front frames are stamped earlier than a frame before them in the "
            "log (a clock that ran backwards, or times out of order); dropped",
            plan.path,
            disordered,
        )
    if not len(frames):
        plan.error = f"{plan.path}: no frame was kept ({_drop_summary(record)})"
        return
    record["stage_sha256"] = stage_sha
    write_parquet(out / LOGS / plan.key / FRAMES, frames)
    atomic.write_json(out / LOGS / plan.key / LOG_RECORD, record)
    records[plan.key] = record


def _ingest(
    logs: list[Path],
    profile_path: Path,
    out: StoragePath,
    cfg: IngestConfig,
    executor: Executor,
    progress: Progress | None,
) -> dict[str, Any]:
    if len({log_key(p) for p in logs}) != len(logs):
        raise DrivelogError("a log is given twice")
    resolved, _ = profile_and_dbc(str(profile_path))  # checked before any work
    profile = load_profile(profile_path)  # as written: the record names what the user wrote
    stage_config, stage_sha = _stage(profile, cfg)
    _refuse_foreign_dataset_files(out)
    atomic.refuse_unless_own(out, f"a drivelog dataset (no {RECORD} in it)", _ingests)
    out.mkdir(parents=True, exist_ok=True)
    owned = _owned_logs(out) | {log_key(p) for p in logs}
    _clean_partial_files(out, owned)
    records: dict[str, dict[str, Any]] = {}  # per log key: its record, old or new
    plans = _plans(logs, out, cfg, resolved, stage_sha, executor.workers, progress, records)
    tasks = _tasks(plans, profile_path, out)
    by_key = {p.key: p for p in plans}
    shown = _IngestProgress(progress, plans)
    max_gap_ns = int(profile.clock.max_gap_s * 1e9)
    for index, result in executor.map(_run_task, tasks):
        plan = by_key[tasks[index].key]
        if isinstance(result, Failure):
            error = result.error
            if result.traceback is not None:  # not bad input: the record keeps where it was
                error += " (a bug in drivelog; --debug prints its traceback)"
                if plan.traceback is None:
                    plan.traceback = result.traceback
                    logger.debug("%s: a bug in drivelog:\n%s", plan.path, result.traceback)
            result = _TaskResult(tasks[index].key, [], error=error)
        plan.results += result.results
        plan.damage = plan.damage or result.damage
        plan.error = plan.error or result.error
        plan.tasks_left -= 1
        shown.update(plan)
        if plan.tasks_left == 0 and plan.error is None:
            _finish_log(plan, out, max_gap_ns, stage_sha, records)
            if plan.error is None:
                shown.update(plan, final=True)
    _clean_partial_files(out, owned)  # what workers that were killed (and retried) left
    failed = {p.key: str(p.error) for p in plans if p.error is not None}
    for key in failed:
        remove(out / LOGS / key)
    if not records:
        # The logs they describe are gone: no dataset is left. Both are drivelog's: a user's
        # file of either name was refused before any work.
        for name in (RECORD, FRAMES):
            remove(out / name)
        raise DrivelogError(
            "no log could be ingested: " + "; ".join(str(e) for e in failed.values())
        )
    tracebacks = {p.key: p.traceback for p in plans if p.traceback is not None}
    return _write_dataset(out, logs, profile, stage_config, records, failed, tracebacks, owned)


def _write_dataset(
    out: StoragePath,
    logs: list[Path],
    profile: VehicleProfile,
    stage_config: dict[str, Any],
    records: dict[str, dict[str, Any]],
    failed: dict[str, str],
    tracebacks: dict[str, str],
    owned: set[str],
) -> dict[str, Any]:
    """Join the logs' frame tables (in the order given) and write the dataset record; remove
    the log folders of earlier runs (`owned`) whose logs this run was not given."""
    keys = [log_key(p) for p in logs if log_key(p) in records]
    tables, offset = [], 0
    for key in keys:
        table = read_parquet(out / LOGS / key / FRAMES)
        episodes = int(records[key]["episodes"])
        table.insert(0, "episode", (table.pop("log_episode") + offset).astype(np.int32))
        table["log"] = key
        tables.append(table)
        offset += episodes
    frames = pd.concat(tables, ignore_index=True)
    ordered = ["episode", "frame", "timestamp_ns"]
    rest = [c for c in frames.columns if c not in (*ordered, *IMAGE_LOCATION)]
    frames = frames[ordered + rest + list(IMAGE_LOCATION)]
    write_parquet(out / FRAMES, frames)
    for stale in owned - set(keys):
        remove(out / LOGS / stale)
    dropped: Counter[str] = Counter()
    for key in keys:
        dropped.update(records[key]["dropped"])
    record = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "drivelog_version": __version__,
        "stage": "ingest",
        "config": stage_config,
        "cameras": [r for r in CAMERA_ROLES if getattr(profile.cameras, r)],
        "labels": {
            "kinds": list(profile.label_topics()),
            "segmentation_classes": profile.labels.segmentation_classes,
        },
        "columns": list(frames.columns),
        "inputs": [records[k]["fingerprint"] for k in keys],
        "logs": {k: records[k] for k in keys},
        "failed": failed,
        "tracebacks": tracebacks,
        "counts": {
            "logs": len(keys),
            "front_frames": sum(int(records[k]["front_frames"]) for k in keys),
            "kept_frames": len(frames),
            "episodes": offset,
            "dropped": dict(sorted(dropped.items())),
        },
    }
    atomic.write_json(out / RECORD, record)
    _say_stale(out)
    return record


def _say_stale(out: StoragePath) -> None:
    """After an ingest that changed the dataset: which later stages' tables are now stale,
    and the commands that make them again (export refuses them until then)."""
    stale = [t for t, state in open_dataset(out).not_current().items() if state == "stale"]
    if stale:
        logger.warning(
            "%s: its %s were made before this ingest and are stale: run %s",
            out,
            " and ".join(STAGE_MAKERS[t][1] for t in stale),
            " and then ".join(f"drivelog {STAGE_MAKERS[t][0]} {out}" for t in stale),
        )


__all__ = ["IngestConfig", "log_key", "run_ingest"]
