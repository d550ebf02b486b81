"""`fit`, the one training loop of the policy (`drivelog train`) and both pretrainings
(`drivelog pretrain`, `--flow`): each is a model, a loss, a data source, its optimizer and a
`Course` (how far, what batches, where its checkpoints go), and a `Watch` for what its run adds
(the policy's metrics and validation). The loop owns the rest: the process group under torchrun,
the device, optimizer steps epoch after epoch with the losses averaged over the ranks, the
progress line, and checkpoints that hold all of it, so that a resumed run sees the very batches,
and takes the very steps, it would have taken.

A data source plays one epoch per pass (a persistent loader worker iterates its own copy, which
the trainer's process cannot reach), makes whole batches in its loader worker, names the reader
that made each (`worker`), and passes over the batches a position says each reader delivered
before a resume: `drivelog.loader.ShardDataset` for the policy, `Batches` over a pretraining's
samples (`pretrain`).
"""

from __future__ import annotations

import json
import os
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from safetensors.torch import load_file
from torch import Tensor, nn
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from drivelog import atomic
from drivelog.errors import DrivelogError
from drivelog.loader import rank_and_world
from drivelog.train import model_state, read_metadata, write_safetensors

#: A run's loss: the model as this rank trains it (DDP-wrapped under torchrun) and a batch, to
#: the loss to step on and its named parts (those the batch had), to report.
Loss = Callable[[nn.Module, dict[str, Tensor]], tuple[Tensor, dict[str, Tensor]]]
#: The optimizer of a model, and its learning-rate schedule (None: a constant rate).
Optimizers = Callable[
    [nn.Module], tuple[torch.optim.Optimizer, torch.optim.lr_scheduler.LRScheduler | None]
]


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


def parallel(model: nn.Module, device: torch.device, world: int) -> nn.Module:
    """`model` as this rank trains it: wrapped for DistributedDataParallel under torchrun."""
    if world == 1:
        return model
    return nn.parallel.DistributedDataParallel(
        model, device_ids=[device.index] if device.type == "cuda" else None
    )


def finish(world: int) -> None:
    """Every rank waits here for the others (rank 0's writes) before it returns."""
    if world > 1:
        torch.distributed.barrier()


@dataclass
class Position:
    """Where a run is: its optimizer step, and where the data stream is (the epoch, the batches
    each loader worker has delivered in it, the worker whose batch comes next), all of which a
    checkpoint keeps so that a resumed run sees the very batches it would have seen."""

    step: int = 0
    epoch: int = 0
    consumed: dict[int, int] = field(default_factory=dict)
    next_worker: int = 0

    def took(self, worker: int, workers: int) -> None:
        self.consumed[worker] = self.consumed.get(worker, 0) + 1
        self.next_worker = (worker + 1) % max(workers, 1)

    def next_epoch(self) -> None:
        self.epoch, self.consumed, self.next_worker = self.epoch + 1, {}, 0

    def data_state(self) -> dict[str, Any]:
        return {"epoch": self.epoch, "consumed": self.consumed, "next_worker": self.next_worker}

    @classmethod
    def restored(cls, step: int, data: dict[str, Any]) -> Position:
        consumed = {int(k): int(v) for k, v in data["consumed"].items()}
        return cls(step, int(data["epoch"]), consumed, int(data.get("next_worker", 0)))


#: A run's data from a position, under `world` ranks: one epoch per pass, whole batches, each
#: naming its reader (`worker`); and how many loader workers read it.
Source = Callable[[Position, int], tuple[IterableDataset[dict[str, Tensor]], int]]


class Samples(Protocol):
    """A pretraining's samples: one epoch's share of a reader, in its seeded order."""

    def pieces(self) -> tuple[int, str]:
        """How many pieces the readers share out, and what a piece is ("image files")."""
        ...

    def stream(self, epoch: int, slot: int, slots: int, skip: int) -> Iterator[dict[str, Tensor]]:
        """Reader `slot` of `slots`' samples of `epoch`, the first `skip` passed over (not
        decoded, where the samples can)."""
        ...


