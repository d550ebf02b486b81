"""`drivelog drive`: policies driven closed loop in the test town, scored as the paper scores them.

DRIVES/drive.json (the record: format, settings, policies, status),
DRIVES/attempts/POLICY/ATTEMPT.json (one per attempt, written when it is done: an interrupted
run goes on from the attempts it has not finished) and its Rerun recording ATTEMPT.rrd, with
`logs` ATTEMPT.mcap beside them (and the profile that reads it, drive.profile.toml, with its
DBC), DRIVES/results.json (the scores per policy) and DRIVES/results.md (Table 1's closed-loop
columns). docs/drive.md.
"""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from drivelog import __version__, atomic
from drivelog.config import ClosedLoopConfig, SynthConfig
from drivelog.drive.logs import SIGNALS_TOML, write_attempt_log
from drivelog.drive.policies import one_thread, policy_for
from drivelog.drive.referee import AttemptResult, drive_attempt
from drivelog.drive.results import (
    ATTEMPTS,
    FORMAT,
    FORMAT_VERSION,
    PROFILE,
    RECORD,
    RESULTS,
    SUMMARY,
    TABLE,
    attempt_from_json,
    attempt_label,
    attempt_to_json,
    is_drives,
    results_table,
)
from drivelog.drive.scores import scores
from drivelog.errors import DrivelogError
from drivelog.images import jpeg_size
from drivelog.loader import ShardDataset
from drivelog.model import DrivingPolicy
from drivelog.records import as_recorded, files_hash, read_json
from drivelog.runs import final_model, read_run
from drivelog.settings import IMAGE_SIZE
from drivelog.shards import MANIFEST, read_manifest
from drivelog.sim.env import LoopConfig
from drivelog.sim.parked import ParkedCar
from drivelog.sim.parked import poses as parked_poses
from drivelog.sim.safety import INTERVENTIONS
from drivelog.sim.town import Attempt, Town
from drivelog.storage import as_path, parquet_file, remove, remove_if_empty
from drivelog.synth.log import DBC_NAME, dbc_path, profile_toml
from drivelog.train import model_from_checkpoint, target_stats
from pipelines.config import BASELINE, EXPERT
from pipelines.executor import ExecutorConfig, Failure, open_executor
from pipelines.figures import attempt_map, drive_summary
from pipelines.recording import record_attempt

logger = logging.getLogger(__name__)


class _Driver:
    """One policy as it drives: its name in the outputs, and how to make it for an attempt."""

    def __init__(self, given: str, cfg: ClosedLoopConfig, shards: Path | None) -> None:
        self.given, self.means = given, (0.0, 0.0)
        onset = cfg.command_onset_m
        self.onset: float = onset if onset is not None else LoopConfig().command_onset_m
        self.model: DrivingPolicy | None = None
        self.size = tuple(cfg.camera_size) if cfg.camera_size else None
        if given == EXPERT:
            self.name, self.identity = EXPERT, EXPERT
        elif given == BASELINE:
            if shards is None:
                raise DrivelogError("the constant baseline needs --shards (its training mean)")
            stats = target_stats(ShardDataset(as_path(shards), "train", cameras=[]))
            self.means = (stats["speed"][0], stats["steering"][0])
            self.name = BASELINE
            self.identity = f"{BASELINE}:{files_hash([as_path(shards) / MANIFEST])}"
        else:
            run = Path(given)
            weights = final_model(run)
            self.model = model_from_checkpoint(weights)
            self.name = run.resolve().name
            self.identity = f"run:{files_hash([weights])}"
            self.size = self.size or _training_size(run)
            if cfg.command_onset_m is None:
                self.onset = _training_onset(run)

    @property
    def image_size(self) -> tuple[int, int]:
        """What the policy sees at (a baseline sees nothing: its logs are at synth's size)."""
        return (int(self.size[0]), int(self.size[1])) if self.size else IMAGE_SIZE

    def record(self) -> dict[str, Any]:
        size = list(self.size) if self.size else None
        return {
            "given": self.given,
            "name": self.name,
            "identity": self.identity,
            "size": size,
            "command_onset_m": self.onset,
        }

    def drive(
        self, attempt: Attempt, seed: int, cfg: ClosedLoopConfig, traffic: bool
    ) -> AttemptResult:
        policy = policy_for(
            self.name if self.model is None else "run", model=self.model, means=self.means
        )
        loop = LoopConfig(
            traffic=traffic,
            command_onset_m=self.onset,
            parked_cars_per_km=cfg.parked_cars_per_km,
        )
        cameras = self.model.cfg.cameras if self.model is not None else ()
        world = _town(cfg)
        return drive_attempt(
            attempt, policy, loop, seed, world=world, cameras=cameras, size=self.image_size
        )


