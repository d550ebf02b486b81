"""Training samples/s through the real data path against the same model fed ready tensors.

A one-minute synthetic drive at 320x180 is ingested, balanced and exported; then `run_train`
(the loader with 2 workers: weighted sampling, shuffling, JPEG decoding; the paper's SV model
at full width, perception frozen) is timed against a loop that trains the same model on one
ready-made batch of the same shape, in the same process. Warm-up steps are left out of both;
the two alternate, 2 rounds, and so does the data path with the loader's block reuse off
(drivelog.blocks), for reference.

The second case is where the loader, not the model, sets the pace: a small SV (channel scale
0.25) on cached features (`drivelog features`, of an untrained encoder: the speed is the same), with
small epochs (128 samples, 4 batches) so that the run crosses an epoch every 4 steps, with the
loader as it ships for cached features (read in the trainer's process: `--workers` unset).
Against the same model on a ready batch of cached features. Its steps take 3 to 6 ms; each
side times 100 of them after 50 of warm-up, 16 rounds, the side that goes first alternating,
and the run logs a metrics row every 50 steps, a run's default (until 2026-12-25: 400 steps a
side, 6 rounds, the data path always first, a row every 5 steps; one side took 2 s, and the
machine's speed swings by a third within seconds, so that three sittings of the same tree gave
medians of 0.82, 0.87 and 0.87 where 20 rounds of 100 steps, the first side alternating, gave
0.87, 0.90 and 0.91: the shorter the pair, the more of a swing its two sides share; a row every
5 steps wrote ten times the rows a run writes, the benchmark's own cost).

Prints the rates and each case's ratio of the data path as it ships to the ready tensors: the
median over rounds of the round's ratio, the two sides of a round back to back (until
2026-12-25 the best rate of each side over its rounds, which pairs minutes apart on a host
whose speed swings two-fold within minutes; printed beside it). The bar for both: the data
path costs at most 10 %, ratio >= 0.9.
"""

from __future__ import annotations

import json
import os
import shutil
import statistics
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import torch
from safetensors.torch import save_file
from table import report_figure

from drivelog.blocks import REUSE_SWITCH
from drivelog.config import ExportConfig, SynthConfig, TrainConfig
from drivelog.features import FeatureSet, cached_features
from drivelog.loader import ShardDataset
from drivelog.model import DrivingPolicy, ModelConfig
from drivelog.runs import METRICS
from drivelog.train import batch_loss, make_optimizer
from drivelog.weights import load_perception
from pipelines.balance import run_balance
from pipelines.export import run_export
from pipelines.features import run_features
from pipelines.ingest import IngestConfig, run_ingest
from pipelines.routes import run_routes
from pipelines.synth import run_synth
from pipelines.train import run_train

REQUIRED = 0.9
BATCH, STEPS, WARMUP, LOG_EVERY = 32, 40, 10, 5
ROUNDS = 2
SMALL_SCALE, SMALL_EPOCH, SMALL_STEPS, SMALL_ROUNDS = 0.25, 128, 100, 16
#: The small case's warm-up steps, and its metrics row every as many: a run's default
#: (--log-every), where the steps are timed from the rows a run writes.
SMALL_WARMUP = TrainConfig().log_every


def ready_tensor_rate(
    shards: Path,
    cfg: TrainConfig,
    weights: Path | None = None,
    features: bool = False,
    warmup: int = WARMUP,
) -> float:
    """Samples/s of the same training step on one batch already in memory (of cached
    features, with `features`), over the steps of `cfg` after the warm-up."""
    policy = DrivingPolicy(ModelConfig(kind=cfg.model, channel_scale=cfg.channel_scale))
    feature_set: FeatureSet | None = None
    if weights is not None:
        load_perception(policy, weights)
    if features:
        feature_set, _ = cached_features(shards, policy, True)
        assert feature_set is not None, "the features were not made"
    batch = next(
        iter(
            ShardDataset(shards, "train", cameras=["front"], batch_size=BATCH, features=feature_set)
        )
    )
    optimizer, _ = make_optimizer(policy, cfg)
    policy.train()
    for step in range(cfg.steps):
        if step == warmup:
            t0 = time.perf_counter()
        loss, _ = batch_loss(policy, policy, batch, cfg)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
    return (cfg.steps - warmup) * BATCH / (time.perf_counter() - t0)


def logged_rate(run: Path, warmup: int, log_every: int, batch: int) -> float:
    """Samples/s that a run logged (RUN/metrics.jsonl), over the steps after the warm-up."""
    rows = [json.loads(line) for line in (run / METRICS).read_text().splitlines()]
    timed = [r for r in rows if "samples_per_s" in r and r["step"] > warmup]
    # Each row's rate covers the log_every steps before it: average the time, not the rate.
    seconds = sum(log_every * batch / r["samples_per_s"] for r in timed)
    return len(timed) * log_every * batch / seconds


