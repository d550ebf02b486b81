"""`drivelog features SHARDS --perception WEIGHTS`: the frozen encoder run once over every frame.

Writes FEATURES/<fingerprint>/ (drivelog.features; FEATURES is SHARDS/features unless given):
per shard of every split, the same rows in the same row groups, each camera's encoder features
as float16 (or float32) bytes (with --flow, MVF's motion features too), then the record. The
folder appears whole, by rename; a second invocation for the same encoder and shards finds it
and does nothing, and one whose record is stale (the shards were exported again) replaces it.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import pandas as pd
import torch

from drivelog import __version__, atomic
from drivelog.config import FEATURE_DTYPES
from drivelog.errors import DrivelogError
from drivelog.features import (
    FORMAT,
    FORMAT_VERSION,
    MOTION,
    RECORD,
    encode_jpegs,
    encoder_fingerprint,
    features_root,
    find_feature_set,
    folder_name,
    shards_hash,
)
from drivelog.model import DrivingPolicy, ModelConfig
from drivelog.records import read_json
from drivelog.shards import FLOW_SOURCE, ShardManifest, read_manifest
from drivelog.storage import StoragePath, parquet_file, remove, write_parquet_file
from drivelog.train import read_metadata
from drivelog.weights import load_flow, load_perception


def perception_scale(weights: Path, channel_scale: float | None) -> float:
    """The encoder's channel scale: as given, else from `drivelog pretrain`'s metadata, else 1."""
    if channel_scale is not None:
        return channel_scale
    if weights.suffix == ".safetensors" and weights.is_file():
        model = read_metadata(weights).get("model_config")
        if model is not None:
            try:
                return ModelConfig.from_dict(json.loads(model)).channel_scale
            except KeyError:
                raise DrivelogError(
                    f"{weights}: perception weights from before the model's width was named "
                    "channel_scale; run drivelog pretrain again"
                ) from None
    return 1.0


def _remove_partials(root: StoragePath, name: str) -> None:
    """What a killed earlier run of this stage left for this folder (its hidden temporaries)."""
    if not root.is_dir():
        return
    for path in root.iterdir():
        match = atomic.TEMPORARY.match(path.name)
        if match and match["target"] == name:
            remove(path)


def _write_shard(
    source: StoragePath,
    target: StoragePath,
    policy: DrivingPolicy,
    cameras: list[str],
    dtype: str,
    batch_size: int,
) -> tuple[int, dict[str, list[int]]]:
    """One shard's features, row group by row group as the shard has them (MVF's motion
    features too where the policy has a flow model); returns its rows and each column's
    shape (channels, rows, columns)."""
    pf = parquet_file(source)
    parts: list[pd.DataFrame] = []
    offsets: list[int] = []
    shapes: dict[str, list[int]] = {}
    motion = policy.flow_net is not None
    rows = 0
    for group in pf.row_groups:
        columns = ["episode", "frame", *cameras, *([FLOW_SOURCE] if motion else [])]
        table = pf.read_row_group_file(group, columns, categories=None)
        offsets.append(rows)
        rows += len(table)
        part = pd.DataFrame({k: table[k].to_numpy() for k in ("episode", "frame")})
        for camera in cameras:
            images = table[camera].tolist()
            part[camera], shapes[camera] = encode_jpegs(policy, images, dtype, batch_size)
        if motion:  # the front frame before and this one, on the front features' grid
            before = (table[FLOW_SOURCE].tolist(), (shapes["front"][1], shapes["front"][2]))
            front = table["front"].tolist()
            part[MOTION], shapes[MOTION] = encode_jpegs(policy, front, dtype, batch_size, before)
        parts.append(part)
    target.parent.mkdir(parents=True, exist_ok=True)
    write_parquet_file(
        target,
        pd.concat(parts, ignore_index=True),
        row_group_offsets=offsets,
        compression="UNCOMPRESSED",
        object_encoding={c: "bytes" for c in shapes},
        write_index=False,
        stats=False,
    )
    return rows, shapes


def _refuse_foreign_files(folder: StoragePath) -> None:
    """A stale cache is replaced whole, so it may hold only what its record lists: the record
    and its shards' feature files. Anything else there is the user's, and is never deleted."""
    record = read_json(folder / RECORD)
    splits = record.get("splits", {}) if isinstance(record, dict) else {}
    own = {RECORD, *(str(s) for info in splits.values() for s in info.get("shards", []))}
    foreign = sorted(
        str(p.relative_to(str(folder)))
        for p in folder.rglob("*")
        if p.is_file() and str(p.relative_to(str(folder))) not in own
    )
    if foreign:
        raise DrivelogError(
            f"{folder}: a stale feature cache that also holds {foreign[0]}, which drivelog "
            "features did not write; move it out, and run again"
        )


def run_features(
    shards: StoragePath,
    weights: Path,
    out: StoragePath | None = None,
    *,
    channel_scale: float | None = None,
    dtype: str = "float16",
    batch_size: int = 16,
    cameras: Sequence[str] | None = None,
    flow: Path | None = None,
    echo: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Cache the encoder's features over every split of SHARDS, for `cameras` (default: every
    camera the shards have; SV reads the front camera's alone), and with `flow` (MVF's flow
    weights, drivelog pretrain --flow) MVF's motion features; returns the record, with
    `folder`: where they are. A cache of these shards and encoder that holds these cameras
    and more (and these motion features) is current.

    Raises:
        DrivelogError: no shards, weights that do not fit, an unknown dtype or camera, flow
            without the front camera or without the shards' previous frames, or FEATURES
            holding something that is not drivelog's.
    """
    echo = echo or (lambda line: print(line, file=sys.stderr, flush=True))
    if dtype not in FEATURE_DTYPES:
        raise DrivelogError(f"--dtype {dtype}: choose one of {', '.join(FEATURE_DTYPES)}")
    manifest = read_manifest(shards)
    wanted = _cameras(shards, manifest, cameras)
    policy = _policy(shards, manifest, weights, channel_scale, flow, wanted)
    fingerprint = encoder_fingerprint(policy.encoder)
    motion = encoder_fingerprint(policy.flow_net) if policy.flow_net is not None else None
    root = features_root(shards, out)
    folder = root / folder_name(fingerprint)
    with atomic.sole_writer(root, "features"):
        # The same test of currency that training applies to a cache before it reads one.
        current, _ = find_feature_set(root, shards, fingerprint, wanted, motion)
        if current is not None:
            echo(f"{folder}: already made for this encoder, these shards and cameras")
            return {**read_json(folder / RECORD), "folder": str(folder)}
        if (folder / RECORD).is_file():
            _refuse_foreign_files(folder)
            echo(
                f"{folder}: stale (made from other shards or weights, for fewer cameras or "
                "without these motion features); making it again"
            )
        elif folder.exists():
            atomic.refuse_unless_own(folder, "drivelog features", lambda _: False)
        _remove_partials(root, folder.name)
        with atomic.atomic_path(folder) as tmp:
            encoder = {"fingerprint": fingerprint, "weights": str(weights.resolve())}
            flow_model = (
                {"fingerprint": motion, "weights": str(flow.resolve())} if flow and motion else None
            )
            models = (encoder, flow_model)
            record = _write_features(
                shards, manifest, tmp, policy, models, wanted, dtype, batch_size, echo
            )
    return {**record, "folder": str(folder)}