def _town(cfg: ClosedLoopConfig) -> Town:
    """The town the attempts drive in, its routes turning as `cfg` says."""
    return Town(cfg.town, turn_share=cfg.turn_share)


@dataclass(frozen=True)
class _AttemptTask:
    """One attempt of one policy to drive and write, in a worker process or here."""

    given: str
    identity: str  # the policy's: a driver made for it serves while it is the same
    cfg: ClosedLoopConfig
    shards: Path | None
    attempt: int  # in _town(cfg).attempts()
    seed: int
    traffic: bool
    path: str  # its record (ATTEMPTS/POLICY/LABEL.json), written last
    logs: bool
    log_s: float | None = None  # with logs: only the attempt's first seconds are logged

    @property
    def driver_key(self) -> tuple[str, str, str]:
        """What makes a driver: the policy, its identity, the settings it drives with."""
        return self.given, self.identity, repr(self.cfg)


#: Attempts at once for the stages that drive (demo, experiment, dagger): one per core.
CORES = os.cpu_count() or 1
#: Drivers made in this process, by their task's key: a model is loaded once per process.
_DRIVERS: dict[tuple[str, str, str], _Driver] = {}


def _drive_and_write(task: _AttemptTask) -> AttemptResult:
    """Drive one attempt and write its files: the log (with logs), the recording, the map
    and, last, its record (the attempt is done once that is there)."""
    key = task.driver_key
    driver = _DRIVERS.get(key)
    if driver is None:
        driver = _DRIVERS[key] = _Driver(task.given, task.cfg, task.shards)
    cfg, path = task.cfg, Path(task.path)
    attempt = _town(cfg).attempts()[task.attempt]
    with one_thread():
        result = driver.drive(attempt, task.seed, cfg, task.traffic)
    log = path.with_suffix(".mcap")
    if task.logs:
        _write_log(result, attempt, cfg.town, driver.image_size, log, task.log_s)
    record_attempt(result, attempt, cfg.town, path.with_suffix(".rrd"), log if task.logs else None)
    marks = [(i.x, i.y, i.kind) for i in result.interventions]
    label = attempt_label(attempt, task.seed, task.traffic)
    title = f"{driver.name} {label}: {result.distance_m:.0f} m, {len(marks)} interventions"
    cars = [ParkedCar(s) for s in result.parked_m]
    parked = [pose[:2] for pose in parked_poses(attempt.path, cars)]
    route = (attempt.path.x, attempt.path.y)
    attempt_map(route, result.trace, marks, INTERVENTIONS, title, path.with_suffix(".png"), parked)
    atomic.write_json(
        path, {"identity": driver.identity, "result": attempt_to_json(result, task.seed)}
    )
    return result


def _write_log(
    result: AttemptResult,
    attempt: Attempt,
    town: int,
    size: tuple[int, int],
    log: Path,
    seconds: float | None = None,
) -> None:
    """The attempt's MCAP log (its first `seconds`, where given), and beside it the profile
    that reads it (once per policy)."""
    with atomic.atomic_path(log) as tmp:
        write_attempt_log(result, attempt, town, size, tmp, seconds)
    profile = log.parent / PROFILE
    if not profile.is_file():
        atomic.write_bytes(log.parent / DBC_NAME, dbc_path().read_bytes())
        cfg = SynthConfig(seed=town, camera_size=size)
        atomic.write_text(profile, profile_toml(cfg, DBC_NAME) + SIGNALS_TOML)


