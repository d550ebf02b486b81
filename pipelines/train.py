"""`drivelog train`: SHARDS to a trained policy in RUN, resumable, on CPU, CUDA or under torchrun.

RUN/run.json (the record: config, shards, parameter counts, status), RUN/metrics.jsonl (one JSON
object per logged step and per validation), RUN/checkpoints/step-NNNNNNNN.safetensors (every
`checkpoint_every` steps) and RUN/model.safetensors (the final checkpoint): the run folder's
format, drivelog.runs. Under torchrun every rank trains on its own part of the shards; rank 0
alone writes.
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
from torch import Tensor
from torch.utils.data import DataLoader

from drivelog import __version__, atomic
from drivelog.config import TrainConfig
from drivelog.errors import DrivelogError
from drivelog.evaluate import EVAL_BATCH, open_loop_metrics, predict
from drivelog.export import SPLITS
from drivelog.features import FeatureSet, cached_features
from drivelog.loader import ShardDataset
from drivelog.model import DrivingPolicy, ModelConfig
from drivelog.records import as_recorded, files_hash
from drivelog.runs import (
    CHECKPOINTS,
    EVAL,
    EVAL_FILES,
    FINAL,
    METRICS,
    RECORD,
    RunRecord,
    checkpoint_path,
    final_model,
    has_record,
    header,
    is_run,
    latest_checkpoint,
    read_run,
    write_record,
)
from drivelog.shards import MANIFEST, read_manifest, refuse_stale
from drivelog.storage import StoragePath, remove, remove_files
from drivelog.train import (
    CHECKPOINT_FORMAT,
    batch_loss,
    make_optimizer,
    model_from_checkpoint,
    target_stats,
    trainable_groups,
)
from drivelog.trainer import (
    Course,
    Fitted,
    Loss,
    Position,
    Source,
    Watch,
    distributed,
    finish,
    fit,
)
from drivelog.weights import load_flow, load_perception
from pipelines.config import RECORDING

log = logging.getLogger("drivelog.train")

#: `--flow-weights random`: MVF on an untrained flow model, asked for by name.
RANDOM_FLOW = "random"


def _remove_run(out: Path) -> None:
    """What --force replaces: the files of the drivelog run in `out` (its run.json says it is
    one), and what evaluate and view added to it; anything else of the user's stays there.

    Raises:
        DrivelogError: `out` holds something that is not a drivelog run.
    """
    atomic.refuse_unless_own(out, f"a drivelog run (no {RECORD} of one)", is_run)
    if not out.exists():
        return
    for name in (METRICS, FINAL, RECORDING):
        remove(out / name)
    remove_files(out / CHECKPOINTS, ("step-*.safetensors",))
    remove_files(out / EVAL, tuple(f"{s}{end}" for s in SPLITS for end in EVAL_FILES))
    remove(out / RECORD)  # the record last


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
    policy: DrivingPolicy,
    shards: StoragePath,
    cfg: TrainConfig,
    device: torch.device,
    features: FeatureSet | None,
) -> dict[str, Any] | None:
    manifest = read_manifest(shards)
    if manifest.rows("val") == 0:
        return None
    data = ShardDataset(
        shards,
        "val",
        cameras=list(policy.cfg.cameras),
        weighted=False,
        shuffle=False,
        batch_size=max(EVAL_BATCH, min(cfg.batch_size, 256)),
        flow=policy.cfg.flow,
        features=features,
    )
    table = predict(policy, DataLoader(data, batch_size=None, num_workers=0), device)
    policy.train()
    return open_loop_metrics(table)


def _record(
    shards: StoragePath, cfg: TrainConfig, policy: DrivingPolicy, perception: str
) -> dict[str, Any]:
    trainable = trainable_groups(cfg)
    counts = policy.parameter_counts()
    return {
        **header(),
        "drivelog_version": __version__,
        "config": cfg.to_dict(),
        "model": policy.cfg.to_dict(),
        "parameters": counts,
        "trainable_parameters": sum(counts[g] for g in trainable),
        "perception": perception,
        # What the policy sees (`drivelog drive` renders its cameras at this size).
        "images": {
            "cameras": list(policy.cfg.cameras),
            "size": read_manifest(shards).image_size,
        },
        "shards": {
            "path": str(shards.resolve()),
            "sha256": files_hash([shards / MANIFEST]),
        },
    }


def _check_shards(shards: StoragePath, cfg: TrainConfig, world: int) -> None:
    manifest = read_manifest(shards)
    refuse_stale(shards, manifest)
    if manifest.rows("train") == 0:
        raise DrivelogError(f"{shards}: the train split is empty")
    if manifest.rows("val") == 0 and os.environ.get("RANK", "0") == "0":
        log.warning(
            "%s: the validation split is empty (one training episode, or --val-fraction 0): "
            "training logs no validation metrics; export more episodes to see them",
            shards,
        )
    if cfg.batch_size % world:
        raise DrivelogError(f"--batch-size {cfg.batch_size} does not split over {world} ranks")
    if len(manifest.splits["train"].shards) < world:
        raise DrivelogError(
            f"{shards}: {len(manifest.splits['train'].shards)} training shards for "
            f"{world} ranks; export with a smaller --shard-mb"
        )


def _build_policy(
    shards: StoragePath,
    cfg: TrainConfig,
    perception_weights: Path | None,
    init_run: Path | None,
    master_process: bool,
    flow_weights: Path | str | None = None,
) -> tuple[DrivingPolicy, str, str | None]:
    """The policy to train, standardised on the training split, and where its perception's
    weights and (MVF) its flow model's came from."""
    train_rows = ShardDataset(shards, "train", cameras=[], data_fraction=cfg.data_fraction)
    policy = DrivingPolicy(
        ModelConfig(kind=cfg.model, channel_scale=cfg.channel_scale), target_stats(train_rows)
    )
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
    if perception == "random initialisation" and not cfg.e2e and master_process:
        log.warning(
            "perception is frozen at its random initialisation; give --perception-weights "
            "(drivelog pretrain) or train end to end with --e2e"
        )
    return policy, perception, _flow_source(policy, flow_weights, init_run, cfg, master_process)


