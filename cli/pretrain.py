"""`drivelog pretrain DATASET... --out WEIGHTS`: perception weights learnt from the logs' images."""

from __future__ import annotations

import argparse
import os
from typing import Any

from cli.argtypes import ANYWHERE, OutputPath, add_resume, add_settings
from drivelog.errors import DrivelogError
from drivelog.settings import from_args
from pipelines.config import PretrainConfig


def register(commands: Any) -> None:
    parser = commands.add_parser(
        "pretrain",
        help="pretrain the perception encoder by reconstructing the datasets' images",
        description="Train the policy's perception encoder inside an encoder-decoder that "
        "reconstructs every camera image of the datasets (no weights can be downloaded: the "
        "logs teach it), and write the encoder's weights as safetensors for `drivelog train "
        "--perception-weights`; or, with --flow, MVF's optical-flow model for `drivelog train "
        "--flow-weights` (docs/flow.md). --channel-scale must match the policy's. See "
        "docs/train.md.",
    )
    parser.add_argument(
        "datasets",
        nargs="+",
        type=ANYWHERE,
        metavar="DATASET",
        help="ingested datasets (folders or URLs)",
    )
    parser.add_argument(
        "--out",
        type=OutputPath("file"),
        required=True,
        metavar="WEIGHTS",
        help="the .safetensors to write",
    )
    add_settings(
        parser, PretrainConfig, "steps", "batch_size", "lr", "channel_scale", "workers", "seed"
    )
    parser.add_argument(
        "--flow",
        action="store_true",
        help="train MVF's optical-flow model (PWC-Net) on consecutive front frames instead: "
        "supervised where the datasets hold true flow, self-supervised elsewhere "
        "(for drivelog train --model mvf --flow-weights)",
    )
    parser.add_argument(
        "--heldout",
        nargs="+",
        type=ANYWHERE,
        default=[],
        metavar="DATASET",
        help="with --flow: score the learned flow's end-point error against these datasets' "
        "true flow, beside DIS's",
    )
    parser.add_argument("--force", action="store_true", help="replace WEIGHTS if it exists")
    add_resume(
        parser,
        "continue from WEIGHTS.checkpoint, which a stopped or killed pretraining leaves "
        "(a finished one: nothing to do)",
    )
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from drivelog import atomic
    from pipelines.pretrain import run_pretrain
    from pipelines.pretrain_flow import run_pretrain_flow

    inputs = [args.datasets, args.heldout or []]
    replace = args.force or args.resume  # a resume replaces nothing it did not write
    atomic.refuse_existing(args.out, "pretrain", replace, folder=False, inputs=inputs)
    if args.heldout and not args.flow:
        raise DrivelogError("--heldout scores optical flow: it needs --flow")
    cfg = from_args(PretrainConfig, args)
    run_options = {"resume": args.resume, "stop_after": args.stop_after}
    if args.flow:
        summary = run_pretrain_flow(args.datasets, args.out, cfg, args.heldout, **run_options)
        if _stopped(summary, cfg):
            return 0
        losses = ", ".join(
            f"{name} {v['first']:.3f} -> {v['final']:.3f}" for name, v in summary["losses"].items()
        )
        print(f"flow weights: {args.out} (losses: {losses})")
        if "end_point_error" in summary:
            e = summary["end_point_error"]
            print(
                f"end-point error on {e['pairs']} held-out pairs: learned {e['learned']:.2f} px, "
                f"DIS {e['dis']:.2f} px, zero flow {e['zero']:.2f} px"
            )
        return 0
    summary = run_pretrain(args.datasets, args.out, cfg, **run_options)
    if _stopped(summary, cfg):
        return 0
    heads = ", ".join(
        f"{name} {v['first']:.3f} -> {v['final']:.3f}" for name, v in summary["heads"].items()
    )
    print(f"weights: {args.out} (losses: {heads})")
    return 0


def _stopped(summary: dict[str, Any], cfg: PretrainConfig) -> bool:
    """Whether there is nothing more to report: stopped early, or not rank 0 under torchrun."""
    if int(os.environ.get("RANK", "0")) != 0:
        return True
    if "stopped_at" not in summary:
        return False
    print(f"stopped at step {summary['stopped_at']} of {cfg.steps}; continue with --resume")
    return True
