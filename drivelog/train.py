"""The training recipe (the paper's Appendix: SGD, batch 256, 200k steps, lr 0.01 decayed
linearly, momentum 0.9, weight decay 1e-4), and the safetensors files of checkpoints.

A checkpoint (written by drivelog.trainer) holds the model, the optimizer's state, the
learning-rate schedule's step, the RNG states and where the data stream was (epoch, batches each
loader worker had delivered), so that `--resume` continues exactly where a run stopped. Only
tensors and a JSON string metadata go into the file: nothing is unpickled when it is read.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save
from torch import Tensor, nn

from drivelog import atomic
from drivelog.config import TrainConfig
from drivelog.errors import DrivelogError
from drivelog.loader import ShardDataset
from drivelog.model import GROUPS, SIGNALS, DrivingPolicy, motion_plan_loss, plan_of

CHECKPOINT_FORMAT = "drivelog-checkpoint"


def trainable_groups(cfg: TrainConfig) -> tuple[str, ...]:
    """Perception is frozen (pretrained, or at its initialisation) unless end to end."""
    return GROUPS if cfg.e2e else ("fusion", "control")


def make_optimizer(
    model: DrivingPolicy, cfg: TrainConfig
) -> tuple[torch.optim.SGD, torch.optim.lr_scheduler.LambdaLR]:
    """SGD over the trainable groups, lr decayed linearly to 0 at cfg.steps."""
    groups = trainable_groups(cfg)
    for group in GROUPS:
        for p in model.group_parameters(group):
            p.requires_grad_(group in groups)
    params = [p for g in groups for p in model.group_parameters(g)]
    optimizer = torch.optim.SGD(
        params, lr=cfg.lr, momentum=cfg.momentum, weight_decay=cfg.weight_decay
    )
    steps = max(cfg.steps, 1)
    schedule = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: max(0.0, 1 - s / steps))
    return optimizer, schedule


def batch_loss(
    model: nn.Module, policy: DrivingPolicy, batch: dict[str, Tensor], cfg: TrainConfig
) -> tuple[Tensor, Tensor]:
    """(total loss, per-signal losses) of one batch; `model` may be `policy` wrapped in DDP."""
    device = policy.device
    plan = plan_of(model, batch, device)
    targets = policy.standardise(batch["targets"].to(device))
    # The paper's sum over the horizon, divided by N: the same minimiser, and a learning rate
    # that does not depend on how many frames the horizon holds.
    delta = batch["delta"].to(device)
    per_signal = motion_plan_loss(plan, targets, delta, cfg.gamma) / delta.shape[1]
    weights = torch.tensor(cfg.loss_weights, device=device)
    return (weights * per_signal).sum(), per_signal.detach()


def write_safetensors(path: Path, tensors: dict[str, Tensor], metadata: dict[str, str]) -> None:
    """Write a safetensors file atomically.

    Raises:
        DrivelogError: it cannot be written (a full or read-only disk), naming the file.
    """
    data = _metadata_sorted(save(tensors, metadata=metadata))  # written by Python: an OSError
    try:
        atomic.write_bytes(path, data)
    except OSError as err:
        raise DrivelogError(f"cannot write {path}: {err.strerror or err}") from err


def _metadata_sorted(data: bytes) -> bytes:
    """The same file with its metadata's keys in sorted order: safetensors writes them in the
    order of a hash map, another each time, so that equal files would differ in their bytes."""
    size = int.from_bytes(data[:8], "little")
    header = json.loads(data[8 : 8 + size])
    if "__metadata__" in header:
        header["__metadata__"] = dict(sorted(header["__metadata__"].items()))
    text = json.dumps(header, separators=(",", ":"), ensure_ascii=False).encode()
    text += b" " * (-len(text) % 8)  # the tensors start 8-byte aligned, as safetensors has it
    return len(text).to_bytes(8, "little") + text + data[8 + size :]


def read_metadata(path: Path) -> dict[str, str]:
    try:
        with safe_open(str(path), framework="pt") as f:
            return dict(f.metadata() or {})
    except Exception as err:  # safetensors raises its own error types for a damaged file
        raise DrivelogError(f"{path}: not a readable safetensors file ({err})") from err


def model_from_checkpoint(path: Path) -> DrivingPolicy:
    """The policy stored in a checkpoint (for evaluation, viewing, fine-tuning)."""
    from drivelog.model import ModelConfig

    metadata = read_metadata(path)
    if metadata.get("format") != CHECKPOINT_FORMAT:
        raise DrivelogError(f"{path}: not a drivelog checkpoint")
    config = json.loads(metadata["model_config"])
    # Runs from before MVF had a flow model stored its random flow encoder's channels: the
    # field is gone, SV and MV load as they were, and such an MVF cannot.
    config.pop("flow_channels", None)
    try:
        policy = DrivingPolicy(ModelConfig.from_dict(config))
    except KeyError:
        raise DrivelogError(
            f"{path}: a checkpoint from before the model's width was named channel_scale; "
            "train it again with drivelog train"
        ) from None
    state = model_state(load_file(str(path)))
    if any(k.startswith("flow_encoder.") for k in state):
        raise DrivelogError(
            f"{path}: an MVF from before its flow model (DIS flow into a random encoder); "
            "train it again with --flow-weights (docs/flow.md)"
        )
    policy.load_state_dict(state)
    return policy


def model_state(tensors: dict[str, Tensor]) -> dict[str, Tensor]:
    """The model's state dict inside a checkpoint's tensors (keys `model.*`)."""
    return {k.removeprefix("model."): v for k, v in tensors.items() if k.startswith("model.")}


def target_stats(data: ShardDataset) -> dict[str, tuple[float, float]]:
    """Mean and std of speed and steering as the trainer sees them: over the training rows
    weighted by their balance weights (the sampling makes turns common; unweighted statistics
    would make their standardised steering large)."""
    speed, steering, weight, times = data.column_values(
        ["speed", "steering", "weight", "timestamp_ns"]
    )
    if data.until_ns is not None:
        weight = np.where(times <= data.until_ns, weight, 0.0)
    out = {}
    for name, values in zip(SIGNALS, (speed, steering), strict=True):
        v, w = values.astype(np.float64), weight.astype(np.float64)
        mean = float(np.average(v, weights=w))
        out[name] = (mean, float(np.sqrt(np.average((v - mean) ** 2, weights=w))))
    return out