def _training_size(run: Path) -> tuple[int, int]:
    """The image size a run was trained on: its record's, else (a run from before the record
    held it) its shards' front camera images."""
    record = read_run(run)
    if record.image_size:
        return record.image_size
    size = None
    try:
        first = read_manifest(record.shards).splits["train"].shards[0]
        jpeg = parquet_file(record.shards / first).to_pandas(columns=["front"])["front"].iloc[0]
        size = jpeg_size(bytes(jpeg))
    except (DrivelogError, OSError, KeyError, IndexError, TypeError):
        pass
    if size is None:
        raise DrivelogError(
            f"{run}: its training images cannot be read to learn their size; give --camera-size"
        )
    return size


def _training_onset(run: Path) -> float:
    """How far before a turn the run's training commands came on (its shards' record), else
    annotate-routes' default: shards from before the manifest recorded it used that."""
    try:
        onset = read_manifest(read_run(run).shards).command_onset_m
    except DrivelogError:
        onset = None
    return float(onset) if onset is not None else LoopConfig().command_onset_m


def _remove_own_attempts(folder: Path) -> None:
    """What --force replaces under ATTEMPTS: each attempt's record (a JSON with the identity and
    result this stage writes) and the recording and log named after it, the profile and DBC it
    writes beside logs, and the folders that leaves empty. A user's file there stays."""
    for policy in sorted(folder.iterdir()) if folder.is_dir() else ():
        if not policy.is_dir():
            continue
        for record in policy.glob("*.json"):
            saved = read_json(record)
            if isinstance(saved, dict) and {"identity", "result"} <= set(saved):
                named = (record.with_suffix(s) for s in (".rrd", ".mcap", ".png"))
                for own in (*named, record):
                    remove(own)
        if (policy / PROFILE).is_file():
            remove(policy / PROFILE)
            remove(policy / DBC_NAME)
        remove_if_empty(policy)
    remove_if_empty(folder)


def _drive_all(
    tasks: list[tuple[int, int, _AttemptTask]],
    drivers: list[_Driver],
    plan: list[tuple[Attempt, int, bool]],
    done: dict[tuple[int, int], AttemptResult],
    where: ExecutorConfig,
    echo: Callable[[str], None],
) -> None:
    """Drive every task on the executor, each attempt written where it is driven, into
    `done`; a line for each.

    Raises:
        DrivelogError: an attempt that failed (naming it).
    """
    _DRIVERS.clear()  # in this process, these drivers serve (and no earlier call's)
    for d, _, task in tasks:
        _DRIVERS[task.driver_key] = drivers[d]
    with open_executor(where, ["pipelines.drive"]) as running:
        for i, result in running.map(_drive_and_write, [task for _, _, task in tasks]):
            d, k, task = tasks[i]
            label = attempt_label(*plan[k])
            if isinstance(result, Failure):
                raise DrivelogError(f"{drivers[d].name} {label}: {result.error}")
            done[d, k] = result
            kinds = ", ".join(INTERVENTIONS[i.kind] for i in result.interventions) or "none"
            echo(
                f"[{k + 1}/{len(plan)}] {drivers[d].name} {label}: {result.distance_m:.0f} m, "
                f"interventions: {kinds}"
            )


def _claim(out: Path, record: dict[str, Any], force: bool) -> None:
    """Make DRIVES ready for this drive: refuse a folder of the user's (with --force or
    without); with `force`, remove drivelog's drives there; without it, refuse drives of
    another referee or other settings.

    Raises:
        DrivelogError: what is there is not to be written into or replaced.
    """
    # A folder of the user's is never written into, with --force or without.
    atomic.refuse_unless_own(out, f"drivelog drives (no {RECORD} of them)", is_drives)
    if force:
        _remove_own_attempts(out / ATTEMPTS)
        for name in (RESULTS, TABLE, SUMMARY, RECORD):
            remove(out / name)
    elif (out / RECORD).exists():
        saved = read_json(out / RECORD)  # drivelog's: refuse_unless_own checked it above
        if saved.get("format_version") != FORMAT_VERSION:
            raise DrivelogError(
                f"{out}: drives scored by another version of the referee are there; pass --force"
            )
        now = as_recorded(record["config"])
        # A setting the record lacks did not exist when it was written: its default was done.
        there = {**as_recorded(ClosedLoopConfig().to_dict()), **saved["config"]}
        if there != now:
            differ = sorted(k for k in {*there, *now} if there.get(k) != now.get(k))
            shown = ", ".join(f"{k} {there.get(k)!r} there, {now.get(k)!r} asked" for k in differ)
            raise DrivelogError(
                f"{out}: drives with other settings are there ({shown}); pass --force to "
                "replace them, or give another --out"
            )


