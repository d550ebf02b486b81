"""`drivelog annotate-routes DATASET`: route commands per frame, and the list of turns."""

from __future__ import annotations

import logging
from dataclasses import asdict
from typing import Any

import numpy as np
import pandas as pd

from drivelog import __version__, atomic
from drivelog.config import RouteConfig, Source
from drivelog.dataset import KEY, ROUTES, ROUTES_RECORD, open_dataset
from drivelog.routes import (
    COMMANDS,
    HeadingProfile,
    RouteError,
    Turn,
    bicycle_yaw_rate,
    commands_for,
    detect_turns,
    heading_from_positions,
    heading_from_yaw,
    integrate_yaw,
    to_local_metres,
    travelled_distance,
)
from drivelog.storage import StoragePath

log = logging.getLogger(__name__)


def default_source(columns: list[str]) -> Source:
    """GNSS if the dataset has latitude/longitude, odometry if x/y, else dead reckoning."""
    if {"lat", "lon"} <= set(columns):
        return "gnss"
    if {"x", "y"} <= set(columns):
        return "odometry"
    return "dead-reckoning"


def _dead_reckoning_yaw(episode: pd.DataFrame, vehicle: dict[str, float]) -> np.ndarray:
    t = episode["timestamp_ns"].to_numpy()
    if "yaw_rate" in episode and episode["yaw_rate"].notna().all():
        return integrate_yaw(t, episode["yaw_rate"].to_numpy())
    rate = bicycle_yaw_rate(
        episode["speed"].to_numpy(),
        episode["steering"].to_numpy(),
        vehicle["wheelbase_m"],
        vehicle["steering_ratio"],
        vehicle["steering_wheel_max_deg"],
    )
    return integrate_yaw(t, rate)


def _source(dataset_path: StoragePath, frames: pd.DataFrame, source: Source | None) -> Source:
    """The source asked for, or the best the frames have; refused where they lack its columns."""
    source = source or default_source(list(frames.columns))
    needs = {"gnss": ("lat", "lon"), "odometry": ("x", "y"), "dead-reckoning": ()}[source]
    if any(c not in frames for c in needs):
        raise RouteError(
            f"{dataset_path}: --source {source} needs the columns {', '.join(needs)}; the "
            f"dataset has {', '.join(frames.columns)} (give the profile a [position] topic)"
        )
    return source


def _heading(
    episode: pd.DataFrame, source: Source, vehicle: dict[str, Any], cfg: RouteConfig, s: np.ndarray
) -> tuple[HeadingProfile, Source, str | None]:
    """The episode's heading profile along `s`, the source it came from, and why dead
    reckoning stood in for the source (None: it did not)."""
    # Dead reckoning: the heading itself, or what shapes and bridges the fixes' heading.
    yaw = _dead_reckoning_yaw(episode, vehicle)
    try:
        if source == "dead-reckoning":
            return heading_from_yaw(s, yaw, cfg), source, None
        if source == "gnss":
            x, y = to_local_metres(episode["lat"].to_numpy(), episode["lon"].to_numpy())
        else:
            x, y = episode["x"].to_numpy(), episode["y"].to_numpy()
        return heading_from_positions(s, x, y, cfg, yaw), source, None
    except RouteError as err:
        return heading_from_yaw(s, yaw, cfg), "dead-reckoning", str(err)


def _turn_events(
    turns: list[Turn], s: np.ndarray, episode: pd.DataFrame, episode_id: int, used: str, first: int
) -> list[dict[str, Any]]:
    """The record's event of each turn of an episode, numbered from `first`."""
    t = episode["timestamp_ns"].to_numpy()
    events: list[dict[str, Any]] = []
    for turn in turns:
        start = int(np.searchsorted(s, turn.s_start))
        end = min(int(np.searchsorted(s, turn.s_end)), len(s) - 1)
        middle = (start + end) // 2
        event = {
            "manoeuvre": first + len(events),
            "episode": episode_id,
            "direction": COMMANDS[turn.command],
            "angle_deg": round(turn.angle_deg, 2),
            "start_ns": int(t[min(start, len(t) - 1)]),
            "end_ns": int(t[end]),
            "length_m": round(turn.s_end - turn.s_start, 2),
            "source": used,
        }
        if "lat" in episode:
            event["lat"] = float(episode["lat"].iloc[middle])
            event["lon"] = float(episode["lon"].iloc[middle])
        events.append(event)
    return events


@atomic.writes_to("dataset_path", "annotate-routes")
def run_routes(
    dataset_path: StoragePath, source: Source | None = None, cfg: RouteConfig | None = None
) -> dict[str, Any]:
    """Annotate every frame of a dataset with its route command; write routes.parquet/.json.

    Raises:
        DatasetError: not a dataset. RouteError: the source needs columns the dataset lacks.
    """
    cfg = cfg or RouteConfig()
    dataset = open_dataset(dataset_path)
    frames = dataset.frames(join=False).sort_values(KEY, ignore_index=True)
    source = _source(dataset_path, frames, source)
    config = {"source": source, **asdict(cfg)}
    old = dataset.current_stage(ROUTES, ROUTES_RECORD, config)
    if old is not None:
        return old
    vehicle = dataset.record["config"]["profile"]["vehicle"]
    commands: list[np.ndarray] = []
    manoeuvres: list[np.ndarray] = []
    events: list[dict[str, Any]] = []
    notes: list[str] = []
    rejected = fused = 0
    for episode_id, episode in frames.groupby("episode", sort=True):
        s = travelled_distance(episode["timestamp_ns"].to_numpy(), episode["speed"].to_numpy())
        profile, used, note = _heading(episode, source, vehicle, cfg, s)
        if note:
            notes.append(f"episode {episode_id}: {note}; used dead reckoning")
            log.warning("%s: episode %s: %s; using dead reckoning", dataset_path, episode_id, note)
        rejected += profile.rejected_fixes
        fused += profile.fused
        turns = detect_turns(profile, cfg)
        command, manoeuvre = commands_for(s, turns, cfg, len(events))
        commands.append(command)
        manoeuvres.append(manoeuvre)
        events += _turn_events(turns, s, episode, int(episode_id), used, len(events))
    table = frames[KEY].copy()
    table["command"] = np.concatenate(commands) if commands else np.zeros(0, np.int8)
    table["manoeuvre"] = np.concatenate(manoeuvres) if manoeuvres else np.zeros(0, np.int32)
    counts = np.bincount(table["command"], minlength=3)
    record = {
        "stage": "annotate-routes",
        "drivelog_version": __version__,
        "config": config,
        "stage_sha256": dataset.stage_sha(config),
        "commands": dict(enumerate(COMMANDS)),
        "frames": {name: int(counts[i]) for i, name in enumerate(COMMANDS)},
        "turns": {
            "left": sum(e["direction"] == "left" for e in events),
            "right": sum(e["direction"] == "right" for e in events),
        },
        "rejected_fixes": rejected,
        "episodes_fused_with_dead_reckoning": fused,
        "notes": notes,
        "events": events,
    }
    dataset.write_stage(ROUTES, table, ROUTES_RECORD, record)
    return record
