"""`drivelog balance DATASET`: the paper's sample weights, their table, report and record."""

from __future__ import annotations

import datetime as dt
import logging
from dataclasses import asdict
from typing import Any

import numpy as np
import pandas as pd

from drivelog import __version__, atomic
from drivelog.balance import (
    Balance,
    Bins,
    balance_weights,
    balance_within,
    check_equal_products,
    product_deviation,
)
from drivelog.dataset import BALANCE, BALANCE_RECORD, KEY, ROUTES_RECORD, open_dataset
from drivelog.errors import DrivelogError
from drivelog.progress import counted
from drivelog.routes import COMMANDS
from drivelog.storage import StoragePath
from pipelines.config import REPORT, BalanceConfig

logger = logging.getLogger(__name__)


def _bins_record(bins: Bins) -> dict[str, Any]:
    return {
        "edges": bins.edges.tolist(),
        "counts": bins.counts.tolist(),
        "tied_below_edge": bins.below.tolist(),
        "product": bins.product,
        "count_x_width": (bins.counts * bins.widths).tolist(),
        "max_relative_deviation": product_deviation(bins),
        "within_tolerance": check_equal_products(bins),
    }


def steering_to_balance(frames: pd.DataFrame) -> tuple[np.ndarray, int]:
    """The steering that training will see, and how many frames differ from the logged one:
    where a policy drove and the log carries the expert's plan (a drive's log: DAgger), export
    --relabel expert trains on the expert's steering, so the weights are computed on that; its
    speed label is the car's own, as logged."""
    steering = frames["steering"].to_numpy(dtype=np.float64)
    if "expert_steering" not in frames or "engaged" not in frames:
        return steering, 0
    driven = frames["engaged"].to_numpy() > 0.5
    expert = frames["expert_steering"].to_numpy(dtype=np.float64)
    return np.where(driven, expert, steering), int(driven.sum())


def _balance_bins(result: Balance) -> dict[str, Any]:
    return {
        "steering_bins": _bins_record(result.steering),
        "speed_bins": [_bins_record(b) for b in result.speed],
    }


def _histogram(values: np.ndarray, weights: np.ndarray, edges: np.ndarray) -> dict[str, Any]:
    before, _ = np.histogram(values, edges)
    after, _ = np.histogram(values, edges, weights=weights)
    return {"edges": edges.tolist(), "before": before.tolist(), "after": after.round(6).tolist()}