def _flow_source(
    policy: DrivingPolicy,
    flow_weights: Path | str | None,
    init_run: Path | None,
    cfg: TrainConfig,
    master_process: bool,
) -> str | None:
    """Load MVF's flow model's weights; what they are, for the record (None: not MVF)."""
    if policy.flow_net is None:
        if flow_weights is not None:
            raise DrivelogError(f"--flow-weights: only MVF has a flow model, not {cfg.model}")
        return None
    if flow_weights == RANDOM_FLOW:
        if master_process and not cfg.e2e:
            log.warning("the flow model is frozen at its random initialisation, as asked")
        return "random initialisation"
    if flow_weights is not None:
        load_flow(policy, Path(flow_weights))
        return str(flow_weights)
    if init_run is not None:
        return f"from run {init_run}"
    raise DrivelogError(
        "mvf takes the features of a trained optical-flow model: give --flow-weights FLOW "
        f"(drivelog pretrain --flow), or --flow-weights {RANDOM_FLOW} for an untrained one"
    )


def _saved_run(out: Path, record: dict[str, Any]) -> RunRecord | None:
    """The saved record of the run that --resume continues (None: none is there yet).

    Raises:
        DrivelogError: the saved record is damaged or has another configuration.
    """
    if not has_record(out):
        return None
    try:
        saved = read_run(out)
    except DrivelogError as e:
        raise DrivelogError(
            f"{e}, so the run cannot be resumed; move the folder aside and train again"
        ) from None
    if saved.config != as_recorded(record["config"]):
        raise DrivelogError(f"{out}: --resume with another configuration than the run's")
    return saved


#: Loader workers by default: reading images, and reading cached features (TrainConfig.workers).
DEFAULT_WORKERS = {"images": 2, "features": 0}


def _loader_workers(cfg: TrainConfig, features: FeatureSet | None, saved: RunRecord | None) -> int:
    """The loader's workers: as set, else by what is read; a resumed run (`saved`: its record)
    keeps its own count whatever it reads now (the count keys which batches each worker had
    delivered)."""
    if cfg.workers is not None:
        return cfg.workers
    if saved is not None and isinstance(saved.data.get("loader_workers"), int):
        return int(saved.data["loader_workers"])
    return DEFAULT_WORKERS["images" if features is None else "features"]


