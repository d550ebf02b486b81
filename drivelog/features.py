"""Cached perception features: the frozen encoder's output for every frame and camera of SHARDS,
computed once by `drivelog features` and read by the loader in place of the images.

    FEATURES/                       SHARDS/features unless given
      <fingerprint[:16]>/           one folder per encoder (its weights' SHA-256)
        features.json               the record: format, format_version, encoder, shards,
                                    cameras, dtype, shape, splits (docs/features.md)
        train/shard-00000.parquet   per shard of SHARDS, the same rows in the same row groups:
        val/...                       episode, frame, and per camera the features' bytes
        test/...                      (C order, `dtype`, `shape` = channels, rows, columns);
                                      with --flow also MOTION, MVF's motion features of the
                                      front frame before and this one (`motion.shape`)

The encoder is frozen in training unless end to end, and its output for a frame never changes,
so the cache gives the very features that training would compute, bar float16's rounding
(measured in docs/features.md). A cache is used only for the encoder whose fingerprint names
it and for the shards whose manifest it records, and its motion features only for the flow
model whose fingerprint its record gives: anything else is stale and refused.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from drivelog.images import decode_jpeg
from drivelog.model import DrivingPolicy
from drivelog.records import files_hash, read_versioned
from drivelog.shards import MANIFEST
from drivelog.storage import StoragePath

FORMAT = "drivelog-features"
FORMAT_VERSION = 1
RECORD = "features.json"
FOLDER = "features"  # the default FEATURES, inside SHARDS
MOTION = "front_motion"  # the column of MVF's motion features (beside FLOW_SOURCE's name)


def encoder_fingerprint(encoder: nn.Module) -> str:
    """SHA-256 of an encoder's weights (names, shapes, dtypes and values, in name order): the
    same for the same weights, whichever file or run they came from."""
    digest = hashlib.sha256()
    for name, tensor in sorted(encoder.state_dict().items()):
        values = tensor.detach().cpu().contiguous()
        digest.update(f"{name}\0{values.dtype}\0{tuple(values.shape)}\0".encode())
        digest.update(values.numpy().tobytes())
    return digest.hexdigest()


def shards_hash(shards: StoragePath) -> str:
    """What a cache records of the shards it was made from: the SHA-256 of their manifest."""
    return files_hash([shards / MANIFEST])


def folder_name(fingerprint: str) -> str:
    return fingerprint[:16]


@dataclass(frozen=True)
class Motion:
    """The motion features a cache holds for MVF: of which flow model, in what shape."""

    fingerprint: str  # of the flow model's weights (encoder_fingerprint of it)
    shape: tuple[int, int, int]  # channels, and the encoder's grid: rows, columns


@dataclass(frozen=True)
class FeatureSet:
    """A cache of one encoder's features over one set of shards (and a flow model's)."""

    folder: StoragePath
    fingerprint: str
    cameras: tuple[str, ...]
    dtype: str
    shape: tuple[int, int, int]
    shards_sha256: str  # of the manifest of the shards they were made from
    motion: Motion | None = None

    def array(self, data: bytes, shape: tuple[int, ...] | None = None) -> np.ndarray:
        """One camera's features of one row (or, `shape` given, its motion features), as
        stored: a read-only view of `data`."""
        return np.frombuffer(data, dtype=self.dtype).reshape(shape or self.shape)

    def arrays(
        self, rows: list[bytes], cameras: int = 1, shape: tuple[int, ...] | None = None
    ) -> np.ndarray:
        """The features of several rows, `cameras` of them a row (row after row, camera after
        camera), as (n, cameras, *shape) (`shape` default: a camera's): read in one piece, a
        writable view of their joined bytes (the one copy a batch of them takes)."""
        shape = shape or self.shape
        size = np.dtype(self.dtype).itemsize * math.prod(shape)
        if set(map(len, rows)) - {size}:
            raise ValueError(f"a row's features are not {size} bytes ({self.dtype} {shape})")
        joined = np.frombuffer(bytearray().join(rows), dtype=self.dtype)
        return joined.reshape(len(rows) // cameras, cameras, *shape)


def read_feature_set(folder: StoragePath) -> FeatureSet:
    """The cache in `folder` (FEATURES/<fingerprint>).

    Raises:
        DrivelogError: no record, one that is not drivelog's, or another format version.
    """
    record = read_versioned(
        folder / RECORD,
        FORMAT,
        FORMAT_VERSION,
        f"{folder}: not drivelog features (no {RECORD} of them)",
        f"{folder}: features of format version {{found}}; this drivelog reads version "
        f"{FORMAT_VERSION}: make them again with drivelog features",
    )
    motion = record.get("motion")
    return FeatureSet(
        folder,
        str(record["encoder"]["fingerprint"]),
        tuple(record["cameras"]),
        str(record["dtype"]),
        _shape(record["shape"]),
        str(record["shards"]["sha256"]),
        Motion(str(motion["fingerprint"]), _shape(motion["shape"])) if motion else None,
    )


def _shape(values: list[Any]) -> tuple[int, int, int]:
    return int(values[0]), int(values[1]), int(values[2])


def find_feature_set(
    root: StoragePath,
    shards: StoragePath,
    fingerprint: str,
    cameras: list[str],
    motion: str | None = None,
) -> tuple[FeatureSet | None, str]:
    """The cache under FEATURES `root` for this encoder, these shards and cameras (and the
    motion features of the flow model of fingerprint `motion`), or None and why there is
    none (for the line that says what training reads)."""
    folder = root / folder_name(fingerprint)
    if not (folder / RECORD).is_file():
        return None, f"no features of this encoder in {root} (make them with drivelog features)"
    found = read_feature_set(folder)
    if found.fingerprint != fingerprint:
        return None, f"{folder} holds another encoder's features"
    if found.shards_sha256 != shards_hash(shards):
        return None, f"{folder}: stale, made from other shards (run drivelog features again)"
    missing = sorted(set(cameras) - set(found.cameras))
    if missing:
        return None, f"{folder}: no features of camera {missing[0]}"
    if motion is not None and (found.motion is None or found.motion.fingerprint != motion):
        return None, (
            f"{folder}: no motion features of this flow model (make them with drivelog "
            "features --flow)"
        )
    return found, ""


@torch.no_grad()
def encode_jpegs(
    policy: DrivingPolicy,
    jpegs: list[bytes],
    dtype: str,
    batch_size: int,
    previous: tuple[list[bytes], tuple[int, int]] | None = None,
) -> tuple[list[bytes], list[int]]:
    """Each JPEG's encoder features as bytes of `dtype` (the policy's `perceive`), and their
    shape (channels, rows, columns); with `previous` (the front frame before each of the
    front frames `jpegs`, and the encoder's grid), MVF's motion features of each pair instead
    (the policy's `motion`)."""
    out: list[bytes] = []
    shape: list[int] = []

    def decoded(images: list[bytes], start: int) -> torch.Tensor:
        frames = np.stack([decode_jpeg(j) for j in images[start : start + batch_size]])
        return torch.from_numpy(frames).to(policy.device)

    for start in range(0, len(jpegs), batch_size):
        if previous is None:
            features = policy.perceive(decoded(jpegs, start)[:, None])[:, 0]
        else:
            before, grid = previous
            features = policy.motion(decoded(before, start), decoded(jpegs, start), grid)
        values = features.to(getattr(torch, dtype)).cpu().numpy()
        out += [np.ascontiguousarray(f).tobytes() for f in values]
        shape = list(values.shape[1:])
    return out, shape


def features_root(shards: StoragePath, out: StoragePath | None) -> StoragePath:
    return out if out is not None else shards / FOLDER


def cached_features(
    shards: StoragePath,
    policy: DrivingPolicy,
    features: StoragePath | bool,
    images_because: str | None = None,
) -> tuple[FeatureSet | None, str]:
    """The cache that serves this policy in place of the images, if one does, and what is read:
    "cached features FOLDER" or "images: WHY". `features`: FEATURES, True for SHARDS/features,
    False for images; `images_because` says why images must be read whatever is cached."""
    if images_because is None and features is False:
        images_because = "as asked (--no-features)"
    if images_because is not None:
        return None, f"images: {images_because}"
    root = features_root(shards, None if isinstance(features, bool) else features)
    fingerprint = encoder_fingerprint(policy.encoder)
    motion = encoder_fingerprint(policy.flow_net) if policy.flow_net is not None else None
    found, why = find_feature_set(root, shards, fingerprint, list(policy.cfg.cameras), motion)
    if found is None:
        return None, f"images: {why}"
    return found, f"cached features {found.folder}"
