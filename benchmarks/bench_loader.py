"""The shard loader's samples/s against the bare decode of the same JPEGs, in the same run.

A one-minute synthetic drive at 320x180 is ingested and exported; then the loader (a
DataLoader with 2 workers, weighted and shuffled, three cameras decoded per sample) is timed
against a pool of 2 processes that only decode the same JPEGs from memory (with the loader's
own decoder, `decode_jpeg`). The two alternate, best of 4 rounds each, and so does the loader
with its block reuse off (drivelog.blocks), for reference. Prints the rates and the ratio of
the loader as it ships to the bare decode (the bar: 0.8).
"""

from __future__ import annotations

import multiprocessing
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import cv2
import torch
from table import report_figure

from drivelog.config import ExportConfig, SynthConfig
from drivelog.dataset import read_parquet
from drivelog.images import decode_jpeg
from drivelog.loader import ShardDataset
from pipelines.export import run_export
from pipelines.ingest import IngestConfig, run_ingest
from pipelines.synth import run_synth

WORKERS = 2
REQUIRED = 0.8
ROUNDS = 4


def _one_thread() -> None:
    # As in DataLoader workers: one thread each, the processes being the parallelism.
    cv2.setNumThreads(1)
    torch.set_num_threads(1)


def _decode_and_return(row: tuple[bytes, ...]) -> torch.Tensor:
    return torch.stack([torch.from_numpy(decode_jpeg(b)) for b in row])


def _decode(row: tuple[bytes, ...]) -> int:
    return int(_decode_and_return(row).shape[0])


def _loader_run(
    shards: Path, epoch_size: int, context: Any, reuse_blocks: bool
) -> tuple[int, float]:
    """(samples, seconds) of one epoch through the loader, timed from its first batch on (the
    workers' start-up is not its rate)."""
    data = ShardDataset(
        shards, "train", epoch_size=epoch_size, batch_size=64, reuse_blocks=reuse_blocks
    )
    loader = torch.utils.data.DataLoader(
        data, batch_size=None, num_workers=WORKERS, multiprocessing_context=context
    )
    batches = iter(loader)
    first = next(batches)
    start = time.perf_counter()
    samples = sum(batch["speed"].shape[0] for batch in batches)
    seconds = time.perf_counter() - start
    del first
    return samples, seconds


def main() -> int:
    root = Path(tempfile.mkdtemp(prefix="bench-loader-"))
    try:
        synth = run_synth(root / "drive.mcap", "mcap", SynthConfig(minutes=1.0, seed=4))
        run_ingest([synth.log], synth.profile, root / "ds", IngestConfig(workers=2))
        # Commands and weights play no part in decoding speed: exported as straight, weight 1.
        unannotated = ExportConfig(val_fraction=0, shard_mb=4, allow_unannotated=True)
        manifest = run_export([root / "ds"], root / "shards", cfg=unannotated)
        cameras = list(manifest.cameras)
        rows = [
            tuple(bytes(b) for b in values)
            for name in manifest.splits["train"].shards
            for values in read_parquet(root / "shards" / name, cameras).itertuples(index=False)
        ]
        context = multiprocessing.get_context("forkserver")
        loader_s = bare_s = returned_s = fresh_s = float("inf")
        samples = 0
        with context.Pool(WORKERS, initializer=_one_thread) as pool:
            pool.map(_decode, rows[:WORKERS])  # started and warm before the clock runs
            for _ in range(ROUNDS):  # best of each, alternating: the machine's load varies
                samples, seconds = _loader_run(root / "shards", 4 * len(rows), context, True)
                loader_s = min(loader_s, seconds)
                fresh_s = min(
                    fresh_s, _loader_run(root / "shards", 4 * len(rows), context, False)[1]
                )
                start = time.perf_counter()
                for _ in pool.imap_unordered(_decode, rows * 4, chunksize=32):
                    pass
                bare_s = min(bare_s, time.perf_counter() - start)
                start = time.perf_counter()
                for _ in pool.imap_unordered(_decode_and_return, rows * 4, chunksize=32):
                    pass
                returned_s = min(returned_s, time.perf_counter() - start)
    finally:
        shutil.rmtree(root, ignore_errors=True)
    loader_rate, bare_rate = samples / loader_s, 4 * len(rows) / bare_s
    ratio = loader_rate / bare_rate
    print(f"{len(rows)} rows, {len(cameras)} cameras of 320x180 per sample, {WORKERS} workers")
    print(f"loader:      {loader_rate:7.0f} samples/s ({samples} samples in {loader_s:.2f} s)")
    print(f"bare decode: {bare_rate:7.0f} samples/s (images decoded and dropped)")
    print(f"loader without block reuse: {samples / fresh_s:7.0f} samples/s (a fresh block a batch)")
    print(
        f"for reference, the same decode handing its images back to the parent: "
        f"{4 * len(rows) / returned_s:.0f} samples/s"
    )
    print(f"ratio: {ratio:.2f} (required: {REQUIRED})")
    met = report_figure(
        "shard loader / bare decode loop",
        ratio,
        "decoding the same JPEGs in as many processes",
        at_least=REQUIRED,
    )
    return 0 if met else 1


if __name__ == "__main__":
    sys.exit(main())