class Batches(IterableDataset[dict[str, Tensor]]):
    """Samples batched in the loader worker that reads them, as DataLoader's own batching
    would (each reader its own batches; `drop_last`: its last, short one left out), each batch
    naming its reader; each rank's readers read their own share (slot rank * readers + reader).
    The first pass starts at `pos`; each later pass is the next epoch from its start."""

    def __init__(self, samples: Samples, batch_size: int, drop_last: bool, pos: Position) -> None:
        self.samples, self.batch_size, self.drop_last = samples, batch_size, drop_last
        self.epoch, self.skip, self.first = pos.epoch, dict(pos.consumed), pos.next_worker
        self._passes = 0

    def __iter__(self) -> Iterator[dict[str, Tensor]]:
        if self._passes:
            self.epoch, self.skip, self.first = self.epoch + 1, {}, 0
        self._passes += 1
        worker = get_worker_info()
        reader, readers = (
            ((worker.id + self.first) % worker.num_workers, worker.num_workers)
            if worker is not None
            else (0, 1)
        )
        rank, world = rank_and_world()
        slot, slots = rank * readers + reader, world * readers
        skip = self.skip.get(reader, 0) * self.batch_size
        batch: list[dict[str, Tensor]] = []
        for sample in self.samples.stream(self.epoch, slot, slots, skip):
            batch.append(sample)
            if len(batch) == self.batch_size:
                yield _collate(batch, reader)
                batch = []
        if batch and not self.drop_last:
            yield _collate(batch, reader)


def _collate(samples: list[dict[str, Tensor]], reader: int) -> dict[str, Tensor]:
    batch = {name: torch.stack([s[name] for s in samples]) for name in samples[0]}
    return {**batch, "worker": torch.tensor(reader)}


#: Read in the trainer's process, batches are read up to this many at a time (and up to
#: READ_AHEAD_BYTES of them), across the ends of epochs: a training step leaves the loader's
#: code and data out of the CPU's caches, so that the first batch read after a step costs
#: about twice the next (a small model's batch of cached features; docs/train.md).
READ_AHEAD_BATCHES, READ_AHEAD_BYTES = 16, 32 * 2**20


class ReadAhead:
    """The passes of `data`, each its next epoch, as a loader: each pass yields its epoch's
    batches, read READ_AHEAD_BATCHES (or READ_AHEAD_BYTES) at a time from one stream of
    passes, so that a read may run into the next epochs. The same batches in the same order
    as the passes read one batch at a time; an error the data raises comes up to a read early.
    """

    def __init__(self, data: Iterable[dict[str, Tensor]]) -> None:
        self.stream = self._passes(data)
        self.read: deque[dict[str, Tensor] | None] = deque()

    @staticmethod
    def _passes(data: Iterable[dict[str, Tensor]]) -> Iterator[dict[str, Tensor] | None]:
        while True:
            yield from data
            yield None  # the end of a pass

    def __iter__(self) -> Iterator[dict[str, Tensor]]:
        while True:
            if not self.read:
                self._read()
            batch = self.read.popleft()
            if batch is None:
                return
            yield batch

    def _read(self) -> None:
        size = 0
        while len(self.read) < READ_AHEAD_BATCHES and size < READ_AHEAD_BYTES:
            batch = next(self.stream)
            self.read.append(batch)
            size += sum(t.nbytes for t in batch.values()) if batch is not None else 0


def _loader(
    data: IterableDataset[Any], workers: int, device: torch.device
) -> Iterable[dict[str, Tensor]]:
    """The one loader of a run: its workers persist from epoch to epoch. Read in this process
    onto the CPU, the dataset read ahead is its own loader (ReadAhead): a DataLoader would add
    nothing but a profiler scope a batch (a tenth of the loader's time there, profiled) and a
    draw from torch's random state each epoch (docs/train.md)."""
    if workers == 0 and device.type != "cuda":
        return ReadAhead(data)
    return DataLoader(
        data,
        batch_size=None,
        num_workers=workers,
        pin_memory=device.type == "cuda",
        persistent_workers=workers > 0,
    )


