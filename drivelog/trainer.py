"""The loop that perception and flow pretraining share: epochs over an iterable dataset that
reshuffles itself by its `epoch`, AdamW on a loss of named parts, a progress report every 5 s
(and at the first and last step), and one error where an epoch gives no batch.

(The policy's own trainer, with distributed ranks, checkpoints and exact resume, is
pipelines/train.py; issue 35's item 3 asks for one loop for all three.)
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn
from torch.utils.data import DataLoader, IterableDataset

from drivelog.errors import DrivelogError

#: A batch's loss to step on, and the named parts to keep (as floats) for the report.
Loss = Callable[[dict[str, Tensor]], tuple[Tensor, dict[str, float]]]
#: Told the step, the samples per second so far and every part's values so far.
Report = Callable[[int, float, dict[str, list[float]]], None]


@dataclass(frozen=True)
class Budget:
    """How long and in what batches a pretraining runs."""

    steps: int
    batch_size: int
    workers: int
    lr: float
    drop_last: bool  # an epoch's last, short batch is left out
    empty: str  # the error when an epoch gives not one batch


def fit(
    model: nn.Module, data: IterableDataset[Any], loss: Loss, budget: Budget, report: Report
) -> dict[str, list[float]]:
    """Train `model` for `budget.steps` steps on `data`; every part's value at every step."""
    device = next(model.parameters()).device
    optimizer = torch.optim.AdamW(model.parameters(), lr=budget.lr, weight_decay=1e-4)
    seen: dict[str, list[float]] = {}
    step, t0, last = 0, time.monotonic(), 0.0
    model.train()
    while step < budget.steps:
        loader = DataLoader(
            data,
            batch_size=budget.batch_size,
            num_workers=budget.workers,
            drop_last=budget.drop_last,
        )
        got = 0
        for batch in loader:
            got += 1
            total, parts = loss({k: v.to(device) for k, v in batch.items()})
            optimizer.zero_grad(set_to_none=True)
            total.backward()
            optimizer.step()
            step += 1
            for name, value in parts.items():
                seen.setdefault(name, []).append(value)
            if time.monotonic() - last >= 5 or step in (1, budget.steps):
                last = time.monotonic()
                report(step, step * budget.batch_size / max(last - t0, 1e-9), seen)
            if step >= budget.steps:
                break
        if got == 0:
            raise DrivelogError(budget.empty)
        data.epoch += 1  # type: ignore[attr-defined]
    return seen