def _policy(
    shards: StoragePath,
    manifest: ShardManifest,
    weights: Path,
    channel_scale: float | None,
    flow: Path | None,
    cameras: list[str],
) -> DrivingPolicy:
    """The policy whose encoder (and, with `flow`, whose flow model) the features are of,
    loaded, on the GPU where there is one.

    Raises:
        DrivelogError: weights that do not fit; flow without the front camera asked for or
            without the shards' previous front frames.
    """
    if flow is not None and "front" not in cameras:
        raise DrivelogError(
            "--flow: MVF's motion features come with the front camera's; ask for it too"
        )
    if flow is not None and not manifest.has_flow:
        raise DrivelogError(
            f"{shards}: no previous front frames for optical flow; export with --flow"
        )
    scale = perception_scale(weights, channel_scale)
    policy = DrivingPolicy(ModelConfig(kind="mvf" if flow else "sv", channel_scale=scale))
    load_perception(policy, weights)
    if flow is not None:
        load_flow(policy, flow)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return policy.to(device).eval()


def _cameras(
    shards: StoragePath, manifest: ShardManifest, cameras: Sequence[str] | None
) -> list[str]:
    """The cameras asked for, in the shards' order; every one of the shards' by default. The
    error names the shards, not an option: the experiment asks for its variants' cameras.

    Raises:
        DrivelogError: a camera the shards do not have, or none asked for.
    """
    if cameras is None:
        return list(manifest.cameras)
    unknown = sorted(set(cameras) - set(manifest.cameras))
    if unknown or not cameras:
        have = ", ".join(manifest.cameras)
        what = f"no camera {unknown[0]}" if unknown else "no camera asked for"
        raise DrivelogError(f"{shards}: the shards have cameras {have}; {what}")
    return [c for c in manifest.cameras if c in cameras]


def _write_features(
    shards: StoragePath,
    manifest: ShardManifest,
    tmp: StoragePath,
    policy: DrivingPolicy,
    models: tuple[dict[str, str], dict[str, str] | None],
    cameras: list[str],
    dtype: str,
    batch_size: int,
    echo: Callable[[str], None],
) -> dict[str, Any]:
    """Every shard's features of `cameras` (and motion features) into the folder `tmp`, and
    its record last (`models`: the encoder's fingerprint and weights, and the flow model's,
    None without); the record."""
    t0, rows = time.monotonic(), 0
    splits: dict[str, Any] = {}
    shapes: dict[str, list[int]] = {}
    tmp.mkdir(parents=True)
    for split, info in manifest.splits.items():
        for shard in info.shards:
            done, shapes = _write_shard(
                shards / shard, tmp / shard, policy, cameras, dtype, batch_size
            )
            rows += done
            rate = rows * len(cameras) / max(time.monotonic() - t0, 1e-9)
            echo(f"features: {shard} ({rows} rows so far, {rate:.0f} images/s)")
        splits[split] = {"rows": info.rows, "shards": list(info.shards)}
    record = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "drivelog_version": __version__,
        "encoder": {**models[0], "model": policy.cfg.to_dict()},
        "shards": {"path": str(shards.resolve()), "sha256": shards_hash(shards)},
        "cameras": cameras,
        "dtype": dtype,
        "shape": shapes[cameras[0]],
        "motion": {**models[1], "shape": shapes[MOTION]} if models[1] is not None else None,
        "splits": splits,
        "seconds": time.monotonic() - t0,
    }
    atomic.write_json(tmp / RECORD, record)
    return record