def _steps(
    data: Iterable[dict[str, Tensor]],
    readers: int,
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    schedule: torch.optim.lr_scheduler.LRScheduler | None,
    loss: Callable[[dict[str, Tensor]], tuple[Tensor, Tensor]],
    pos: Position,
    stop: int,
    empty: str,
) -> Iterator[tuple[Tensor, float]]:
    """Optimizer steps up to step `stop`, epoch after epoch, advancing `pos`; yields after each
    step its loss's parts (averaged over the ranks) and the learning rate it used.

    Raises:
        DrivelogError: an epoch gave no batch (`empty` says why).
    """
    world = torch.distributed.get_world_size() if torch.distributed.is_initialized() else 1
    model.train()
    while pos.step < stop:
        delivered = False
        for batch in data:
            delivered = True
            pos.took(int(batch["worker"]), readers)
            total, parts = loss(batch)
            optimizer.zero_grad(set_to_none=True)
            total.backward()
            optimizer.step()
            lr = float(optimizer.param_groups[0]["lr"])
            if schedule is not None:
                schedule.step()
            pos.step += 1
            if world > 1:
                torch.distributed.all_reduce(parts)
                parts /= world
            yield parts, lr
            if pos.step >= stop:
                return
        if not delivered and not pos.consumed:
            raise DrivelogError(empty)
        pos.next_epoch()


