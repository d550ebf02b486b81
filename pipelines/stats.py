"""`drivelog stats DATASET`: a dataset seen at a glance, as a page of pictures (no server).

Writes OUT/index.html (default DATASET/stats/) with PNGs beside it: the frames per episode and
per route command, each signal's histogram, the track (GNSS or odometry) coloured by command,
and the counts: frames kept and dropped by reason, the balance's effective sample size and its
heaviest frame's share. OUT/stats.json keeps the numbers and marks the folder as this stage's.
"""

from __future__ import annotations

import html
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from drivelog import __version__, atomic
from drivelog.dataset import BALANCE_RECORD, ROUTES_RECORD, open_dataset
from drivelog.info import spread
from drivelog.progress import counted
from drivelog.records import read_json
from drivelog.routes import COMMANDS
from drivelog.storage import StoragePath
from pipelines.figures import pyplot, save_png

RECORD = "stats.json"
FOLDER = "stats"
SIGNALS = ("speed", "steering", "throttle", "brake", "yaw_rate")
COMMAND_COLOURS = ("#7f7f7f", "#1f77b4", "#d62728")


def is_stats(folder: Path) -> bool:
    record = read_json(folder / RECORD)
    return isinstance(record, dict) and record.get("stage") == "stats"


def run_stats(dataset_path: StoragePath, out: Path | None = None) -> dict[str, Any]:
    """Write the page of a dataset's statistics; returns its numbers (OUT/stats.json).

    Raises:
        DrivelogError: not a dataset, or OUT is a folder that is not this stage's.
    """
    dataset = open_dataset(dataset_path)
    folder = out if out is not None else Path(str(dataset.path)) / FOLDER
    return _write(dataset, folder)


@atomic.writes_to("folder", "stats")
def _write(dataset: Any, folder: Path) -> dict[str, Any]:
    atomic.refuse_unless_own(folder, f"a drivelog stats page (no {RECORD} in it)", is_stats)
    frames = dataset.frames()
    episodes = frames.groupby("episode")
    per_episode = pd.DataFrame(
        {
            "frames": episodes.size(),
            "seconds": (episodes["timestamp_ns"].max() - episodes["timestamp_ns"].min()) / 1e9,
        }
    )
    numbers: dict[str, Any] = {
        "stage": "stats",
        "drivelog_version": __version__,
        "dataset": str(dataset.path),
        "counts": dataset.record["counts"],
        "episodes": {int(e): row.to_dict() for e, row in per_episode.iterrows()},
        "signals": {
            name: spread(frames[name].to_numpy(np.float64)) for name in SIGNALS if name in frames
        },
    }
    if "command" in frames:
        numbers["commands"] = {
            COMMANDS[c]: int(n) for c, n in frames["command"].value_counts().sort_index().items()
        }
    routes = dataset.stage_record(ROUTES_RECORD)
    if routes is not None:
        numbers["turns"] = routes.get("turns")
    balance = dataset.stage_record(BALANCE_RECORD)
    if balance is not None:
        numbers["balance"] = {
            k: balance.get(k) for k in ("effective_sample_size", "largest_weight_share", "frames")
        }
    with atomic.atomic_path(folder) as tmp:
        tmp.mkdir(parents=True)
        _episodes_png(frames, tmp / "episodes.png")
        _signals_png(frames, tmp / "signals.png")
        track = _track_png(frames, tmp / "track.png")
        atomic.write_json(tmp / RECORD, numbers)
        (tmp / "index.html").write_text(_page(numbers, track))
    return numbers


