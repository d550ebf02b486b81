"""Open-loop metrics (the paper's Table 1, "Open Loop"): MAE and balanced MAE.

Balanced MAE weighs each frame's absolute error by its balance weight (the test set's own
weights): sum_i w_i |e_i| / sum_i w_i. Errors are of the motion plan's current value y_t against
the expert's a_t (n = 0), in the signals' units. Both are given for all frames, per route command,
and for lane following only (frames outside every manoeuvre).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np
import pandas as pd
import torch

from drivelog.model import SIGNALS, DrivingPolicy, plan_of
from drivelog.routes import COMMANDS

#: The columns of a prediction table (one row per evaluated frame).
PREDICTION_COLUMNS = (
    "episode",
    "frame",
    "command",
    "manoeuvre",
    "weight",
    *SIGNALS,
    *(f"predicted_{s}" for s in SIGNALS),
    *(f"predicted_{s}_slope" for s in SIGNALS),
)
#: Frames per forward pass when predicting. Without gradients a batch this size needs no more
#: memory than a small training batch, and on a CPU a batch of 8 pays the per-layer overhead
#: eight times as often: validating after training at batch 8 took twice as long as at 64.
EVAL_BATCH = 64


def errors(
    table: pd.DataFrame, scale: dict[str, float] | None = None
) -> dict[str, dict[str, float | None]]:
    """MAE and balanced MAE per signal over a prediction table's rows; with `scale` (each
    signal's unit: the training split's weighted std), also `combined`: the two signals' errors
    in those units, averaged (one MAE and one balanced MAE per model, as the paper's Table 1
    gives them)."""
    weight = table["weight"].to_numpy(np.float64)
    out: dict[str, dict[str, float | None]] = {}
    for signal in SIGNALS:
        error = np.abs(table[f"predicted_{signal}"].to_numpy(np.float64) - table[signal])
        error = np.asarray(error, dtype=np.float64)
        total = weight.sum()
        out[signal] = {
            # None (JSON null) where a subset has no frames: there is nothing to score.
            "mae": float(error.mean()) if len(error) else None,
            "balanced_mae": float((weight * error).sum() / total) if total > 0 else None,
        }
    if scale is not None:
        out["combined"] = {}
        for kind in ("mae", "balanced_mae"):
            parts = [out[signal][kind] for signal in SIGNALS]
            units = [p / scale[s] for p, s in zip(parts, SIGNALS, strict=True) if p is not None]
            out["combined"][kind] = float(np.mean(units)) if len(units) == len(SIGNALS) else None
    return out


def open_loop_metrics(table: pd.DataFrame, scale: dict[str, float] | None = None) -> dict[str, Any]:
    """`{"frames": n, "speed": {"mae", "balanced_mae"}, "steering": {...}, "commands": {name:
    {...}}, "lane_following": {...}}` for a prediction table; with `scale`, every subset also
    has `combined` (`errors`)."""
    commands = {}
    for k, name in enumerate(COMMANDS):
        part = table[table["command"] == k]
        commands[name] = {"frames": len(part), **errors(part, scale)}
    lane = table[table["manoeuvre"] < 0]
    return {
        "frames": len(table),
        **errors(table, scale),
        "commands": commands,
        "lane_following": {"frames": len(lane), **errors(lane, scale)},
    }


@torch.no_grad()
def predict(
    model: DrivingPolicy, batches: Iterable[dict[str, torch.Tensor]], device: torch.device
) -> pd.DataFrame:
    """Run the model over batches (from ShardDataset, in order and unweighted for evaluation)
    and return the prediction table, in the signals' units."""
    model.eval()
    parts = []
    for batch in batches:
        plan = model.denormalise(plan_of(model, batch, device)).cpu().numpy()
        part = {name: batch[name].numpy() for name in ("episode", "frame", "manoeuvre", "weight")}
        part["command"] = batch["command"].argmax(1).numpy()
        targets = batch["targets"][:, :, 0].numpy()
        for i, signal in enumerate(SIGNALS):
            part[signal] = targets[:, i]
            part[f"predicted_{signal}"] = plan[:, i, 0]
            part[f"predicted_{signal}_slope"] = plan[:, i, 1]
        parts.append(pd.DataFrame(part))
    if not parts:
        return pd.DataFrame({c: [] for c in PREDICTION_COLUMNS})
    return pd.concat(parts, ignore_index=True)[list(PREDICTION_COLUMNS)]


def constant_predictions(table: pd.DataFrame, mean: dict[str, float]) -> pd.DataFrame:
    """The constant predictor's table: every frame predicted at the training mean."""
    out = table.copy()
    for signal in SIGNALS:
        out[f"predicted_{signal}"] = mean[signal]
        out[f"predicted_{signal}_slope"] = 0.0
    return out
