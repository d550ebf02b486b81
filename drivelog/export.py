"""Training shards: each frame with its cameras, command, weight and motion-plan targets.

A frame's targets are the expert speed and steering at the next N frames of its episode
(n = 0 .. N-1, N frames spanning the horizon) with their time offsets Δ_n in seconds, as the
paper's loss needs (DESIGN.md section 4). Targets never cross an episode boundary: a frame
without N frames left in its episode is dropped (and counted).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from drivelog.dataset import KEY, ROUTES_RECORD, STAGE_MAKERS, open_dataset
from drivelog.errors import DrivelogError
from drivelog.profile import CAMERA_ROLES
from drivelog.sim.safety import TAKEOVER
from drivelog.storage import StoragePath

log = logging.getLogger("drivelog.export")

SPLITS = ("train", "val", "test")


def horizon_frames(frames: pd.DataFrame, horizon_s: float) -> int:
    """N: frames per horizon at the dataset's median frame rate (15 at 15 Hz for 1 s)."""
    gaps = frames.groupby("episode")["timestamp_ns"].diff().dropna()
    period = float(gaps.median()) / 1e9 if len(gaps) else 1 / 15
    return max(round(horizon_s / period), 1)


def previous_frame(frames: pd.DataFrame) -> pd.DataFrame:
    """Frames with previous_unit and previous_row: where the frame before in the same episode
    has its images (an episode's first frame points at itself: zero optical flow)."""
    frames = frames.sort_values(KEY, ignore_index=True)
    first = frames["episode"].ne(frames["episode"].shift())
    for name, source in (("previous_unit", "unit"), ("previous_row", "image_row")):
        frames[name] = frames[source].shift().where(~first, frames[source]).astype(np.int64)
    return frames


def takeovers(frames: pd.DataFrame) -> NDArray[np.int8]:
    """The `intervention` column of frames (in KEY order) whose log marks only who drove: a
    takeover (TAKEOVER, its type unknown) at each frame where `engaged` turns 0 after 1 in the
    same episode, -1 everywhere else."""
    engaged = frames["engaged"].to_numpy() > 0.5
    episode = frames["episode"].to_numpy()
    taken = np.zeros(len(frames), dtype=bool)
    taken[1:] = engaged[:-1] & ~engaged[1:] & (episode[1:] == episode[:-1])
    return np.where(taken, TAKEOVER, -1).astype(np.int8)


def add_targets(frames: pd.DataFrame, n: int) -> tuple[pd.DataFrame, int]:
    """Frames with their targets: speed_k, steering_k and delta_k for k = 0 .. n-1.

    Returns the frames that have a full horizon inside their episode, and how many did not.
    """
    frames = frames.sort_values(KEY, ignore_index=True)
    episode = frames["episode"].to_numpy()
    t = frames["timestamp_ns"].to_numpy()
    rows = np.arange(len(frames))
    ahead = rows[:, None] + np.arange(n)[None, :]  # (frames, n) row of t+k
    inside = ahead < len(frames)
    safe = np.minimum(ahead, len(frames) - 1)
    full = (inside & (episode[safe] == episode[:, None])).all(axis=1)
    keep = np.flatnonzero(full)
    future = safe[keep]
    out = frames.iloc[keep].reset_index(drop=True)
    columns: dict[str, NDArray[np.float32]] = {}
    for k in range(n):
        columns[f"delta_{k}"] = ((t[future[:, k]] - t[keep]) / 1e9).astype(np.float32)
    for name in ("speed", "steering"):
        values = frames[name].to_numpy()
        for k in range(n):
            columns[f"{name}_{k}"] = values[future[:, k]].astype(np.float32)
    return pd.concat([out, pd.DataFrame(columns)], axis=1), int(len(frames) - len(keep))


