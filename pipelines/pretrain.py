"""`drivelog pretrain DATASET... --out WEIGHTS`: the perception encoder, learnt from the logs.

Streams every camera image of the datasets (each worker its own ingest units, in a seeded
order), trains the encoder-decoder of `drivelog.pretrain` to reconstruct them and, where the
datasets hold the front camera's depth and segmentation, to predict those too; writes the
encoder's weights as safetensors, with the model configuration in the file's metadata.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from drivelog import __version__, atomic
from drivelog.dataset import label_column, open_dataset, read_parquet
from drivelog.errors import DrivelogError
from drivelog.images import decode_jpeg, decode_label
from drivelog.model import ModelConfig
from drivelog.pretrain import HEADS, Autoencoder, pretrain_losses
from drivelog.storage import StoragePath, remove
from drivelog.trainer import Budget, first_and_final, pretrain, pretrain_checkpoint
from drivelog.weights import (
    ENCODER,
    PERCEPTION_FORMAT,
    finished_summary,
    is_perception_weights,
    write_weights,
)
from pipelines.config import PretrainConfig


class CameraImages:
    """Every stored camera image of some datasets, shuffled per epoch, each with its labels:
    `image` (H, W, 3) uint8 RGB, `depth` (H, W) metres and `has_depth`, `segmentation` (H, W)
    class ids (-1 where the image has none). Only front images carry labels."""

    def __init__(self, datasets: Sequence[StoragePath], seed: int) -> None:
        self.files: list[tuple[StoragePath, list[str], list[str]]] = []
        self.depth, self.classes = False, 0
        for path in datasets:
            dataset = open_dataset(path)
            kinds = [k for k in dataset.labels if k in ("depth", "segmentation")]
            labels = [label_column(kind) for kind in kinds]
            self.depth |= "depth" in dataset.labels
            self.classes = max(self.classes, dataset.segmentation_classes if labels else 0)
            for image_file in dataset.image_files():
                self.files.append((image_file, dataset.cameras, labels))
        if not self.files:
            raise DrivelogError(
                f"{', '.join(map(str, datasets))}: no images to pretrain on (a dataset ingested "
                "without cameras has none)"
            )
        self.seed = seed

    def _sample(self, jpeg: bytes, depth: bytes, classes: bytes) -> dict[str, torch.Tensor]:
        image = decode_jpeg(jpeg)
        h, w = image.shape[:2]
        depth_m = decode_label(depth).astype(np.float32) / 1000 if depth else np.zeros((h, w))
        seg = decode_label(classes).astype(np.int64) if classes else np.full((h, w), -1)
        return {
            "image": torch.from_numpy(image),
            "depth": torch.from_numpy(np.asarray(depth_m, dtype=np.float32)),
            "has_depth": torch.tensor(bool(depth)),
            "segmentation": torch.from_numpy(np.asarray(seg, dtype=np.int64)),
        }

    def pieces(self) -> tuple[int, str]:
        return len(self.files), "image files (ingest units)"

    def stream(
        self, epoch: int, slot: int, slots: int, skip: int
    ) -> Iterator[dict[str, torch.Tensor]]:
        """Reader `slot` of `slots`: its share of the files in the epoch's order, each file's
        images in a shuffled order; the first `skip` are not decoded."""
        rng = np.random.default_rng([self.seed, epoch, slot])
        order = np.random.default_rng([self.seed, epoch]).permutation(len(self.files))
        for index in order[slot::slots]:
            path, cameras, labels = self.files[int(index)]
            table = read_parquet(path, cameras + labels)
            none = [b""] * len(table)
            items = []
            for camera in cameras:
                # Only the front camera has labels; the others get none of either kind.
                columns = {
                    kind: table[label_column(kind)]
                    if camera == "front" and label_column(kind) in table
                    else none
                    for kind in ("depth", "segmentation")
                }
                items += [
                    (bytes(j), bytes(d), bytes(g))
                    for j, d, g in zip(
                        table[camera], columns["depth"], columns["segmentation"], strict=True
                    )
                ]
            for k in rng.permutation(len(items)):
                if skip:
                    skip -= 1
                    continue
                yield self._sample(*items[int(k)])


def _loss(
    trained: torch.nn.Module, batch: dict[str, torch.Tensor]
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    parts = pretrain_losses(trained(batch["image"]), batch)
    return torch.stack(list(parts.values())).sum(), parts


@atomic.writes_to("out", "pretrain", folder=False, inputs=("datasets",))
def run_pretrain(
    datasets: Sequence[StoragePath],
    out: Path,
    cfg: PretrainConfig | None = None,
    echo: Callable[[str], None] | None = None,
    *,
    resume: bool = False,
    stop_after: int | None = None,
) -> dict[str, Any]:
    """Pretrain the encoder on the datasets' images; write WEIGHTS; return a summary (or,
    stopped by `stop_after`, `{"stopped_at": step}`; `resume` continues from the checkpoint
    beside WEIGHTS)."""
    cfg = cfg or PretrainConfig()
    echo = echo or (lambda line: print(line, file=sys.stderr, flush=True))
    run = {"config": asdict(cfg), "datasets": [str(p.resolve()) for p in datasets]}
    what = "drivelog perception weights"
    done = finished_summary(out, what, is_perception_weights, run, resume)
    if done is not None:
        echo(f"{out}: already trained ({cfg.steps} steps)")
        return done
    torch.manual_seed(cfg.seed)
    model_cfg = ModelConfig(channel_scale=cfg.channel_scale)
    images = CameraImages(datasets, cfg.seed)
    model = Autoencoder(model_cfg, images.depth, images.classes)

    empty = f"fewer images than one batch of {cfg.batch_size}"
    budget = Budget(
        cfg, out, run, True, empty, "pretrain step", "images", resume=resume, stop_after=stop_after
    )
    fitted = pretrain(model, images, _loss, HEADS, budget, echo)
    if fitted.not_written is not None:
        return fitted.not_written
    heads = first_and_final(fitted.parts, HEADS)
    summary = {
        "format": PERCEPTION_FORMAT,
        "drivelog_version": __version__,
        "config": run["config"],
        "model_config": model_cfg.to_dict(),
        "datasets": run["datasets"],
        "first_loss": heads["rgb"]["first"],
        "final_loss": heads["rgb"]["final"],
        "heads": heads,
    }
    write_weights(out, ENCODER, model.encoder, summary)
    remove(pretrain_checkpoint(out))
    return summary