def _source(
    shards: StoragePath,
    cfg: TrainConfig,
    policy: DrivingPolicy,
    features: FeatureSet | None,
    workers: int,
) -> Source:
    """The train split as this rank reads it from a position: one pass per epoch, the first
    from the epoch at the position past the batches already consumed in it."""

    def source(pos: Position, world: int) -> tuple[ShardDataset, int]:
        data = ShardDataset(
            shards,
            "train",
            cameras=list(policy.cfg.cameras),
            seed=cfg.seed,
            batch_size=cfg.batch_size // world,
            epoch_size=cfg.epoch_size,
            flow=policy.cfg.flow,
            data_fraction=cfg.data_fraction,
            skip_batches=pos.consumed,
            first_worker=pos.next_worker,
            features=features,
            passes_advance_epochs=True,
        )
        data.set_epoch(pos.epoch)
        # No more workers than this rank has shards (the same count on resume: it keys the skip).
        return data, min(workers, max(len(data.shards) // world, 1))

    return source


class _Watch(Watch):
    """What rank 0 adds to a policy's run: RUN/metrics.jsonl (a row at each progress line and
    each validation), the running record, and validation every `cfg.val_every` steps."""

    def __init__(
        self,
        out: Path,
        record: dict[str, Any],
        cfg: TrainConfig,
        validate: Callable[[], dict[str, Any] | None],
        echo: Callable[[str], None],
    ) -> None:
        self.out, self.record, self.cfg, self.validate, self.echo = out, record, cfg, validate, echo
        self.validation: dict[str, Any] | None = None

    def started(self, pos: Position) -> None:
        self.metrics = _Metrics(self.out / METRICS, pos.step)
        (self.out / CHECKPOINTS).mkdir(parents=True, exist_ok=True)
        write_record(self.out, {**self.record, "status": "running", "steps_done": pos.step})

    def _total(self, values: dict[str, float]) -> float:
        weights = self.cfg.loss_weights
        return values["speed"] * weights[0] + values["steering"] * weights[1]

    def describe(self, values: dict[str, float], seen: dict[str, list[float]], lr: float) -> str:
        return (
            f"loss {self._total(values):.4f} (speed {values['speed']:.4f}, steering "
            f"{values['steering']:.4f}), lr {lr:.5f}"
        )

    def logged(self, pos: Position, values: dict[str, float], lr: float, rate: float) -> None:
        self.metrics.write(
            {
                "step": pos.step,
                "loss": self._total(values),
                "loss_speed": values["speed"],
                "loss_steering": values["steering"],
                "lr": lr,
                "samples_per_s": rate,
                "epoch": pos.epoch,
            }
        )

    def stepped(self, pos: Position) -> None:
        if not (pos.step % self.cfg.val_every == 0 or pos.step == self.cfg.steps):
            return
        validation = self.validate()
        if validation is None:
            return
        self.validation = validation
        self.metrics.write({"step": pos.step, "split": "val", **validation})
        self.echo(
            f"step {pos.step}: val balanced MAE speed {validation['speed']['balanced_mae']:.3f}, "
            f"steering {validation['steering']['balanced_mae']:.3f}"
        )


def _start(
    shards: StoragePath, out: Path, cfg: TrainConfig, world: int, resume: bool, force: bool
) -> None:
    """Refuse shards that cannot train this run and a run folder in the way; with `force`,
    rank 0 removes the run that is there."""
    _check_shards(shards, cfg, world)
    if has_record(out) and not (resume or force):
        raise DrivelogError(f"{out}: a run is there; pass --resume to continue or --force")
    if force and not resume and int(os.environ.get("RANK", "0")) == 0:
        _remove_run(out)


def _setup(
    shards: StoragePath,
    cfg: TrainConfig,
    world: int,
    perception_weights: Path | None,
    flow_weights: Path | str | None,
    init_run: Path | None,
    features: StoragePath | bool,
    echo: Callable[[str], None],
) -> tuple[DrivingPolicy, FeatureSet | None, dict[str, Any]]:
    """The policy and what it reads (cached features or images), and the run's record."""
    master_process = torch.distributed.get_rank() == 0 if world > 1 else True
    torch.manual_seed(cfg.seed)
    policy, perception, flow = _build_policy(
        shards, cfg, perception_weights, init_run, master_process, flow_weights
    )
    end_to_end = "perception trains end to end" if cfg.e2e else None
    feature_set, inputs = cached_features(shards, policy, features, end_to_end)
    if master_process:
        echo(f"training from {inputs}")
    record = {**_record(shards, cfg, policy, perception), "flow": flow, "inputs": inputs}
    return policy, feature_set, record


def _loss(cfg: TrainConfig, policy: DrivingPolicy) -> Loss:
    def loss(model: torch.nn.Module, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, Tensor]]:
        total, per_signal = batch_loss(model, policy, batch, cfg)
        return total, {"speed": per_signal[0], "steering": per_signal[1]}

    return loss


def _course(
    shards: StoragePath, out: Path, cfg: TrainConfig, policy: DrivingPolicy, stop_after: int | None
) -> Course:
    return Course(
        cfg.steps,
        cfg.batch_size,
        ("speed", "steering"),
        lambda step: checkpoint_path(out, step),
        CHECKPOINT_FORMAT,
        f"{shards}: an epoch of the train split gave no batch",
        stop_after=stop_after,
        checkpoint_every=cfg.checkpoint_every,
        log_every=cfg.log_every,
        model_config=policy.cfg.to_dict(),
    )


def _finish(
    out: Path,
    record: dict[str, Any],
    fitted: Fitted,
    validation: dict[str, Any] | None,
    seconds: float,
    world: int,
) -> dict[str, Any]:
    """The run's record, with the last validation; rank 0 writes it, and the final model when
    the run is complete (its last checkpoint); every rank returns it once rank 0 has written."""
    record.update(
        status="complete" if fitted.complete else "stopped",
        steps_done=fitted.step,
        seconds=seconds,
        steps_this_run=fitted.step - fitted.first,
        world_size=world,
    )
    if validation is not None:
        record["validation"] = validation
    if fitted.master:
        if fitted.complete:
            atomic.write_bytes(out / FINAL, fitted.checkpoint.read_bytes())
        write_record(out, record)
    finish(world)
    return record


@atomic.writes_to("out", "train", inputs=("shards", "perception_weights", "init_run"))
def run_train(
    shards: StoragePath,
    out: Path,
    cfg: TrainConfig | None = None,
    *,
    resume: bool = False,
    force: bool = False,
    perception_weights: Path | None = None,
    flow_weights: Path | str | None = None,
    init_run: Path | None = None,
    stop_after: int | None = None,
    features: StoragePath | bool = True,
    echo: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Train a policy on SHARDS into RUN; returns the run record.

    perception_weights: encoder weights (drivelog pretrain, a checkpoint, or a user's file).
    flow_weights: MVF's flow model (drivelog pretrain --flow), or "random" by name; MVF
        refuses to train without one unless it starts from `init_run`.
    init_run: start from another run's final weights (the fine-tune stage of SVE2EFT).
    stop_after: stop (with a checkpoint) after this many steps of this invocation.
    features: where cached perception features are looked for (FEATURES; True: SHARDS/
        features; False: never): they stand for the images when they are this run's frozen
        encoder's, over these shards (drivelog features); otherwise images are read.

    Raises:
        DrivelogError: no shards, a RUN that exists without --resume/--force, weights that do
            not fit, a resume with another config.
    """
    cfg = cfg or TrainConfig()
    echo = echo or (lambda line: print(line, file=sys.stderr, flush=True))
    _, world, device = distributed()
    _start(shards, out, cfg, world, resume, force)
    policy, feature_set, record = _setup(
        shards, cfg, world, perception_weights, flow_weights, init_run, features, echo
    )
    saved = _saved_run(out, record) if resume else None
    if saved is not None and saved.complete:
        echo(f"{out}: already trained ({saved.steps_done} steps)")
        return dict(saved.data)
    record["loader_workers"] = workers = _loader_workers(cfg, feature_set, saved)

    def validate() -> dict[str, Any] | None:
        return _validate(policy, shards, cfg, device, feature_set)

    watch = _Watch(out, record, cfg, validate, echo)
    t0 = time.monotonic()
    fitted = fit(
        policy,
        _loss(cfg, policy),
        _source(shards, cfg, policy, feature_set, workers),
        lambda _: make_optimizer(policy, cfg),
        _course(shards, out, cfg, policy, stop_after),
        watch,
        echo,
        latest_checkpoint(out) if resume else None,
    )
    return _finish(out, record, fitted, watch.validation, time.monotonic() - t0, world)