def _to_drive(
    out: Path,
    drivers: list[_Driver],
    plan: list[tuple[Attempt, int, bool]],
    attempts: list[Attempt],
    cfg: ClosedLoopConfig,
    shards: Path | None,
    logs: bool,
    log_seconds: Mapping[str, float],
) -> tuple[dict[tuple[int, int], AttemptResult], list[tuple[int, int, _AttemptTask]]]:
    """The attempts already driven by these very policies (read back, by driver and place in
    the plan), and the tasks of those still to drive."""
    done: dict[tuple[int, int], AttemptResult] = {}  # by (driver, attempt in the plan)
    tasks: list[tuple[int, int, _AttemptTask]] = []
    for d, driver in enumerate(drivers):
        for k, (attempt, seed, traffic) in enumerate(plan):
            label = attempt_label(attempt, seed, traffic)
            path = out / ATTEMPTS / driver.name / f"{label}.json"
            saved = read_json(path)
            if (
                isinstance(saved, dict)
                and saved.get("identity") == driver.identity
                and (path.with_suffix(".mcap").is_file() or not logs)
            ):
                done[d, k] = attempt_from_json(saved["result"])
                continue
            index = attempts.index(attempt)
            task = _AttemptTask(
                driver.given,
                driver.identity,
                cfg,
                shards,
                index,
                seed,
                traffic,
                str(path),
                logs,
                log_seconds.get(label),
            )
            tasks.append((d, k, task))
    return done, tasks


@atomic.writes_to("out", "drive", inputs=("policies", "shards"))
def run_drive(
    policies: list[str],
    out: Path,
    cfg: ClosedLoopConfig | None = None,
    *,
    shards: Path | None = None,
    force: bool = False,
    logs: bool = False,
    log_seconds: Mapping[str, float] | None = None,
    echo: Callable[[str], None] | None = None,
    workers: int = 1,
    executor: ExecutorConfig | None = None,
) -> dict[str, Any]:
    """Drive each policy (a run folder, `expert` or `constant`) through every attempt of the
    test town; returns the scores per policy name. Resumes where an earlier run stopped.
    `logs`: also write each attempt's MCAP log (drivelog.drive.logs), which `drivelog ingest`
    reads with the drive.profile.toml beside it; `log_seconds`, by attempt label (its file's
    name), logs only that attempt's first seconds (DAgger's control). `workers`: attempts driven
    at once, in worker processes (each attempt is the same to the bit wherever it is driven);
    `executor`, where given, says where instead (Ray tasks: DRIVES must be one folder to all).

    Raises:
        DrivelogError: a run without a final model, `constant` without shards, DRIVES holding
            something else than drivelog drives, or drives with other settings without --force.
    """
    cfg = cfg or ClosedLoopConfig()
    echo = echo or (lambda line: print(line, file=sys.stderr, flush=True))
    drivers = [_Driver(given, cfg, shards) for given in policies]
    names = [d.name for d in drivers]
    if len(set(names)) != len(names):
        twice = next(n for n in names if names.count(n) > 1)
        raise DrivelogError(f"two policies share the name {twice}; rename a run folder")
    record = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "drivelog_version": __version__,
        "config": cfg.to_dict(),
        "policies": [d.record() for d in drivers],
        **({"log_seconds": dict(log_seconds)} if log_seconds else {}),
    }
    _claim(out, record, force)
    atomic.write_json(out / RECORD, {**record, "status": "running"})
    attempts, plan = _attempt_plan(cfg)
    done, tasks = _to_drive(out, drivers, plan, attempts, cfg, shards, logs, log_seconds or {})
    _drive_all(tasks, drivers, plan, done, executor or ExecutorConfig("local", workers), echo)
    results = {
        driver.name: scores([done[d, k] for k in range(len(plan))])
        for d, driver in enumerate(drivers)
    }
    atomic.write_json(out / RESULTS, results)
    drive_summary(results, INTERVENTIONS, out / SUMMARY)
    atomic.write_text(out / TABLE, results_page(results, cfg.to_dict(), drivers, plan))
    atomic.write_json(out / RECORD, {**record, "status": "complete"})
    return results


