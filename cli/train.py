"""`drivelog train SHARDS --model M --out RUN`: train the paper's SV, MV or MVF policy."""

from __future__ import annotations

import argparse
import json
import os
from typing import Any

from cli.argtypes import ANYWHERE, LOCAL, OutputPath, add_resume, add_settings
from drivelog.config import TrainConfig
from drivelog.errors import DrivelogError
from drivelog.settings import from_args


def register(commands: Any) -> None:
    parser = commands.add_parser(
        "train",
        help="train the conditional imitation learning policy (SV, MV, MVF) on shards",
        description="Train a policy of Hawke et al. (2020) on SHARDS (drivelog export): the "
        "motion-plan loss over the horizon, frames sampled by their balance weight, SGD with "
        "momentum and a linearly decaying learning rate (the paper's recipe by default). "
        "Perception is frozen unless --e2e. Writes RUN/run.json, RUN/metrics.jsonl (loss, lr, "
        "samples/s; validation MAE and balanced MAE), checkpoints and RUN/model.safetensors. "
        "Runs on CUDA when present, else CPU; under torchrun, as distributed data parallel. "
        "See docs/train.md.",
    )
    parser.add_argument(
        "shards",
        type=ANYWHERE,
        nargs="?",
        metavar="SHARDS",
        help="made by drivelog export (folder or URL); required, except with --dry-run",
    )
    add_settings(parser, TrainConfig, "model")
    parser.add_argument(
        "--out",
        type=OutputPath("folder"),
        metavar="RUN",
        help="the run folder; required, except with --dry-run",
    )
    add_settings(parser, TrainConfig, "steps", "batch_size", "lr", "gamma")
    add_settings(parser, TrainConfig, "e2e")
    _add_inputs(parser)
    add_settings(
        parser,
        TrainConfig,
        "data_fraction",
        "channel_scale",
        "workers",
        "seed",
        "checkpoint_every",
        "val_every",
        "log_every",
    )
    add_resume(parser, "continue RUN from its checkpoint")
    parser.add_argument("--force", action="store_true", help="replace RUN if it exists")
    parser.add_argument(
        "--dry-run",
        action="store_true",
        help="build the model and print its parameter counts per group; train nothing",
    )
    parser.add_argument("--json", action="store_true", help="with --dry-run: print JSON")
    parser.set_defaults(run=run)


def _add_inputs(parser: argparse.ArgumentParser) -> None:
    """Where the weights of a run's frozen parts and its cached features come from."""
    parser.add_argument(
        "--perception-weights",
        type=LOCAL,
        metavar="FILE",
        help="encoder weights: drivelog pretrain's output, a checkpoint, or your own file",
    )
    parser.add_argument(
        "--flow-weights",
        metavar="FLOW",
        help="MVF's optical-flow model: drivelog pretrain --flow's output (required for mvf), "
        "or 'random' for an untrained one",
    )
    parser.add_argument(
        "--features",
        type=ANYWHERE,
        metavar="FEATURES",
        help="cached perception features (drivelog features; default: SHARDS/features)",
    )
    parser.add_argument(
        "--no-features",
        action="store_true",
        help="read the images even where cached features would serve",
    )
    parser.add_argument(
        "--from-run",
        type=LOCAL,
        metavar="RUN",
        help="start from another run's final model (e.g. the E2E fine-tune stage of SVE2EFT)",
    )


def run(args: argparse.Namespace) -> int:
    from drivelog.model import DrivingPolicy, ModelConfig

    if args.dry_run:
        counts = DrivingPolicy(
            ModelConfig(kind=args.model, channel_scale=args.channel_scale)
        ).parameter_counts()
        if args.json:
            print(json.dumps(counts))
        else:
            for group, count in counts.items():
                print(f"{group:10s} {count:>12,d}")
        return 0
    if args.shards is None or args.out is None:
        raise DrivelogError("give SHARDS and --out RUN (or --dry-run)")
    from drivelog.runs import final_model
    from pipelines.train import run_train

    record = run_train(
        args.shards,
        args.out,
        from_args(TrainConfig, args),
        resume=args.resume,
        force=args.force,
        perception_weights=args.perception_weights,
        flow_weights=args.flow_weights,
        init_run=args.from_run,
        stop_after=args.stop_after,
        features=False if args.no_features else (args.features or True),
    )
    if int(os.environ.get("RANK", "0")) != 0:
        return 0  # under torchrun, rank 0 reports
    print(f"run: {args.out} ({record['status']}, {record['steps_done']} steps)")
    if record["status"] == "complete":
        print(f"model: {final_model(args.out)}")
    if "validation" in record:
        v = record["validation"]
        print(
            f"validation balanced MAE: speed {v['speed']['balanced_mae']:.3f}, "
            f"steering {v['steering']['balanced_mae']:.3f}"
        )
    return 0
