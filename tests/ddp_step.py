"""One training step, under torchrun or alone (used by test_train.py, not a test itself).

Every process reads the same global batch of 16 and trains on its rank's share; rank 0 writes
the loss averaged over ranks and the control head's weights after the step.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch
from torch import nn

from drivelog.config import TrainConfig
from drivelog.loader import ShardDataset
from drivelog.model import DrivingPolicy, ModelConfig
from drivelog.train import batch_loss, make_optimizer
from drivelog.trainer import distributed

GLOBAL_BATCH = 16


def main(shards: Path, out: Path) -> None:
    rank, world, _ = distributed()
    data = ShardDataset(
        shards,
        "train",
        cameras=["front"],
        weighted=False,
        shuffle=False,
        batch_size=GLOBAL_BATCH,
        rank=0,
        world_size=1,
    )
    batch = next(iter(data))
    share = GLOBAL_BATCH // world
    mine = {k: v[rank * share : (rank + 1) * share] if v.dim() else v for k, v in batch.items()}
    torch.manual_seed(0)
    policy = DrivingPolicy(ModelConfig(channel_scale=0.125))
    cfg = TrainConfig(steps=10)
    optimizer, _ = make_optimizer(policy, cfg)
    model: nn.Module = nn.parallel.DistributedDataParallel(policy) if world > 1 else policy
    loss, _ = batch_loss(model, policy, mine, cfg)
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()
    value = loss.detach()
    if world > 1:
        torch.distributed.all_reduce(value)
        value /= world
    if rank == 0:
        weights = policy.control.out.weight.detach().flatten().tolist()
        out.write_text(json.dumps({"world": world, "loss": float(value), "weights": weights}))
    if world > 1:
        # Both ranks reach the teardown together: a rank that tore down while the other was
        # still writing was once seen to abort ("terminate called without an active exception").
        torch.distributed.barrier()
        torch.distributed.destroy_process_group()


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]))
