"""`drivelog train`: SHARDS to a trained policy in RUN, resumable, on CPU, CUDA or under torchrun.

RUN/run.json (the record: config, shards, parameter counts, status), RUN/metrics.jsonl (one JSON
object per logged step and per validation), RUN/checkpoints/step-NNNNNNNN.safetensors (every
`checkpoint_every` steps) and RUN/model.safetensors (the final checkpoint). Under torchrun every
rank trains on its own part of the shards; rank 0 alone writes.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torch.utils.data import DataLoader

from drivelog import __version__, atomic
from drivelog.errors import DrivelogError
from drivelog.evaluate import open_loop_metrics, predict
from drivelog.loader import ShardDataset
from drivelog.model import DrivingPolicy, ModelConfig
from drivelog.records import files_hash, read_json
from drivelog.shards import MANIFEST, read_manifest
from drivelog.storage import StoragePath
from drivelog.train import (
    TrainConfig,
    batch_loss,
    load_checkpoint,
    load_perception,
    make_optimizer,
    model_from_checkpoint,
    save_checkpoint,
    target_stats,
    trainable_groups,
)
from pipelines.config import EVAL, RECORDING

log = logging.getLogger("drivelog.train")

RUN_FORMAT = "drivelog-run"
RUN_RECORD = "run.json"
METRICS = "metrics.jsonl"
FINAL = "model.safetensors"
CHECKPOINTS = "checkpoints"


def final_model(run: Path) -> Path:
    """A run's final checkpoint; one clear error when the run is not finished."""
    path = run / FINAL
    if not path.is_file():
        raise DrivelogError(f"{run}: no {FINAL}; is it a finished drivelog train run?")
    return path


def _is_run(out: Path) -> bool:
    record = read_json(out / RUN_RECORD)
    return isinstance(record, dict) and record.get("format") == RUN_FORMAT


def _remove_run(out: Path) -> None:
    """What --force replaces: the files of the drivelog run in `out` (its run.json says it is
    one), and what evaluate and view added to it; anything else of the user's stays there.

    Raises:
        DrivelogError: `out` holds something that is not a drivelog run.
    """
    atomic.refuse_unless_own(out, f"a drivelog run (no {RUN_RECORD} of one)", _is_run)
    if not out.exists():
        return
    for name in (CHECKPOINTS, METRICS, FINAL, EVAL, RECORDING, RUN_RECORD):  # the record last
        atomic.remove(out / name)


