"""The paper's motion plan, as the closed loop follows it: the plan that minimises the loss over
the expert's own next second, followed at the loop's latency, steers where the expert steered.

So a policy that enters a turn early (docs/turns.md) learned to: the plan's form (a line fitted
to a second of the future) does not ask it to."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from drivelog.config import TrainConfig
from drivelog.model import motion_plan_loss
from drivelog.sim.env import LoopConfig
from tests.test_export import all_rows

FRAME_S = 1 / 15


def _optimal_line(values: np.ndarray, delta: np.ndarray, gamma: float) -> np.ndarray:
    """(y, m) per row: the discounted least-squares line through the targets, the loss's
    minimiser."""
    w = gamma**delta
    sw, sx, sxx = w.sum(1), (w * delta).sum(1), (w * delta**2).sum(1)
    sy, sxy = (w * values).sum(1), (w * delta * values).sum(1)
    m = (sw * sxy - sx * sy) / (sw * sxx - sx**2)
    return np.stack([(sy - m * sx) / sw, m], axis=1)


def test_the_losss_own_optimum_followed_at_the_loops_latency_steers_as_the_expert(
    training_shards: Path,
) -> None:
    rows = all_rows(training_shards, "train")
    n = sum(c.startswith("delta_") for c in rows.columns)
    steering = rows[[f"steering_{k}" for k in range(n)]].to_numpy(np.float64)
    delta = rows[[f"delta_{k}" for k in range(n)]].to_numpy(np.float64)
    gamma = TrainConfig().gamma
    line = _optimal_line(steering, delta, gamma)

    # It is the loss's minimiser: no gradient there.
    plan = torch.tensor(np.stack([line, line], axis=1), requires_grad=True)  # (B, 2, 2)
    targets = torch.tensor(np.stack([steering, steering], axis=1))
    motion_plan_loss(plan, targets, torch.tensor(delta), gamma).sum().backward()
    assert plan.grad is not None and plan.grad.abs().max() < 1e-9

    # Followed as the loop follows a plan: it reaches the wheel `latency_s` after its frame and
    # holds until the next plan, half a frame later on average.
    at = LoopConfig().latency_s + FRAME_S / 2
    followed = line[:, 0] + line[:, 1] * at
    expert = np.array([np.interp(at, d, s) for d, s in zip(delta, steering, strict=True)])
    entering = np.abs(steering[:, -1] - steering[:, 0]) > 0.1  # into or out of a curve
    assert entering.sum() > 50
    error = (followed - expert)[entering]
    # 0.013 on these drives; followed 0.3 s ahead of the loop's time it would be 0.034.
    assert abs(error.mean()) < 0.01 and np.abs(error).mean() < 0.02
