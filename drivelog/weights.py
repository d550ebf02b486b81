"""Perception and optical-flow weights: what `drivelog pretrain` and `drivelog pretrain --flow`
write, and what train, features and the plans load.

Each is a safetensors file: the tensors under their prefix (`encoder.`, `flow.`) and, in its
metadata, the summary of what made it (each value JSON), whose `format` names the kind; flow
weights also carry `format_version` (drivelog.flow.WEIGHTS_VERSION). This module alone spells
the formats and the prefixes. `load_perception` also takes a drivelog checkpoint or a user's
own state dict.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file
from torch import nn

from drivelog import atomic
from drivelog.errors import DrivelogError
from drivelog.flow import WEIGHTS_VERSION
from drivelog.model import DrivingPolicy
from drivelog.records import as_recorded
from drivelog.train import read_metadata, write_safetensors
from drivelog.trainer import pretrain_checkpoint

PERCEPTION_FORMAT = "drivelog-perception"
FLOW_FORMAT = "drivelog-flow"
ENCODER, FLOW = "encoder.", "flow."


def write_weights(path: Path, prefix: str, module: nn.Module, summary: dict[str, Any]) -> None:
    """The module's tensors under `prefix`, and the summary as the file's metadata."""
    state = module.state_dict()
    tensors = {f"{prefix}{k}": v.detach().cpu().contiguous() for k, v in state.items()}
    write_safetensors(path, tensors, {k: json.dumps(v) for k, v in summary.items()})


def has_format(path: Path, name: str) -> bool:
    """Whether a file is a safetensors file that drivelog wrote in format `name`."""
    try:
        return path.is_file() and read_metadata(path).get("format") == json.dumps(name)
    except DrivelogError:  # not a safetensors file
        return False


def finished_summary(
    path: Path, what: str, is_weights: Callable[[Path], bool], run: dict[str, Any], resume: bool
) -> dict[str, Any] | None:
    """Before a pretraining writes `path`: refuse what drivelog did not write (`what` names
    what it would be); with `resume`, the summary of the weights there where the pretraining
    `run` (its config and datasets) finished them. None: it is to train (no `resume`, a
    checkpoint to continue, or no weights yet).

    Raises:
        DrivelogError: a file drivelog did not write, or, to resume, weights of another
            configuration or other data.
    """
    atomic.refuse_unless_own(path, what, is_weights)
    if not resume or pretrain_checkpoint(path).is_file() or not is_weights(path):
        return None
    summary = {k: json.loads(v) for k, v in read_metadata(path).items()}
    if {k: summary.get(k) for k in run} != as_recorded(run):
        raise DrivelogError(
            f"{path}: weights of another configuration or other data; --resume continues "
            "only the same pretraining (without it, they are replaced)"
        )
    return summary


def is_perception_weights(path: Path) -> bool:
    """Whether a file is perception weights that `drivelog pretrain` wrote."""
    return has_format(path, PERCEPTION_FORMAT)


def is_flow_weights(path: Path) -> bool:
    """Whether a file is optical-flow weights that `drivelog pretrain --flow` wrote."""
    return has_format(path, FLOW_FORMAT)


def is_current_flow_weights(path: Path) -> bool:
    """Whether a file is flow weights of this drivelog's version (WEIGHTS_VERSION)."""
    return is_flow_weights(path) and read_metadata(path).get("format_version") == json.dumps(
        WEIGHTS_VERSION
    )


def flow_errors_of(path: Path) -> dict[str, Any] | None:
    """The end-point errors that `drivelog pretrain --flow --heldout` stored in its weights."""
    stored = read_metadata(path).get("end_point_error")
    return json.loads(stored) if stored else None


def load_perception(policy: DrivingPolicy, path: Path) -> int:
    """Load encoder weights into the policy: from `drivelog pretrain` weights, a drivelog
    checkpoint, or a user's own safetensors / torch state dict whose keys match the encoder's
    (with or without an `encoder.` prefix). Returns the number of tensors loaded."""
    if not path.is_file():
        raise DrivelogError(f"{path}: no such perception weights file")
    if path.suffix == ".safetensors":
        read_metadata(path)
        tensors = load_file(str(path))
    else:
        try:
            tensors = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as err:
            raise DrivelogError(f"{path}: not a torch state dict ({err})") from err
        if not isinstance(tensors, dict) or not all(
            isinstance(v, torch.Tensor) for v in tensors.values()
        ):
            raise DrivelogError(
                f"{path}: holds a {type(tensors).__name__}, not a state dict of tensors"
            )
    wanted = policy.encoder.state_dict()
    loaded = {}
    for prefix in (f"model.{ENCODER}", ENCODER, ""):
        loaded = {k[len(prefix) :]: v for k, v in tensors.items() if k.startswith(prefix)}
        loaded = {k: v for k, v in loaded.items() if k in wanted}
        if loaded:
            break
    missing = sorted(set(wanted) - set(loaded))
    if missing:
        raise DrivelogError(
            f"{path}: the weights do not fit this encoder (missing {missing[0]} and "
            f"{len(missing) - 1} more; was it made with another --channel-scale?)"
        )
    for key, value in loaded.items():
        if value.shape != wanted[key].shape:
            raise DrivelogError(
                f"{path}: {key} has shape {tuple(value.shape)}, the encoder needs "
                f"{tuple(wanted[key].shape)} (another --channel-scale?)"
            )
    policy.encoder.load_state_dict(loaded)
    return len(loaded)


def load_flow(policy: DrivingPolicy, path: Path) -> int:
    """Load `drivelog pretrain --flow` weights into MVF's flow model; returns the number of
    tensors loaded."""
    if policy.flow_net is None:
        raise DrivelogError(
            f"{path}: flow weights are for MVF; a {policy.cfg.kind} has no flow model"
        )
    if not path.is_file():
        raise DrivelogError(f"{path}: no such optical-flow weights file")
    if not is_flow_weights(path):
        raise DrivelogError(f"{path}: not optical-flow weights (drivelog pretrain --flow's)")
    version = read_metadata(path).get("format_version")
    if version != json.dumps(WEIGHTS_VERSION):
        raise DrivelogError(
            f"{path}: optical-flow weights of version {version or 1}, this drivelog needs "
            f"{WEIGHTS_VERSION} (the flow's scale was mended): run drivelog pretrain --flow again"
        )
    tensors = {k[len(FLOW) :]: v for k, v in load_file(str(path)).items() if k.startswith(FLOW)}
    wanted = policy.flow_net.state_dict()
    if set(tensors) != set(wanted) or any(v.shape != wanted[k].shape for k, v in tensors.items()):
        raise DrivelogError(
            f"{path}: not optical-flow weights that fit this model (drivelog pretrain --flow, "
            "with the policy's --channel-scale)"
        )
    policy.flow_net.load_state_dict(tensors)
    return len(tensors)
