"""Cached perception features: the frozen encoder's output for every frame and camera of SHARDS,
computed once by `drivelog features` and read by the loader in place of the images.

    FEATURES/                       SHARDS/features unless given
      <fingerprint[:16]>/           one folder per encoder (its weights' SHA-256)
        features.json               the record: format, format_version, encoder, shards,
                                    cameras, dtype, shape, splits (docs/features.md)
        train/shard-00000.parquet   per shard of SHARDS, the same rows in the same row groups:
        val/...                       episode, frame, and per camera the features' bytes
        test/...                      (C order, `dtype`, `shape` = channels, rows, columns)

The encoder is frozen in training unless end to end, and its output for a frame never changes,
so the cache gives the very features that training would compute, bar float16's rounding
(measured in docs/features.md). A cache is used only for the encoder whose fingerprint names
it and for the shards whose manifest it records: anything else is stale and refused.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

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
class FeatureSet:
    """A cache of one encoder's features over one set of shards."""

    folder: StoragePath
    fingerprint: str
    cameras: tuple[str, ...]
    dtype: str
    shape: tuple[int, int, int]
    shards_sha256: str  # of the manifest of the shards they were made from

    def array(self, data: bytes) -> np.ndarray:
        """One camera's features of one row, as stored (a read-only view of `data`)."""
        return np.frombuffer(data, dtype=self.dtype).reshape(self.shape)

    def arrays(self, rows: list[bytes], cameras: int = 1) -> np.ndarray:
        """The features of several rows, `cameras` of them a row (row after row, camera after
        camera), as (n, cameras, *shape): read in one piece, a writable view of their joined
        bytes (the one copy a batch of them takes)."""
        size = np.dtype(self.dtype).itemsize * math.prod(self.shape)
        if set(map(len, rows)) - {size}:
            raise ValueError(f"a row's features are not {size} bytes ({self.dtype} {self.shape})")
        joined = np.frombuffer(bytearray().join(rows), dtype=self.dtype)
        return joined.reshape(len(rows) // cameras, cameras, *self.shape)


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
    return FeatureSet(
        folder,
        str(record["encoder"]["fingerprint"]),
        tuple(record["cameras"]),
        str(record["dtype"]),
        (int(record["shape"][0]), int(record["shape"][1]), int(record["shape"][2])),
        str(record["shards"]["sha256"]),
    )


def find_feature_set(
    root: StoragePath, shards: StoragePath, fingerprint: str, cameras: list[str]
) -> tuple[FeatureSet | None, str]:
    """The cache under FEATURES `root` for this encoder, these shards and cameras, or None
    and why there is none (for the line that says what training reads)."""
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
    return found, ""


@torch.no_grad()
def encode_jpegs(
    policy: DrivingPolicy, jpegs: list[bytes], dtype: str, batch_size: int
) -> tuple[list[bytes], list[int]]:
    """Each JPEG's encoder features as bytes of `dtype` (the policy's `perceive`), and their
    shape (channels, rows, columns)."""
    out: list[bytes] = []
    shape: list[int] = []
    for start in range(0, len(jpegs), batch_size):
        images = np.stack([decode_jpeg(j) for j in jpegs[start : start + batch_size]])
        cameras = torch.from_numpy(images)[:, None].to(policy.device)
        features = policy.perceive(cameras)[:, 0].to(getattr(torch, dtype)).cpu().numpy()
        out += [np.ascontiguousarray(f).tobytes() for f in features]
        shape = list(features.shape[1:])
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
    if images_because is None and policy.cfg.flow:
        images_because = "MVF's optical flow is computed from them"
    if images_because is not None:
        return None, f"images: {images_because}"
    root = features_root(shards, None if isinstance(features, bool) else features)
    fingerprint = encoder_fingerprint(policy.encoder)
    found, why = find_feature_set(root, shards, fingerprint, list(policy.cfg.cameras))
    if found is None:
        return None, f"images: {why}"
    return found, f"cached features {found.folder}"