def _rng_tensors() -> dict[str, Tensor]:
    out = {"rng.torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        for i, state in enumerate(torch.cuda.get_rng_state_all()):
            out[f"rng.cuda.{i}"] = state
    return out


def save_checkpoint(
    path: Path,
    fmt: str,
    model: nn.Module,
    model_config: dict[str, Any],
    optimizer: torch.optim.Optimizer,
    schedule: torch.optim.lr_scheduler.LRScheduler | None,
    pos: Position,
    extra: dict[str, str] | None = None,
) -> None:
    """Write a checkpoint atomically: model, optimizer, schedule, RNG, step, data position
    (and `extra` metadata: what else the run must carry over a resume)."""
    tensors = {f"model.{k}": v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    opt = optimizer.state_dict()
    for index, values in opt["state"].items():
        for name, value in values.items():
            if isinstance(value, Tensor):
                tensors[f"optimizer.{index}.{name}"] = value.detach().cpu().contiguous()
    tensors.update(_rng_tensors())
    metadata = {
        "format": fmt,
        "step": str(pos.step),
        "model_config": json.dumps(model_config),
        "param_groups": json.dumps(opt["param_groups"]),
    }
    if schedule is not None:
        metadata["schedule"] = json.dumps(schedule.state_dict().get("last_epoch", pos.step))
    metadata["state"] = json.dumps(pos.data_state())
    write_safetensors(path, tensors, {**metadata, **(extra or {})})


def load_checkpoint(
    path: Path,
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    schedule: torch.optim.lr_scheduler.LRScheduler | None,
) -> tuple[Position, dict[str, str]]:
    """Restore everything `save_checkpoint` wrote; the run's position, and the metadata."""
    metadata = read_metadata(path)
    tensors = load_file(str(path))
    model.load_state_dict(model_state(tensors))
    device = next(model.parameters()).device
    state: dict[int, dict[str, Tensor]] = {}
    for key, value in tensors.items():
        if key.startswith("optimizer."):
            _, index, name = key.split(".", 2)
            state.setdefault(int(index), {})[name] = value.to(device)
    optimizer.load_state_dict(
        {"state": state, "param_groups": json.loads(metadata["param_groups"])}
    )
    if schedule is not None:
        schedule.last_epoch = int(json.loads(metadata["schedule"]))
        schedule._last_lr = [g["lr"] for g in optimizer.param_groups]
    torch.set_rng_state(tensors["rng.torch"])
    if torch.cuda.is_available():
        states = [tensors[k] for k in sorted(tensors) if k.startswith("rng.cuda.")]
        if states:
            torch.cuda.set_rng_state_all(states)
    pos = Position.restored(int(metadata["step"]), json.loads(metadata["state"]))
    return pos, metadata


#: The format of a pretraining's checkpoint (`WEIGHTS.checkpoint`, beside its weights).
PRETRAIN_CHECKPOINT = "drivelog-pretrain-checkpoint"
#: A part's first value and this many of its latest are kept: all a summary and a report show.
RECENT = 50


def pretrain_checkpoint(weights: Path) -> Path:
    """Where a pretraining keeps its checkpoint until its weights are written."""
    return weights.with_name(weights.name + ".checkpoint")


def is_pretrain_checkpoint(path: Path) -> bool:
    try:
        return path.is_file() and read_metadata(path).get("format") == PRETRAIN_CHECKPOINT
    except DrivelogError:  # not a safetensors file
        return False


@dataclass(frozen=True)
class Course:
    """How a run trains: how far, in what batches, what it reports and where it checkpoints."""

    steps: int  # the run's length
    batch_size: int  # the global batch: under torchrun each rank its share
    names: tuple[str, ...]  # the loss's parts, in the order they are kept and reported
    checkpoint: Callable[[int], Path]  # where the checkpoint of a step goes
    checkpoint_format: str
    empty: str  # the error when an epoch gives not one batch
    stop_after: int | None = None  # steps of this invocation, then a checkpoint
    checkpoint_every: int = 500
    log_every: int | None = None  # a progress line every K steps (None: every 5 s)
    label: str = "step"  # the progress line's start: "pretrain step 10/300: ..."
    unit: str = "samples"  # what the rate counts
    model_config: dict[str, Any] = field(default_factory=dict)  # a checkpoint's record of it
    identity: str = ""  # what the run is (its config, its data), for a checkpoint's "run"

    def stop(self, step: int) -> int:
        """Where an invocation that starts at `step` stops."""
        return self.steps if self.stop_after is None else min(self.steps, step + self.stop_after)


class Watch:
    """What rank 0 does as a run goes, besides stepping and checkpointing: a run overrides
    what it adds (the policy's metrics file and validation)."""

    def started(self, pos: Position) -> None:
        """Before the first step of an invocation, from `pos` (a resume's, or step 0)."""

    def describe(self, values: dict[str, float], seen: dict[str, list[float]], lr: float) -> str:
        """A progress line's losses: by default each part's mean over its latest (RECENT)."""
        return ", ".join(f"{k} {np.mean(v[-RECENT:]):.4f}" for k, v in seen.items())

    def logged(self, pos: Position, values: dict[str, float], lr: float, rate: float) -> None:
        """At each progress line: this step's parts, its learning rate, the rate since the
        last line."""

    def stepped(self, pos: Position) -> None:
        """After each step, once it is reported."""


def _duration(seconds: float) -> str:
    """A time left, as a progress line gives it ("?" when it cannot be told yet)."""
    if seconds == float("inf"):
        return "?"
    minutes, s = divmod(int(seconds), 60)
    hours, m = divmod(minutes, 60)
    return f"{hours} h {m:02d} min" if hours else f"{m} min {s:02d} s"


class _Progress:
    """The progress line's rule: at an invocation's first and last step and every
    `log_every` steps (or 5 s), with the rate since the last line and the time left."""

    def __init__(self, course: Course, first: int, stop: int) -> None:
        self.course, self.first, self.stop = course, first, stop
        self.last_t, self.last_step = time.monotonic(), first

    def due(self, step: int) -> bool:
        every = self.course.log_every
        regular = step % every == 0 if every else time.monotonic() - self.last_t >= 5
        return regular or step in (self.first + 1, self.stop)

    def rate(self, step: int) -> tuple[float, float]:
        """The rate since the last line (units a second), and the seconds left to the stop."""
        now = time.monotonic()
        rate = (step - self.last_step) * self.course.batch_size / max(now - self.last_t, 1e-9)
        self.last_t, self.last_step = now, step
        left = (self.stop - step) * self.course.batch_size / rate if rate > 0 else float("inf")
        return rate, left

    def line(self, step: int, losses: str, rate: float, left: float) -> str:
        c = self.course
        speed = f"{rate:.0f}" if rate >= 10 else f"{rate:.1f}"
        return f"{c.label} {step}/{c.steps}: {losses}, {speed} {c.unit}/s, {_duration(left)} left"


def _keep(seen: dict[str, list[float]], values: dict[str, float]) -> None:
    """Each part's first value and its latest RECENT."""
    for name, value in values.items():
        kept = seen.setdefault(name, [])
        kept.append(value)
        if len(kept) > RECENT + 1:
            del kept[1]


@dataclass
class Fitted:
    """What an invocation of a run did: each part's first and latest values, where it
    stopped, and its last checkpoint (rank 0 wrote it)."""

    parts: dict[str, list[float]]
    first: int  # the step it started from
    step: int
    complete: bool
    master: bool  # this process is rank 0, the one that writes
    checkpoint: Path

    @property
    def not_written(self) -> dict[str, Any] | None:
        """What a pretraining returns where this process writes no weights: stopped early
        (`{"stopped_at": step}`), or under torchrun a rank other than 0 (`{}`)."""
        if not self.complete:
            return {"stopped_at": self.step}
        return None if self.master else {}


def fit(
    model: nn.Module,
    loss: Loss,
    source: Source,
    optimizers: Optimizers,
    course: Course,
    watch: Watch,
    echo: Callable[[str], None],
    resume_from: Path | None = None,
) -> Fitted:
    """Train `model` on this rank's device and share of the data up to `course.steps` (or
    `stop_after` steps of them), from the checkpoint `resume_from` where given (exactly where
    it stopped: the model, the optimizer and its schedule, the RNG, the data's position); a
    progress line by `course`'s rule, a checkpoint every `checkpoint_every` steps and one where
    it stops, all of them rank 0's.

    Raises:
        DrivelogError: a batch that does not split over the ranks, an empty epoch.
    """
    rank, world, device = distributed()
    if course.batch_size % world:
        raise DrivelogError(f"--batch-size {course.batch_size} does not split over {world} ranks")
    model.to(device)
    optimizer, schedule = optimizers(model)
    pos, seen = Position(), {}
    if resume_from is not None:
        pos, metadata = load_checkpoint(resume_from, model, optimizer, schedule)
        seen = json.loads(metadata.get("parts", "{}"))
        if rank == 0:
            echo(f"resuming {resume_from} at step {pos.step}")
    stop = course.stop(pos.step)
    dataset, readers = source(pos, world)
    data = _loader(dataset, readers, device)
    trained = parallel(model, device, world)

    nan = torch.tensor(float("nan"), device=device)  # a part the batch did not have

    def batch_loss(batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        # On the CPU, where the batch is already: .to() on each field is a call a field, the
        # code of each cold after the step before (a small model's data path, bench_train).
        on_device = (
            batch
            if device.type == "cpu"
            else {k: v.to(device, non_blocking=True) for k, v in batch.items()}
        )
        total, parts = loss(trained, on_device)
        values = [parts.get(name, nan).detach().to(torch.float64) for name in course.names]
        return total, torch.stack(values)

    def save() -> None:
        extra = {"parts": json.dumps(seen)} | ({"run": course.identity} if course.identity else {})
        path = course.checkpoint(pos.step)
        save_checkpoint(
            path,
            course.checkpoint_format,
            model,
            course.model_config,
            optimizer,
            schedule,
            pos,
            extra,
        )

    first = pos.step
    if rank == 0:
        watch.started(pos)
    progress = _Progress(course, pos.step, stop)
    for parts, lr in _steps(
        data, readers, trained, optimizer, schedule, batch_loss, pos, stop, course.empty
    ):
        if rank:
            continue  # the other ranks only train
        # NaN: the part was not in the batch (on every rank).
        values = {k: v for k, v in zip(course.names, parts.tolist(), strict=True) if v == v}
        _keep(seen, values)
        if progress.due(pos.step):
            rate, left = progress.rate(pos.step)
            watch.logged(pos, values, lr, rate)
            echo(progress.line(pos.step, watch.describe(values, seen, lr), rate, left))
        watch.stepped(pos)
        if pos.step % course.checkpoint_every == 0 and pos.step < stop:
            save()
    if rank == 0:
        save()
    finish(world)
    complete = pos.step >= course.steps
    return Fitted(seen, first, pos.step, complete, rank == 0, course.checkpoint(pos.step))


def adamw(lr: float) -> Optimizers:
    """A pretraining's optimizer: AdamW at a constant rate."""
    return lambda model: (
        torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4),
        None,
    )


class Settings(Protocol):
    """A pretraining's settings that its run reads (pipelines.config.PretrainConfig)."""

    @property
    def steps(self) -> int: ...
    @property
    def batch_size(self) -> int: ...  # the global batch: under torchrun each rank its share
    @property
    def workers(self) -> int: ...
    @property
    def lr(self) -> float: ...


@dataclass(frozen=True)
class Budget:
    """How long and in what batches a pretraining runs, and how it keeps its checkpoint."""

    settings: Settings
    weights: Path  # what the pretraining writes; its checkpoint lies beside until then
    run: dict[str, Any]  # what the run is (its config, its data): a resume must be the same
    drop_last: bool  # a reader's last, short batch of an epoch is left out
    empty: str  # the error when an epoch gives not one batch
    label: str  # the progress line's start ("pretrain step")
    unit: str  # what its rate counts ("images")
    resume: bool = False  # from the checkpoint, where there is one
    stop_after: int | None = None  # steps of this invocation, then a checkpoint
    checkpoint_every: int = 500

    @property
    def checkpoint(self) -> Path:
        return pretrain_checkpoint(self.weights)


def first_and_final(parts: dict[str, list[float]], names: Iterable[str]) -> dict[str, Any]:
    """For a summary: each named part's first value and the mean of its latest (RECENT)."""
    return {
        k: {"first": parts[k][0], "final": float(np.mean(parts[k][-RECENT:]))}
        for k in names
        if parts.get(k)
    }


def pretrain(
    model: nn.Module,
    samples: Samples,
    loss: Loss,
    names: tuple[str, ...],
    budget: Budget,
    echo: Callable[[str], None],
) -> Fitted:
    """A pretraining: `fit` with AdamW on `samples` batched in their readers, a progress line
    every 5 s, its one checkpoint beside its weights (from which `budget.resume` continues,
    where the run is the same), and the checkpoint left for the weights' writer to remove.

    Raises:
        DrivelogError: fewer pieces of data than ranks, a file at the checkpoint's path that
            is not drivelog's, a resume of another run; and what `fit` raises.
    """
    settings = budget.settings
    _, world, _ = distributed()
    count, piece = samples.pieces()
    if count < world:
        raise DrivelogError(
            f"{count} {piece} for {world} ranks: each rank reads its own; run fewer"
        )
    atomic.refuse_unless_own(
        budget.checkpoint, "a drivelog pretraining checkpoint", is_pretrain_checkpoint
    )
    identity = json.dumps(budget.run, sort_keys=True)
    resume_from = None
    if budget.resume and budget.checkpoint.is_file():
        if read_metadata(budget.checkpoint).get("run") != identity:
            raise DrivelogError(
                f"{budget.checkpoint}: --resume with another configuration or other data "
                "than the checkpoint's"
            )
        resume_from = budget.checkpoint

    def source(pos: Position, world: int) -> tuple[IterableDataset[dict[str, Tensor]], int]:
        batches = Batches(samples, settings.batch_size // world, budget.drop_last, pos)
        return batches, settings.workers

    course = Course(
        settings.steps,
        settings.batch_size,
        names,
        lambda step: budget.checkpoint,
        PRETRAIN_CHECKPOINT,
        budget.empty,
        stop_after=budget.stop_after,
        checkpoint_every=budget.checkpoint_every,
        label=budget.label,
        unit=budget.unit,
        identity=identity,
    )
    return fit(model, loss, source, adamw(settings.lr), course, Watch(), echo, resume_from)
