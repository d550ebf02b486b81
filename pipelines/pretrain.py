"""`drivelog pretrain DATASET... --out WEIGHTS`: the perception encoder, learnt from the logs.

Streams every camera image of the datasets (each worker its own ingest units, in a seeded
order), trains the encoder-decoder of `drivelog.pretrain` to reconstruct them, and writes the
encoder's weights as safetensors, with the model configuration in the file's metadata.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import save_file
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from drivelog import __version__, atomic
from drivelog.dataset import open_dataset, read_parquet
from drivelog.errors import DrivelogError
from drivelog.loader import decode_rgb
from drivelog.model import ModelConfig
from drivelog.pretrain import Autoencoder, reconstruction_loss

WEIGHTS_FORMAT = "drivelog-perception"


@dataclass(frozen=True)
class PretrainConfig:
    steps: int = 5000
    batch_size: int = 32
    lr: float = 1e-3  # AdamW: reconstruction trains faster with it than with SGD
    width: float = 1.0  # must match the policy's --width
    workers: int = 2
    seed: int = 0


class CameraImages(IterableDataset[torch.Tensor]):
    """Every stored camera image of some datasets, as (H, W, 3) uint8 RGB, shuffled per epoch."""

    def __init__(self, datasets: list[Path], seed: int) -> None:
        self.files: list[tuple[Path, list[str]]] = []
        for path in datasets:
            dataset = open_dataset(path)
            for image_file in sorted((dataset.path / "logs").glob("*/images/*.parquet")):
                self.files.append((image_file, dataset.cameras))
        if not self.files:
            raise DrivelogError(f"{', '.join(map(str, datasets))}: no images to pretrain on")
        self.seed, self.epoch = seed, 0

    def __iter__(self) -> Iterator[torch.Tensor]:
        worker = get_worker_info()
        wid, workers = (worker.id, worker.num_workers) if worker is not None else (0, 1)
        rng = np.random.default_rng([self.seed, self.epoch, wid])
        order = np.random.default_rng([self.seed, self.epoch]).permutation(len(self.files))
        for index in order[wid::workers]:
            path, cameras = self.files[int(index)]
            table = read_parquet(path, cameras)
            jpegs = [bytes(b) for camera in cameras for b in table[camera]]
            for k in rng.permutation(len(jpegs)):
                yield torch.from_numpy(decode_rgb(jpegs[int(k)]))


def run_pretrain(
    datasets: list[Path],
    out: Path,
    cfg: PretrainConfig | None = None,
    echo: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Pretrain the encoder on the datasets' images; write WEIGHTS; return a summary."""
    cfg = cfg or PretrainConfig()
    echo = echo or (lambda line: print(line, file=sys.stderr, flush=True))
    torch.manual_seed(cfg.seed)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    model_cfg = ModelConfig(width=cfg.width)
    model = Autoencoder(model_cfg).to(device)
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=1e-4)
    images = CameraImages(datasets, cfg.seed)
    step, losses, t0, last = 0, [], time.monotonic(), time.monotonic()
    model.train()
    while step < cfg.steps:
        loader = DataLoader(
            images, batch_size=cfg.batch_size, num_workers=cfg.workers, drop_last=True
        )
        got = 0
        for batch in loader:
            got += 1
            out_rgb, target = model(batch.to(device))
            loss = reconstruction_loss(out_rgb, target)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            step += 1
            losses.append(loss.item())
            if time.monotonic() - last >= 5 or step in (1, cfg.steps):
                last = time.monotonic()
                rate = step * cfg.batch_size / max(last - t0, 1e-9)
                echo(
                    f"pretrain step {step}/{cfg.steps}: L1 {np.mean(losses[-50:]):.4f}, "
                    f"{rate:.0f} images/s"
                )
            if step >= cfg.steps:
                break
        if got == 0:
            raise DrivelogError(f"fewer images than one batch of {cfg.batch_size}")
        images.epoch += 1
    summary = {
        "format": WEIGHTS_FORMAT,
        "drivelog_version": __version__,
        "config": asdict(cfg),
        "model_config": model_cfg.to_dict(),
        "datasets": [str(p.resolve()) for p in datasets],
        "first_loss": losses[0],
        "final_loss": float(np.mean(losses[-50:])),
    }
    tensors = {
        f"encoder.{k}": v.detach().cpu().contiguous() for k, v in model.encoder.state_dict().items()
    }
    with atomic.atomic_path(out) as tmp:
        save_file(tensors, str(tmp), metadata={k: json.dumps(v) for k, v in summary.items()})
    return summary