def _attempt_plan(
    cfg: ClosedLoopConfig,
) -> tuple[list[Attempt], list[tuple[Attempt, int, bool]]]:
    """The town's attempts, and what to drive in order: (attempt, seed, behind the pace car).
    Attempts that will be driven but not scored (drivelog.drive.scores.trials) are said."""
    if cfg.attempts > 1 and not cfg.parked_cars_per_km:
        logger.warning(
            "--attempts %d without --parked-cars: attempts without the pace car repeat the "
            "first of their route direction turn for turn and are scored once (docs/drive.md)",
            cfg.attempts,
        )
    attempts = _town(cfg).attempts()
    plan = [
        (attempt, seed, traffic)
        for seed in range(cfg.attempts)
        for traffic in ((False, True) if cfg.traffic else (False,))
        for attempt in attempts
    ]
    return attempts, plan


def _repeats_text(results: dict[str, Any]) -> str:
    """How many attempts each policy repeated (not scored), where any did."""
    repeated = {name: s["repeats"] for name, s in results.items() if s["repeats"]}
    if not repeated:
        return ""
    return " (here: " + ", ".join(f"{name} {n}" for name, n in repeated.items()) + ")"


def results_page(
    results: dict[str, Any],
    config: dict[str, Any],
    drivers: list[_Driver],
    plan: list[tuple[Attempt, int, bool]],
) -> str:
    """DRIVES/results.md: a title, the settings, Table 1's closed-loop columns, what the
    columns mean, and links to the summary figure and each attempt's map and recording."""
    settings = ", ".join(f"{k} {v}" for k, v in config.items() if v is not None)
    lines = [
        "# Closed loop in the test town",
        "",
        f"Settings: {settings}. Policies: {', '.join(d.name for d in drivers)}.",
        "",
        results_table(results).rstrip("\n"),
        "",
        "Attempts A, B: drives of each route, each direction one (so --attempts 1 gives 2 "
        "each, and traffic drives are counted apart: (+N traffic)). Distance: metres the "
        "policy drove on manoeuvre attempts (lane following among them). "
        "m/int: metres the policy drove per intervention, with a 95 % interval (> N (none): "
        "no intervention, so only a lower bound is known); LF: lane "
        "following (the stretches under the straight command); traffic follow: behind the pace "
        "car. Turn and stop success: the share of turns taken and of the pace car's stops "
        "stopped behind, with the number judged; completed: attempts that reached the route's "
        "end. Scores count trials: an attempt without the pace car or parked cars repeats the "
        "first of its route direction turn for turn (its seed draws nothing the policy meets), "
        "so it is driven but not counted"
        + _repeats_text(results)
        + ". docs/drive.md states every rule.",
        "",
        f"![metres per intervention and interventions by type]({SUMMARY})",
        "",
        "Attempts (map: the route in grey, the car green where the policy drove and red where "
        "the safety driver did, each intervention marked by type; recording: `rerun FILE`):",
        "",
    ]
    for driver in drivers:
        names = [attempt_label(*step) for step in plan]
        links = ", ".join(
            f"{n} ([map]({ATTEMPTS}/{driver.name}/{n}.png), "
            f"[recording]({ATTEMPTS}/{driver.name}/{n}.rrd))"
            for n in names
        )
        lines.append(f"- {driver.name}: {links}")
    return "\n".join(lines) + "\n"