def _episodes_png(frames: pd.DataFrame, path: Path) -> None:
    """Frames per episode, stacked by route command where they are annotated."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8, 3.2))
    episodes = sorted(frames["episode"].unique())
    if "command" in frames:
        bottom = np.zeros(len(episodes))
        for c, name in enumerate(COMMANDS):
            counts = (
                frames[frames["command"] == c].groupby("episode").size().reindex(episodes).fillna(0)
            )
            ax.bar(
                range(len(episodes)), counts, bottom=bottom, color=COMMAND_COLOURS[c], label=name
            )
            bottom += counts.to_numpy()
        ax.legend(fontsize=8)
    else:
        ax.bar(range(len(episodes)), frames.groupby("episode").size(), color="#7f7f7f")
    ax.set_xticks(range(len(episodes)), [str(e) for e in episodes])
    ax.set_xlabel("episode")
    ax.set_ylabel("frames")
    save_png(fig, path, dpi=90)


def _signals_png(frames: pd.DataFrame, path: Path) -> None:
    """A histogram of each signal the dataset has, weighted and not where balanced."""
    plt = pyplot()
    names = [n for n in SIGNALS if n in frames]
    fig, axes = plt.subplots(1, len(names), figsize=(3.2 * len(names), 2.8), squeeze=False)
    for ax, name in zip(axes[0], names, strict=True):
        values = frames[name].to_numpy(np.float64)
        keep = np.isfinite(values)
        ax.hist(values[keep], bins=40, color="#4c72b0", alpha=0.7, label="frames")
        if "weight" in frames:
            weights = frames["weight"].to_numpy(np.float64)[keep]
            ax.hist(
                values[keep],
                bins=40,
                weights=weights,
                histtype="step",
                color="#dd8452",
                label="weighted",
            )
            ax.legend(fontsize=7)
        ax.set_title(name)
    save_png(fig, path, dpi=80)


def _track_png(frames: pd.DataFrame, path: Path) -> bool:
    """The track from above, coloured by command; False where the dataset has no position."""
    columns = ("lon", "lat") if "lat" in frames else ("x", "y") if "x" in frames else None
    if columns is None or frames[list(columns)].isna().all().any():
        return False
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 6))
    command = frames["command"] if "command" in frames else pd.Series(0, index=frames.index)
    for c, name in enumerate(COMMANDS):
        part = frames[command == c]
        if len(part):
            ax.scatter(
                part[columns[0]], part[columns[1]], s=2, color=COMMAND_COLOURS[c], label=name
            )
    # Metres the same both ways: a degree of longitude is cos(latitude) of one of latitude.
    geo = columns == ("lon", "lat")
    ax.set_aspect(1 / np.cos(np.radians(frames["lat"].mean())) if geo else "equal")
    ax.set_xlabel(columns[0])
    ax.set_ylabel(columns[1])
    ax.legend(fontsize=8, markerscale=4)
    save_png(fig, path, dpi=80)
    return True


def _page(numbers: dict[str, Any], track: bool) -> str:
    """The HTML page: the counts as tables, the pictures below them."""
    counts = numbers["counts"]
    esc = html.escape
    rows = "".join(
        f"<tr><td>{e}</td><td>{int(v['frames'])}</td><td>{v['seconds']:.1f}</td></tr>"
        for e, v in numbers["episodes"].items()
    )
    dropped = "".join(f"<li>{n} {esc(why)}</li>" for why, n in counts["dropped"].items())
    signals = "".join(
        f"<tr><td>{esc(name)}</td>"
        + "".join(
            f"<td>{'-' if v[k] is None else f'{v[k]:.4g}'}</td>" for k in ("min", "median", "max")
        )
        + "</tr>"
        for name, v in numbers["signals"].items()
    )
    parts = [
        f"<!doctype html><html><head><meta charset='utf-8'><title>{esc(numbers['dataset'])}"
        "</title></head><body>",
        f"<h1>{esc(numbers['dataset'])}</h1>",
        f"<p>{counts['kept_frames']} frames kept of {counts['front_frames']} front frames, in "
        f"{counted(counts['episodes'], 'episode')} from {counted(counts['logs'], 'log')}.</p>",
        f"<p>Dropped:</p><ul>{dropped or '<li>none</li>'}</ul>",
    ]
    if "commands" in numbers:
        share = ", ".join(f"{n} {esc(c)}" for c, n in numbers["commands"].items())
        turns = numbers.get("turns") or {}
        parts.append(
            f"<p>Frames by route command: {share}; turns: {turns.get('left', 0)} left, "
            f"{turns.get('right', 0)} right.</p>"
        )
    else:
        parts.append("<p>No route commands yet (drivelog annotate-routes).</p>")
    if "balance" in numbers:
        b = numbers["balance"]
        parts.append(
            f"<p>Balance: effective sample size {b['effective_sample_size']:.0f} of "
            f"{b['frames']} frames; the heaviest frame holds "
            f"{100 * (b['largest_weight_share'] or 0):.1f} % of the weight.</p>"
        )
    else:
        parts.append("<p>No balance weights yet (drivelog balance).</p>")
    parts += [
        "<h2>Episodes</h2><table><tr><th>episode</th><th>frames</th><th>seconds</th></tr>"
        f"{rows}</table>",
        "<img src='episodes.png' alt='frames per episode and command'>",
        "<h2>Signals</h2><table><tr><th>signal</th><th>min</th><th>median</th><th>max</th></tr>"
        f"{signals}</table>",
        "<img src='signals.png' alt='signal histograms'>",
    ]
    if track:
        parts.append("<h2>Track</h2><img src='track.png' alt='the track by command'>")
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"