def expert_frames(
    frames: pd.DataFrame, n: int, relabel: str, factor: float
) -> tuple[pd.DataFrame, dict[str, int]]:
    """The frames (with their targets, from add_targets, and `near_takeover`) that carry an
    expert's driving, and how many the policy drove (`policy`), were relabelled and lie near a
    takeover.

    A frame the policy drove (`engaged` 1) has the policy's own driving as its targets: with
    `relabel` "none" it is left out; with "expert" its targets become the expert's plan from its
    state (speed_k = speed + expert_accel Δ_k, steering_k = expert_steering), which only
    `drivelog drive`'s logs carry. Every frame kept that is `near_takeover` has its weight
    multiplied by `factor`: the person's correction after it, and relabelled, the states before
    it that the policy drove into.

    Raises:
        DrivelogError: relabelling a frame the policy drove that has no expert label.
    """
    policy = frames["engaged"].to_numpy() > 0.5
    counts = {"policy": int(policy.sum()), "relabelled": 0, "near_takeover": 0}
    if relabel == "expert" and policy.any():
        labels = [c for c in ("expert_steering", "expert_accel") if c in frames]
        unlabelled = policy & ~np.isfinite(frames.reindex(columns=labels).to_numpy()).all(axis=1)
        if len(labels) < 2 or unlabelled.any():
            missing = int(policy.sum()) if len(labels) < 2 else int(unlabelled.sum())
            raise DrivelogError(
                f"{missing} frames the policy drove have no expert label (only drivelog drive's "
                "logs carry one); export without --relabel expert to leave them out"
            )
        frames = frames.copy()
        speed, accel = frames["speed"].to_numpy(), frames["expert_accel"].to_numpy()
        steering = frames["expert_steering"].to_numpy()
        for k in range(n):
            delta = frames[f"delta_{k}"].to_numpy()
            frames[f"speed_{k}"] = np.where(policy, speed + accel * delta, frames[f"speed_{k}"])
            frames[f"steering_{k}"] = np.where(policy, steering, frames[f"steering_{k}"])
        counts["relabelled"] = int(policy.sum())
    elif policy.any():
        frames = frames[~policy].reset_index(drop=True)
    near = frames["near_takeover"].to_numpy()
    if near.any() and factor != 1.0:
        frames = frames.copy()
        frames["weight"] = np.where(near, frames["weight"] * factor, frames["weight"])
    counts["near_takeover"] = int(near.sum())
    return frames, counts


def near_takeover(frames: pd.DataFrame, window_s: float) -> NDArray[np.bool_]:
    """Per frame: within `window_s` of a takeover (an `intervention` code) in its episode. Of
    whole episodes, before add_targets drops their last second (where an attempt's last
    takeover is)."""
    out = np.zeros(len(frames), dtype=bool)
    episode, t = frames["episode"].to_numpy(), frames["timestamp_ns"].to_numpy()
    taken = frames["intervention"].to_numpy() >= 0
    for e in np.unique(episode[taken]):
        at = t[taken & (episode == e)]
        mine = np.flatnonzero(episode == e)
        gap = np.abs(t[mine, None] - at[None, :]).min(axis=1)
        out[mine] = gap <= window_s * 1e9
    return out


def validation_episodes(episodes: NDArray[np.int64], val_fraction: float, seed: int) -> set[int]:
    """The episodes that go to validation: a seeded shuffle, never a frame-level split."""
    unique = np.unique(episodes)
    if len(unique) < 2 or val_fraction <= 0:
        return set()
    order = np.random.default_rng(seed).permutation(unique)
    count = min(max(round(val_fraction * len(unique)), 1), len(unique) - 1)
    return {int(e) for e in order[:count]}


def train_and_val(
    frames: pd.DataFrame, val_fraction: float, seed: int, data_fraction: float
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The training datasets' frames split by episode: train (its earliest `data_fraction`)
    and val; a warning where a single episode leaves val empty."""
    val = validation_episodes(frames["episode"].to_numpy(), val_fraction, seed)
    if val_fraction > 0 and not val:
        log.warning(
            "only one training episode: the validation split is empty (splits are by episode)"
        )
    is_val = frames["episode"].isin(val)
    return earliest_fraction(frames[~is_val], data_fraction), frames[is_val]


def earliest_fraction(frames: pd.DataFrame, fraction: float) -> pd.DataFrame:
    """The earliest `fraction` of the frames in time (the paper's SV75, SV50, SV25)."""
    if fraction >= 1.0:
        return frames
    return frames[frames["timestamp_ns"] <= earliest_cut(frames["timestamp_ns"], fraction)]


def earliest_cut(timestamps: Any, fraction: float) -> int:
    """The last time of the earliest `fraction` of the frames."""
    return int(np.quantile(np.asarray(timestamps), fraction, method="lower"))


def feature_stats(table: pd.DataFrame, columns: list[str]) -> dict[str, dict[str, float]]:
    """Mean, std, min, max and quantiles per numeric column."""
    out = {}
    for name in columns:
        v = table[name].to_numpy(dtype=np.float64)
        if len(v) == 0:
            continue
        q = np.quantile(v, [0.01, 0.05, 0.25, 0.5, 0.75, 0.95, 0.99])
        out[name] = {
            "mean": float(v.mean()),
            "std": float(v.std()),
            "min": float(v.min()),
            "max": float(v.max()),
            **{f"q{p:02d}": float(x) for p, x in zip((1, 5, 25, 50, 75, 95, 99), q, strict=True)},
        }
    return out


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


def common_image_size(datasets: list[Any]) -> list[int] | None:
    """The image size every dataset shares, [width, height]; None where one does not say.

    Raises:
        DrivelogError: two datasets whose images differ in size (a batch holds one size).
    """
    known = {d.image_size: d for d in datasets if d.image_size is not None}
    if len(known) > 1:
        shown = ", ".join(f"{w}x{h} in {d.path}" for (w, h), d in known.items())
        raise DrivelogError(
            f"the datasets' images differ in size ({shown}): a model sees one size; ingest "
            "them with one profile [images] width and height"
        )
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