def data_path_rate(
    shards: Path, out: Path, cfg: TrainConfig, weights: Path | None = None, warmup: int = WARMUP
) -> float:
    """Samples/s that run_train logs, over the steps after the warm-up."""
    record = run_train(shards, out, cfg, perception_weights=weights, echo=lambda _: None)
    assert record["inputs"].startswith("cached") == (weights is not None), record["inputs"]
    return logged_rate(out, warmup, cfg.log_every, BATCH)


def paired_ratio(loaded: list[float], ready: list[float]) -> float:
    """The median over rounds of each round's data path / ready tensors: the two sides of a
    round run back to back, so the machine's swings in speed (two-fold within minutes on this
    host: benchmarks/bench_machine.py) reach both alike, where the best of each side may
    come from different minutes."""
    return float(statistics.median(a / b for a, b in zip(loaded, ready, strict=True)))


def best(loaded: list[float], ready: list[float]) -> str:
    return f"{max(loaded) / max(ready):.3f}"


def rates(values: list[float]) -> str:
    return " ".join(f"{v:8.1f}" for v in values)


def encoder_weights(path: Path, channel_scale: float) -> Path:
    """An untrained encoder as a user's weights file: what `drivelog features` caches from."""
    torch.manual_seed(0)
    encoder = DrivingPolicy(ModelConfig(channel_scale=channel_scale)).encoder.state_dict()
    save_file({f"encoder.{k}": v.contiguous() for k, v in encoder.items()}, str(path))
    return path


def main() -> int:
    root = Path(tempfile.mkdtemp(prefix="bench-train-"))
    try:
        synth = run_synth(root / "drive.mcap", "mcap", SynthConfig(minutes=1.0, seed=5))
        run_ingest([synth.log], synth.profile, root / "ds", IngestConfig(workers=2))
        run_routes(root / "ds")
        run_balance(root / "ds")
        run_export([root / "ds"], root / "shards", cfg=ExportConfig(val_fraction=0, shard_mb=4))
        cfg = TrainConfig(
            steps=WARMUP + STEPS,
            batch_size=BATCH,
            log_every=LOG_EVERY,
            val_every=10**9,
            checkpoint_every=10**9,
        )
        weights = encoder_weights(root / "encoder.safetensors", SMALL_SCALE)
        run_features(root / "shards", weights, channel_scale=SMALL_SCALE, echo=lambda _: None)
        small = replace(
            cfg,
            steps=SMALL_WARMUP + SMALL_STEPS,
            channel_scale=SMALL_SCALE,
            epoch_size=SMALL_EPOCH,
            log_every=SMALL_WARMUP,
        )

        def ready_small() -> float:
            return ready_tensor_rate(root / "shards", small, weights, True, SMALL_WARMUP)

        loaded, ready, fresh, small_loaded, small_ready = [], [], [], [], []
        for k in range(ROUNDS):
            loaded.append(data_path_rate(root / "shards", root / f"run{k}", cfg))
            ready.append(ready_tensor_rate(root / "shards", cfg))
            os.environ[REUSE_SWITCH] = "0"
            try:
                fresh.append(data_path_rate(root / "shards", root / f"fresh{k}", cfg))
            finally:
                del os.environ[REUSE_SWITCH]
        for k in range(SMALL_ROUNDS):
            run = root / f"small{k}"
            if k % 2:
                small_ready.append(ready_small())
            small_loaded.append(data_path_rate(root / "shards", run, small, weights, SMALL_WARMUP))
            if not k % 2:
                small_ready.append(ready_small())
        ratio, small_ratio = paired_ratio(loaded, ready), paired_ratio(small_loaded, small_ready)
        print(f"training, SV at 320x180, batch {BATCH}, perception frozen, CPU")
        print(f"  ready tensors:  {rates(ready)} samples/s")
        print(f"  data path:      {rates(loaded)} samples/s (2 loader workers)")
        print(f"  without reuse:  {rates(fresh)} samples/s (the loader's block reuse off)")
        print(
            f"  ratio:          {ratio:8.3f} (median of rounds; best / best {best(loaded, ready)})"
        )
        print(f"SV at channel scale {SMALL_SCALE:g} on cached features, epochs of {SMALL_EPOCH}")
        print(f"  ready features: {rates(small_ready)} samples/s")
        print(f"  data path:      {rates(small_loaded)} samples/s (read in the trainer's process)")
        print(
            f"  ratio:          {small_ratio:8.3f} "
            f"(median of rounds; best / best {best(small_loaded, small_ready)})"
        )
        met = report_figure(
            "training data path / ready tensors (SV, images)",
            ratio,
            "the same model on a batch in memory",
            at_least=REQUIRED,
        )
        met &= report_figure(
            "training data path / ready tensors (small SV, cached features)",
            small_ratio,
            "the same model on a batch of features in memory",
            at_least=REQUIRED,
        )
        return 0 if met else 1
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