def distributions(frames: pd.DataFrame, weights: np.ndarray) -> dict[str, dict[str, Any]]:
    """Histograms of steering, speed, throttle and time of day, before and after weighting."""
    reach = max(float(np.abs(frames["steering"].to_numpy()).max(initial=0.0)) * 1.05, 1e-3)
    out = {
        # Zoomed to the data, symmetric about straight: a car that steers within +-0.01 of
        # its lock (a highway) showed one bar on a fixed [-1, 1] axis.
        "steering": _histogram(
            frames["steering"].to_numpy(), weights, np.linspace(-reach, reach, 41)
        ),
        "speed_kmh": _histogram(
            frames["speed"].to_numpy() * 3.6,
            weights,
            np.linspace(0, max(float(frames["speed"].max()) * 3.6, 1.0), 31),
        ),
        "hour_utc": _histogram(
            (frames["timestamp_ns"].to_numpy() // 1_000_000_000 % 86400) / 3600.0,
            weights,
            np.arange(25, dtype=float),
        ),
    }
    if "throttle" in frames:
        out["throttle"] = _histogram(frames["throttle"].to_numpy(), weights, np.linspace(0, 1, 21))
    if "command" in frames and frames["command"].notna().all():
        # Route commands (annotate-routes ran first): how the weighting shifts them.
        out["command"] = _histogram(
            frames["command"].to_numpy(dtype=float), weights, np.array([-0.5, 0.5, 1.5, 2.5])
        )
    return out


def plot_report(path: StoragePath, hist: dict[str, dict[str, Any]], title: str) -> None:
    """The distributions before and after weighting, as in the paper's Fig. 3 (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(hist)
    fig, axes = plt.subplots(2, len(names), figsize=(4 * len(names), 6), squeeze=False)
    for col, name in enumerate(names):
        h = hist[name]
        for row, which in enumerate(("before", "after")):
            ax = axes[row][col]
            # One artist per histogram (stairs), and a fixed layout: a bar per bin and
            # tight_layout made this plot take 1.7 s, the most of balancing a small dataset.
            color = "#4c72b0" if which == "before" else "#dd8452"
            ax.stairs(h[which], h["edges"], fill=True, color=color)
            ax.set_title(f"{name} ({'unweighted' if which == 'before' else 'weighted'})")
            if name == "command":
                ax.set_xticks(range(len(COMMANDS)), COMMANDS)
    fig.suptitle(title)
    fig.subplots_adjust(left=0.04, right=0.99, bottom=0.06, top=0.88, wspace=0.25, hspace=0.35)
    with atomic.atomic_path(path) as tmp, tmp.open("wb") as file:
        fig.savefig(file, format="png", dpi=80)
    plt.close(fig)


def _config(dataset: Any, cfg: BalanceConfig) -> dict[str, Any]:
    """What the weights are made from besides the dataset: the settings and, balanced within
    each command, the route commands' own stage hash (weights of other commands are stale)."""
    config: dict[str, Any] = asdict(cfg)
    if cfg.within == "command":
        routes = dataset.stage_record(ROUTES_RECORD)
        config["routes_sha256"] = routes["stage_sha256"] if routes is not None else None
    return config


#: Weights this extreme are warned of: a weighted set worth under a tenth of its frames, or
#: one frame with more than 5 % of the weight (the real RAV4 highway segment: 14 of 1,199 and
#: 18.6 %; a 2-minute synthetic drive: 33 of 1,774 and 16 %, from speed bins of one frame).
EXTREME_ESS_FRACTION = 0.1
EXTREME_WEIGHT_SHARE = 0.05


def _warn_if_extreme(
    path: StoragePath, table: pd.DataFrame, ess: float, share: float, within: Any = None
) -> None:
    """Warn of extreme weights, naming how few frames share the heaviest one's bins (`within`:
    the route commands, where each is balanced on its own and so has bins of its own)."""
    frames = len(table)
    if ess >= EXTREME_ESS_FRACTION * frames and share <= EXTREME_WEIGHT_SHARE:
        return
    at = int(np.argmax(table["weight"].to_numpy()))
    cell = (table["steering_bin"] == table["steering_bin"].iloc[at]) & (
        table["speed_bin"] == table["speed_bin"].iloc[at]
    )
    if within is not None:
        cell &= within == within[at]
    logger.warning(
        "%s: extreme weights: an effective sample size of %.0f of %d frames, and one frame "
        "holds %.1f %% of the weight (its steering and speed bin has %s); fewer speed "
        "bins (--speed-bins) or steering bins (--bins), or more data, spread it",
        path,
        ess,
        frames,
        100 * share,
        counted(int(cell.sum()), "frame"),
    )


def _weights(
    dataset_path: StoragePath,
    frames: pd.DataFrame,
    steering: np.ndarray,
    speed: np.ndarray,
    cfg: BalanceConfig,
    table: pd.DataFrame,
) -> tuple[np.ndarray, dict[str, Any], np.ndarray | None]:
    """The frames' weights, the bins' record, and (within commands) each frame's command; each
    frame's bins go into `table`."""
    if cfg.within != "command":
        result: Balance = balance_weights(steering, speed, cfg.steering_bins, cfg.speed_bins)
        table["steering_bin"], table["speed_bin"] = result.steering_bin, result.speed_bin
        return result.weights, _balance_bins(result), None
    if "command" not in frames or frames["command"].isna().any():
        raise DrivelogError(
            f"{dataset_path}: balancing within each command needs the route commands: "
            "run drivelog annotate-routes on it first"
        )
    commands = frames["command"].to_numpy(dtype=np.int64)
    weights, parts = balance_within(commands, steering, speed, cfg.steering_bins, cfg.speed_bins)
    for c, part in parts.items():
        rows = commands == c
        table.loc[rows, "steering_bin"] = part.steering_bin
        table.loc[rows, "speed_bin"] = part.speed_bin
    by_command = {
        COMMANDS[c]: {"frames": len(part.weights), **_balance_bins(part)}
        for c, part in parts.items()
    }
    return weights, {"commands": by_command}, commands


@atomic.writes_to("dataset_path", "balance")
def run_balance(dataset_path: StoragePath, cfg: BalanceConfig | None = None) -> dict[str, Any]:
    """Compute the weights of a dataset and write balance.parquet, its record and report.

    Skips the work when the record matches the dataset and the configuration.

    Raises:
        DatasetError: not a dataset. BalanceError: NaN in steering or speed (how many rows).
    """
    cfg = cfg or BalanceConfig()
    dataset = open_dataset(dataset_path)
    config = _config(dataset, cfg)
    old = dataset.current_stage(BALANCE, BALANCE_RECORD, config)
    if old is not None:
        return old
    frames = dataset.frames()
    steering, relabelled = steering_to_balance(frames)
    speed = frames["speed"].to_numpy()
    table = frames[KEY].copy()
    weights, bins, commands = _weights(dataset_path, frames, steering, speed, cfg, table)
    table["weight"] = weights
    table = table[[*KEY, "weight", "steering_bin", "speed_bin"]]
    table = table.astype({"steering_bin": np.int16, "speed_bin": np.int16})
    ess = float(weights.sum() ** 2 / np.square(weights).sum())
    share = float(weights.max() / weights.sum())
    _warn_if_extreme(dataset.path, table, ess, share, commands)
    hist = distributions(frames, weights)
    record = {
        "stage": "balance",
        "drivelog_version": __version__,
        "created": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        "config": config,
        "stage_sha256": dataset.stage_sha(config),
        "frames": len(frames),
        "relabelled_frames": relabelled,
        "total_weight": float(weights.sum()),
        "effective_sample_size": ess,
        "largest_weight_share": share,
        **bins,
        "distributions": hist,
        "report": REPORT,
    }
    plot_report(
        dataset.path / REPORT,
        hist,
        f"{dataset.path.name}: {len(frames)} frames, effective sample size {ess:.0f}",
    )
    dataset.write_stage(BALANCE, table, BALANCE_RECORD, record)
    return record
