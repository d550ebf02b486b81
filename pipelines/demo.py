"""`drivelog demo`: every stage on built-in synthetic drives, end to end, on a CPU in minutes.

Three training drives (one becomes the validation split) and one held-out drive (another
town) are simulated, shown, ingested, annotated and balanced; the training dataset is exported
with the held-out one as the test split; the perception encoder is pretrained on the training
images; the SV model is trained briefly on top of it, evaluated on the held-out drive against
the constant predictor, and recorded for the Rerun viewer. The SV model trains from the frozen
encoder's cached output (drivelog features), as a user's would. The model is the paper's at a
quarter of its width, and the cameras half the synthetic default size in each direction, so
that it all runs on two cores.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

from drivelog import atomic
from drivelog.can import load_dbc
from drivelog.config import ExportConfig, SynthConfig, TrainConfig
from drivelog.drive.results import results_table
from drivelog.info import summarize_log
from drivelog.model import ModelConfig
from drivelog.progress import Progress
from drivelog.runs import final_model
from drivelog.shards import is_shards
from pipelines.chain import Chain
from pipelines.config import BASELINE, REPORT, DemoConfig, IngestConfig, PretrainConfig

TRAINING_SEEDS, HELD_OUT_SEED = (0, 2, 3), 1


#: What marks a folder as the demo's (a rerun replaces what the demo wrote in it).
RECORD = "demo.json"


@atomic.writes_to("out", "demo")
def run_demo(
    out: Path,
    cfg: DemoConfig,
    echo: Callable[[str], None],
    format_summary: Callable[[Any], str],
    format_table: Callable[[dict[str, Any]], str],
) -> dict[str, Any]:
    """Run every stage into `out` (empty, or the demo's: its RECORD); print where each output
    is; return the evaluation."""
    atomic.claim(out, RECORD, "demo", lambda f: is_shards(f / "shards"))
    chain = Chain(echo=echo, fresh=True)
    progress = Progress()
    drives = _drives(out, cfg, chain, progress)
    first = drives["dataset"][0]
    echo(f"sample logs: {', '.join(str(d.log) for v in drives.values() for d in v)}")
    echo(f"profile:     {first.profile}\ntruth:       {first.truth}\n")
    echo(format_summary(summarize_log(first.log, load_dbc(first.dbc))) + "\n")
    ingest = IngestConfig(workers=os.cpu_count() or 1)
    for name, drive_outputs in drives.items():
        dataset = out / name
        logs = [o.log for o in drive_outputs]
        made = chain.dataset(
            logs, drive_outputs[0].profile, dataset, ingest=ingest, progress=progress
        )
        counts, turns = made.ingest["counts"], made.routes["turns"]
        echo(
            f"dataset:     {dataset}  ({counts['kept_frames']} of {counts['front_frames']} "
            f"frames kept, {counts['episodes']} episodes; {turns['left']} left, "
            f"{turns['right']} right turns; balance report {dataset / REPORT}, "
            f"effective sample size {made.balance['effective_sample_size']:.0f})"
        )
    shards = out / "shards"
    export = ExportConfig(shard_mb=4, val_fraction=0.34)  # one drive of three
    manifest = chain.shards(
        [out / "dataset"], shards, [out / "heldout"], export, Progress(unit="rows")
    )
    splits = ", ".join(f"{s} {v.rows} rows" for s, v in manifest.splits.items())
    echo(f"shards:      {shards}  ({splits})")
    run = _train(out, cfg, chain, echo)
    results = chain.evaluate([run], shards, progress=progress)
    echo(f"\nheld-out drive (test split), open loop:\n{format_table(results)}\n")
    closed = chain.drives([str(run), BASELINE], out / "drives", shards=shards)
    echo(f"\nclosed loop in a town it never saw (docs/drive.md):\n{results_table(closed)}")
    for target in (out / "dataset", run):
        echo(f"recording:   {chain.recording(target)}  (open it with: rerun FILE)")
    return results


def _drives(out: Path, cfg: DemoConfig, chain: Chain, progress: Progress) -> dict[str, list[Any]]:
    """The three training drives and the held-out one, as logs."""
    synth = SynthConfig(camera_size=cfg.camera_size, labels=True)
    drives: dict[str, list[Any]] = {"dataset": [], "heldout": []}
    for seed in (*TRAINING_SEEDS, HELD_OUT_SEED):
        held_out = seed == HELD_OUT_SEED
        minutes = min(1.0, cfg.minutes) if held_out else cfg.minutes
        name = f"heldout-{seed}.mcap" if held_out else f"drive-{seed}.mcap"
        made = chain.logs(out / name, replace(synth, minutes=minutes, seed=seed), progress)
        drives["heldout" if held_out else "dataset"].append(made)
    return drives


def _train(out: Path, cfg: DemoConfig, chain: Chain, echo: Callable[[str], None]) -> Path:
    """Perception pretrained on the training drives, its features cached, and SV trained."""
    weights = out / "perception.safetensors"
    pretrain = PretrainConfig(
        steps=cfg.pretrain_steps, batch_size=16, channel_scale=cfg.channel_scale, workers=2
    )
    pretrained = chain.perception([out / "dataset"], weights, pretrain, echo)
    heads = ", ".join(
        f"{name} {v['first']:.3f} -> {v['final']:.3f}" for name, v in pretrained["heads"].items()
    )
    echo(f"perception:  {weights}  (pretraining losses: {heads})")
    train = TrainConfig(
        steps=cfg.steps,
        batch_size=32,
        channel_scale=cfg.channel_scale,
        log_every=50,
        val_every=max(cfg.steps // 2, 1),
        checkpoint_every=max(cfg.steps // 2, 1),
    )
    cameras = list(ModelConfig(kind=train.model).cameras)
    cached = chain.features(out / "shards", weights, cfg.channel_scale, cameras)
    echo(f"features:    {cached['folder']}  (the frozen encoder's output, for training)")
    run = chain.run(out / "shards", out / "run-sv", train, perception=weights, echo=echo)
    echo(f"run:         {run}  (model {final_model(run)})")
    return run