def distributed() -> tuple[int, int, torch.device]:
    """(rank, world size, device); joins the process group when started by torchrun."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    cuda = torch.cuda.is_available()
    local = int(os.environ.get("LOCAL_RANK", "0"))
    device = torch.device(f"cuda:{local}" if cuda else "cpu")
    if world > 1 and not torch.distributed.is_initialized():
        if cuda:
            torch.cuda.set_device(device)
        torch.distributed.init_process_group("nccl" if cuda else "gloo")
    rank = torch.distributed.get_rank() if world > 1 else 0
    return rank, world, device


def latest_checkpoint(run: Path) -> Path | None:
    found = sorted((run / CHECKPOINTS).glob("step-*.safetensors"))
    return found[-1] if found else None


def _logged_step(line: str) -> int | None:
    """The step of a metrics line; None for a line that is not a whole record."""
    try:
        row = json.loads(line)
    except ValueError:
        return None
    step = row.get("step") if isinstance(row, dict) else None
    return step if isinstance(step, int) else None


class _Metrics:
    """RUN/metrics.jsonl, appended to line by line (only rank 0 holds one)."""

    def __init__(self, path: Path, start_step: int) -> None:
        self.path = path
        # A resumed run drops what was logged after its checkpoint: the steps are redone. A line
        # that does not parse was torn by a kill in mid-write; it goes too.
        kept, torn = [], 0
        if path.is_file():
            for line in path.read_text(errors="replace").splitlines():
                step = _logged_step(line)
                if step is None:
                    torn += line.strip() != ""
                elif step <= start_step:
                    kept.append(line + "\n")
        if torn:
            log.warning("%s: %d unreadable lines dropped (torn by a kill)", path, torn)
        atomic.write_text(path, "".join(kept))

    def write(self, row: dict[str, Any]) -> None:
        with self.path.open("a") as f:
            f.write(json.dumps(row) + "\n")


def _validate(
    policy: DrivingPolicy, shards: StoragePath, cfg: TrainConfig, device: torch.device
) -> dict[str, Any] | None:
    manifest = read_manifest(shards)
    if manifest["splits"].get("val", {}).get("rows", 0) == 0:
        return None
    data = ShardDataset(
        shards,
        "val",
        cameras=list(policy.cfg.cameras),
        weighted=False,
        shuffle=False,
        batch_size=min(cfg.batch_size, 256),
        flow=policy.cfg.flow,
    )
    table = predict(policy, DataLoader(data, batch_size=None, num_workers=0), device)
    policy.train()
    return open_loop_metrics(table)


def _duration(seconds: float) -> str:
    if seconds == float("inf"):
        return "?"
    minutes, s = divmod(int(seconds), 60)
    hours, m = divmod(minutes, 60)
    return f"{hours} h {m:02d} min" if hours else f"{m} min {s:02d} s"


def _record(
    shards: StoragePath, cfg: TrainConfig, policy: DrivingPolicy, perception: str
) -> dict[str, Any]:
    trainable = trainable_groups(cfg)
    counts = policy.parameter_counts()
    return {
        "format": RUN_FORMAT,
        "format_version": 1,
        "drivelog_version": __version__,
        "config": cfg.to_dict(),
        "model": policy.cfg.to_dict(),
        "parameters": counts,
        "trainable_parameters": sum(counts[g] for g in trainable),
        "perception": perception,
        "shards": {
            "path": str(shards.resolve()),
            "sha256": files_hash([shards / MANIFEST]),
        },
    }


@atomic.writes_to("out", "train")
def run_train(
    shards: StoragePath,
    out: Path,
    cfg: TrainConfig | None = None,
    *,
    resume: bool = False,
    force: bool = False,
    perception_weights: Path | None = None,
    init_run: Path | None = None,
    stop_after: int | None = None,
    echo: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Train a policy on SHARDS into RUN; returns the run record.

    perception_weights: encoder weights (drivelog pretrain, a checkpoint, or a user's file).
    init_run: start from another run's final weights (the fine-tune stage of SVE2EFT).
    stop_after: stop (with a checkpoint) after this many steps of this invocation.

    Raises:
        DrivelogError: no shards, a RUN that exists without --resume/--force, weights that do
            not fit, a resume with another config.
    """
    cfg = cfg or TrainConfig()
    echo = echo or (lambda line: print(line, file=sys.stderr, flush=True))
    manifest = read_manifest(shards)
    if manifest["splits"].get("train", {}).get("rows", 0) == 0:
        raise DrivelogError(f"{shards}: the train split is empty")
    rank, world, device = distributed()
    if cfg.batch_size % world:
        raise DrivelogError(f"--batch-size {cfg.batch_size} does not split over {world} ranks")
    if len(manifest["splits"]["train"]["shards"]) < world:
        raise DrivelogError(
            f"{shards}: {len(manifest['splits']['train']['shards'])} training shards for "
            f"{world} ranks; export with a smaller --shard-mb"
        )
    record_path = out / RUN_RECORD
    if record_path.exists() and not (resume or force):
        raise DrivelogError(f"{out}: a run is there; pass --resume to continue or --force")
    if force and not resume and rank == 0:
        _remove_run(out)

    torch.manual_seed(cfg.seed)
    train_rows = ShardDataset(shards, "train", cameras=[], data_fraction=cfg.data_fraction)
    stats = target_stats(train_rows)
    policy = DrivingPolicy(ModelConfig(kind=cfg.model, width=cfg.width), stats)
    perception = "random initialisation"
    if init_run is not None:
        source = model_from_checkpoint(final_model(init_run))
        if source.cfg != policy.cfg:
            raise DrivelogError(f"{init_run}: a {source.cfg.kind} model of another shape")
        policy.load_state_dict(source.state_dict())
        perception = f"from run {init_run}"
    if perception_weights is not None:
        load_perception(policy, perception_weights)
        perception = str(perception_weights)
    if perception == "random initialisation" and not cfg.e2e and rank == 0:
        log.warning(
            "perception is frozen at its random initialisation; give --perception-weights "
            "(drivelog pretrain) or train end to end with --e2e"
        )
    policy.to(device)
    optimizer, schedule = make_optimizer(policy, cfg)
    record = _record(shards, cfg, policy, perception)

    # Where the data stream is: the epoch, and the batches each loader worker has delivered.
    step, epoch, consumed, next_worker = 0, 0, {}, 0
    checkpoint = latest_checkpoint(out) if resume else None
    if resume and record_path.exists():
        saved = read_json(record_path)
        if not _is_run(out):
            raise DrivelogError(
                f"{record_path}: damaged (not a drivelog run record), so the run cannot be "
                "resumed; move the folder aside and train again"
            )
        if saved["config"] != json.loads(json.dumps(record["config"])):
            raise DrivelogError(f"{out}: --resume with another configuration than the run's")
        if saved.get("status") == "complete":
            echo(f"{out}: already trained ({saved['steps_done']} steps)")
            return dict(saved)
    if checkpoint is not None:
        step, position = load_checkpoint(checkpoint, policy, optimizer, schedule)
        epoch = int(position["epoch"])
        consumed = {int(k): int(v) for k, v in position["consumed"].items()}
        next_worker = int(position.get("next_worker", 0))
        echo(f"resuming {out} at step {step}")
    model: nn.Module = policy
    if world > 1:
        model = nn.parallel.DistributedDataParallel(
            policy, device_ids=[device.index] if device.type == "cuda" else None
        )
    metrics = _Metrics(out / METRICS, step) if rank == 0 else None
    if rank == 0:
        (out / CHECKPOINTS).mkdir(parents=True, exist_ok=True)
        atomic.write_json(record_path, {**record, "status": "running", "steps_done": step})

    def checkpoint_now(path: Path) -> None:
        if rank == 0:
            position = {"epoch": epoch, "consumed": consumed, "next_worker": next_worker}
            save_checkpoint(path, policy, optimizer, schedule, step, position)

    stop = cfg.steps if stop_after is None else min(cfg.steps, step + stop_after)
    policy.train()
    last_t, last_step, t0, first = time.monotonic(), step, time.monotonic(), step
    validation: dict[str, Any] | None = None
    while step < stop:
        data = ShardDataset(
            shards,
            "train",
            cameras=list(policy.cfg.cameras),
            seed=cfg.seed,
            batch_size=cfg.batch_size // world,
            epoch_size=cfg.epoch_size,
            flow=policy.cfg.flow,
            data_fraction=cfg.data_fraction,
            skip_batches=consumed,
            first_worker=next_worker,
        )
        data.set_epoch(epoch)
        # No more workers than this rank has shards (the same count on resume: it keys the skip).
        workers = min(cfg.workers, max(len(data.shards) // world, 1))
        loader = DataLoader(
            data, batch_size=None, num_workers=workers, pin_memory=device.type == "cuda"
        )
        delivered = 0
        for delivered, batch in enumerate(loader, start=1):  # noqa: B007 (read after the loop)
            worker = int(batch["worker"])
            consumed[worker] = consumed.get(worker, 0) + 1
            next_worker = (worker + 1) % max(workers, 1)
            loss, per_signal = batch_loss(model, policy, batch, cfg)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            lr = schedule.get_last_lr()[0]
            schedule.step()
            step += 1
            if world > 1:
                torch.distributed.all_reduce(per_signal)
                per_signal /= world
            if metrics is not None and (step % cfg.log_every == 0 or step in (1, stop)):
                now = time.monotonic()
                rate = (step - last_step) * cfg.batch_size / max(now - last_t, 1e-9)
                left = (stop - step) * cfg.batch_size / rate if rate > 0 else float("inf")
                last_t, last_step = now, step
                speed_loss, steering_loss = (float(x) for x in per_signal)
                total = speed_loss * cfg.loss_weights[0] + steering_loss * cfg.loss_weights[1]
                metrics.write(
                    {
                        "step": step,
                        "loss": total,
                        "loss_speed": speed_loss,
                        "loss_steering": steering_loss,
                        "lr": lr,
                        "samples_per_s": rate,
                        "epoch": epoch,
                    }
                )
                echo(
                    f"step {step}/{cfg.steps}: loss {total:.4f} (speed "
                    f"{speed_loss:.4f}, steering {steering_loss:.4f}), lr {lr:.5f}, "
                    f"{rate:.0f} samples/s, {_duration(left)} left"
                )
            if metrics is not None and (step % cfg.val_every == 0 or step == cfg.steps):
                validation = _validate(policy, shards, cfg, device)
                if validation is not None:
                    metrics.write({"step": step, "split": "val", **validation})
                    echo(
                        f"step {step}: val balanced MAE speed "
                        f"{validation['speed']['balanced_mae']:.3f}, steering "
                        f"{validation['steering']['balanced_mae']:.3f}"
                    )
            if step % cfg.checkpoint_every == 0 and step < stop:
                checkpoint_now(out / CHECKPOINTS / f"step-{step:08d}.safetensors")
            if step >= stop:
                break
        else:
            if delivered == 0 and not consumed:
                raise DrivelogError(f"{shards}: an epoch of the train split gave no batch")
            epoch, consumed, next_worker = epoch + 1, {}, 0
    checkpoint_now(out / CHECKPOINTS / f"step-{step:08d}.safetensors")
    complete = step >= cfg.steps
    record.update(
        status="complete" if complete else "stopped",
        steps_done=step,
        seconds=time.monotonic() - t0,
        steps_this_run=step - first,
        world_size=world,
    )
    if validation is not None:
        record["validation"] = validation
    if rank == 0:
        if complete:
            checkpoint_now(out / FINAL)
        atomic.write_json(record_path, record)
    if world > 1:
        torch.distributed.barrier()
    return record
