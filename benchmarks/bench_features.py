"""Training samples/s from cached perception features against training from the images.

A one-minute synthetic drive at 320x180 is ingested, balanced and exported; a (random, frozen)
full-width encoder is saved as perception weights and `drivelog features` caches its output.
Then `run_train` trains the paper's SV at full width, perception frozen, through the real data
path (2 loader workers), once reading the images (JPEG decoding and the encoder in every step)
and once reading the cached features, in the same process on the same shards; warm-up steps are
left out, the two alternate, best of 2 rounds each. Prints both rates, the cost of making the
cache, its disk per hour of driving, and the ratio (the bar: at least 10x) on the last line.
"""

from __future__ import annotations

import math
import shutil
import sys
import tempfile
import time
from pathlib import Path

import torch
from bench_train import logged_rate  # the benchmarks' folder is on the path of a script
from safetensors.torch import save_file
from table import report_figure

from drivelog.config import ExportConfig, SynthConfig, TrainConfig
from drivelog.model import DrivingPolicy, ModelConfig
from pipelines.balance import run_balance
from pipelines.export import run_export
from pipelines.features import run_features
from pipelines.ingest import IngestConfig, run_ingest
from pipelines.routes import run_routes
from pipelines.synth import run_synth
from pipelines.train import run_train

REQUIRED = 10.0
BATCH, WARMUP, LOG_EVERY = 32, 5, 5
STEPS = {False: 30, True: 300}  # timed steps: images, features
ROUNDS = 2
FRAMES_PER_HOUR = 15 * 3600


def rate(shards: Path, out: Path, weights: Path, features: bool) -> float:
    """Samples/s that run_train logs over the steps after the warm-up."""
    cfg = TrainConfig(
        steps=WARMUP + STEPS[features],
        batch_size=BATCH,
        log_every=LOG_EVERY,
        val_every=10**9,
        checkpoint_every=10**9,
    )
    record = run_train(
        shards, out, cfg, perception_weights=weights, features=features, echo=lambda _: None
    )
    assert record["inputs"].startswith("cached" if features else "images"), record["inputs"]
    return logged_rate(out, WARMUP, LOG_EVERY, BATCH)


def main() -> int:
    root = Path(tempfile.mkdtemp(prefix="bench-features-"))
    try:
        synth = run_synth(root / "drive.mcap", "mcap", SynthConfig(minutes=1.0, seed=5))
        run_ingest([synth.log], synth.profile, root / "ds", IngestConfig(workers=2))
        run_routes(root / "ds")
        run_balance(root / "ds")
        shards = root / "shards"
        run_export([root / "ds"], shards, cfg=ExportConfig(val_fraction=0, shard_mb=4))
        torch.manual_seed(0)
        encoder = DrivingPolicy(ModelConfig()).encoder.state_dict()
        weights = root / "perception.safetensors"
        save_file({f"encoder.{k}": v.contiguous() for k, v in encoder.items()}, str(weights))
        t0 = time.perf_counter()
        made = run_features(shards, weights, echo=lambda _: None)
        making = time.perf_counter() - t0
        images = sum(s["rows"] for s in made["splits"].values()) * len(made["cameras"])
        frame_bytes = math.prod(made["shape"]) * 2  # float16
        best = {False: 0.0, True: 0.0}
        for k in range(ROUNDS):
            for features in (False, True):
                out = root / f"run-{int(features)}-{k}"
                best[features] = max(best[features], rate(shards, out, weights, features))
        ratio = best[True] / best[False]
        print(f"training, SV at full width, 320x180, batch {BATCH}, perception frozen, CPU")
        print(f"  from images:    {best[False]:8.1f} samples/s (JPEG decoding and the encoder)")
        print(f"  from features:  {best[True]:8.1f} samples/s (drivelog features' cache)")
        print(
            f"  the cache:      {images / making:8.1f} images/s to make; "
            f"{frame_bytes / 1e3:.1f} kB per frame and camera, "
            f"{frame_bytes * FRAMES_PER_HOUR / 1e9:.2f} GB per camera-hour at 15 Hz"
        )
        print(f"  ratio:          {ratio:8.1f} (required >= {REQUIRED:g})")
        met = report_figure(
            "training on cached features / on images",
            ratio,
            "the same training from images",
            at_least=REQUIRED,
        )
        return 0 if met else 1
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
