"""A PyTorch dataset over SHARDS: weighted, shuffled, split across workers and ranks.

Each (rank, DataLoader worker) reads its own shards: the shard list is shuffled with the epoch's
seed (the same on every process) and dealt out round-robin, so no row is reachable by two of
them. Inside a shard, row groups are read in a seeded random order; a row is emitted a Poisson-
distributed number of times with mean weight * epoch_size / total_weight, which in expectation is
weighted sampling with replacement (the paper samples frames in proportion to their weight);
a shuffle buffer mixes rows across row groups and shards. Images are decoded in the workers,
straight into the batch's shared-memory block (drivelog.blocks: one hand-off per batch, blocks
reused once the receiving process has freed them).
Evaluation reads the same shards in order, unweighted (`weighted=False, shuffle=False`).
"""

from __future__ import annotations

import os
from collections import OrderedDict
from collections.abc import Callable, Iterator
from functools import partial
from itertools import islice
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import IterableDataset, get_worker_info

from drivelog.blocks import BlockPool, Shapes, new_batch
from drivelog.errors import DrivelogError
from drivelog.export import earliest_cut
from drivelog.features import MOTION, FeatureSet
from drivelog.images import decode_jpeg, jpeg_size
from drivelog.shards import FLOW_SOURCE, ROW_COLUMNS, read_manifest, target_columns
from drivelog.storage import StoragePath, as_path, parquet_file

SAMPLE_FIELDS = (
    "command",
    "speed",
    "steering",
    "targets",
    "delta",
    "weight",
    "episode",
    "frame",
    "manoeuvre",
    "engaged",
    "intervention",
)


#: Where a read row group keeps its sample fields packed (`Packed`), which batches are gathered
#: from; the group's tensors of the fields are views of it.
ARRAYS = "arrays"


class Packed:
    """A row group's sample fields packed by dtype into one (rows, columns) matrix each, a
    field a run of columns: a batch's rows are gathered with one indexing a matrix (two in
    all), not one a field (eleven), each NumPy call's fixed cost being what a small model's
    data path spends (benchmarks/bench_train.py)."""

    def __init__(self, fields: dict[str, np.ndarray]) -> None:
        rows = len(next(iter(fields.values())))
        columns: dict[np.dtype[Any], list[np.ndarray]] = {}
        self.layout: list[tuple[str, np.dtype[Any], int, int, tuple[int, ...]]] = []
        for name in SAMPLE_FIELDS:
            flat = fields[name].reshape(rows, -1)
            runs = columns.setdefault(flat.dtype, [])
            start = sum(run.shape[1] for run in runs)
            shape = fields[name].shape[1:]
            self.layout.append((name, flat.dtype, start, start + flat.shape[1], shape))
            runs.append(flat)
        self.matrices = {dtype: np.concatenate(runs, axis=1) for dtype, runs in columns.items()}

    def fields(
        self, matrices: dict[np.dtype[Any], np.ndarray] | None = None
    ) -> dict[str, torch.Tensor]:
        """Each field of `matrices` (default: this group's own, as views; else gathered rows
        in this layout, each field contiguous)."""
        own = matrices is None
        source = self.matrices if matrices is None else matrices
        out = {}
        for name, dtype, start, stop, shape in self.layout:
            m = source[dtype]
            view = m[:, start:stop] if own else np.ascontiguousarray(m[:, start:stop])
            out[name] = torch.from_numpy(view.reshape(len(m), *shape))
        return out


#: The bytes of row groups a reader keeps read across epochs: a split that fits is read from disk
#: once, not once an epoch (small epochs over a small split, cached features above all, read
#: every row group each epoch to draw a few batches from it).
GROUP_CACHE_BYTES = 256 * 2**20


class GroupCache:
    """Row groups by (shard, index), the least recently used dropped beyond `budget` bytes."""

    def __init__(self, budget: int = GROUP_CACHE_BYTES) -> None:
        self.budget, self.size = budget, 0
        self.groups: OrderedDict[tuple[str, int], tuple[dict[str, Any], int]] = OrderedDict()

    def get(self, key: tuple[str, int], read: Callable[[], dict[str, Any]]) -> dict[str, Any]:
        if key in self.groups:
            self.groups.move_to_end(key)
            return self.groups[key][0]
        group = read()
        size = _group_bytes(group)
        if size <= self.budget:
            self.groups[key] = (group, size)
            self.size += size
            while self.size > self.budget:
                _, (_, dropped) = self.groups.popitem(last=False)
                self.size -= dropped
        return group


def _group_bytes(group: dict[str, Any]) -> int:
    """What a read row group holds: its tensors and arrays, and its images' or features' bytes."""
    size = 0
    for name, value in group.items():
        if name == ARRAYS:  # the sample fields' tensors are views of it: counted through them
            continue
        if isinstance(value, torch.Tensor | np.ndarray):
            size += value.nbytes
        elif isinstance(value, dict):  # per camera, each row's bytes
            size += sum(len(b) for rows in value.values() for b in rows)
    return size


def _gathered(items: list[tuple[int, dict[str, Any], int]]) -> dict[str, torch.Tensor]:
    """Each sample field of the items' rows, in their order: gathered out of each row group's
    packed matrices at once (a batch draws from a few groups), not row by row."""
    groups: dict[int, tuple[Packed, list[int], list[int]]] = {}
    for place, (_, group, k) in enumerate(items):
        _, places, rows = groups.setdefault(id(group), (group[ARRAYS], [], []))
        places.append(place)
        rows.append(k)
    picks = list(groups.values())
    if len(picks) == 1:  # one row group: its rows are in the items' order already
        packed, _, rows = picks[0]
        of = np.asarray(rows)
        return packed.fields({t: m[of] for t, m in packed.matrices.items()})
    first = picks[0][0]
    out = {t: np.empty((len(items), m.shape[1]), t) for t, m in first.matrices.items()}
    for packed, places, rows in picks:
        to, of = np.asarray(places), np.asarray(rows)
        for t, m in packed.matrices.items():
            out[t][to] = m[of]
    return first.fields(out)


def _image_shape(jpeg: bytes) -> tuple[int, int, int]:
    """(H, W, 3) of a stored JPEG, from its header alone."""
    size = jpeg_size(jpeg)
    if size is None:
        raise DrivelogError("a stored image in the shards is not a JPEG")
    return size[1], size[0], 3


def deal_shards(shards: list[str], seed: int, epoch: int, slot: int, slots: int) -> list[str]:
    """The shards of one reader slot (rank * workers + worker) out of `slots`, for an epoch."""
    order = np.random.default_rng([seed, epoch]).permutation(len(shards))
    return [shards[i] for i in order[slot::slots]]


def rank_and_world() -> tuple[int, int]:
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))


class ShardDataset(IterableDataset[dict[str, torch.Tensor]]):
    """Samples of one split of SHARDS as tensors.

    Each sample: `cameras` (C, H, W, 3) uint8 RGB (channels last, as decoded: the model
    permutes and scales on its device), `command` one-hot (3,), `speed`, `steering`,
    `targets` (2, N) (speed and steering at t + n), `delta` (N,) seconds, `weight`,
    `manoeuvre` (-1 in lane following), `episode`, `frame`, `engaged` (1 where an autonomy
    stack drove), `intervention` (a takeover's code at its first frame, else -1), `shard`
    (where the row came from);
    with `flow`, `previous` (H, W, 3) uint8 RGB: the front frame before, for MVF's flow model; with
    `features` (drivelog.features), `features` (C, channels, h, w) in the cache's dtype in place
    of `cameras` (and with `flow`, the cached `motion` in place of `previous`): nothing is
    decoded.
    Batches (`batch_size`) also carry `worker`, the DataLoader worker that made them; from a
    worker, a batch is a `drivelog.blocks.Batch` in one shared-memory block, reused once freed
    (`reuse_blocks=False` or DRIVELOG_REUSE_BLOCKS=0: a fresh block each).
    """

    def __init__(
        self,
        shards: str | Path | StoragePath,
        split: str = "train",
        *,
        cameras: list[str] | None = None,
        weighted: bool = True,
        shuffle: bool = True,
        seed: int = 0,
        buffer_size: int = 1024,
        epoch_size: int | None = None,
        rank: int | None = None,
        world_size: int | None = None,
        batch_size: int | None = None,
        flow: bool = False,
        data_fraction: float = 1.0,
        skip_batches: dict[int, int] | None = None,
        first_worker: int = 0,
        reuse_blocks: bool | None = None,
        features: FeatureSet | None = None,
        passes_advance_epochs: bool = False,
    ) -> None:
        self.root = as_path(shards)
        self.manifest = read_manifest(self.root)
        if split not in self.manifest.splits:
            raise DrivelogError(
                f"{self.root}: no split '{split}'; it has {', '.join(self.manifest.splits)}"
            )
        self.split = split
        info = self.manifest.splits[split]
        self.shards: list[str] = list(info.shards)
        self.cameras = list(self.manifest.cameras if cameras is None else cameras)
        unknown = set(self.cameras) - set(self.manifest.cameras)
        if unknown:
            raise DrivelogError(
                f"{self.root}: no camera {sorted(unknown)[0]}; it has {list(self.manifest.cameras)}"
            )
        self.n = self.manifest.horizon_frames
        self.weighted, self.shuffle, self.seed = weighted, shuffle, seed
        self.buffer_size = buffer_size if shuffle else 1
        self.epoch_size = epoch_size if epoch_size is not None else info.rows
        stats = info.stats.get("weight", {"mean": 1.0})
        self.total_weight = float(stats["mean"]) * info.rows
        # The earliest share of the split in time (SV75...): later rows are never drawn.
        self.until_ns: int | None = None
        if data_fraction < 1:
            times, weights = self.column_values(["timestamp_ns", "weight"])
            self.until_ns = earliest_cut(times, data_fraction)
            self.total_weight = float(weights[times <= self.until_ns].sum())
            if epoch_size is None:
                self.epoch_size = int((times <= self.until_ns).sum())
        self.rank, self.world_size = rank, world_size
        self.batch_size = batch_size
        self.flow = flow
        self.features = features
        if features is not None and flow and features.motion is None:
            raise DrivelogError(
                f"{features.folder}: no motion features for MVF's flow (drivelog features --flow)"
            )
        if flow and not self.manifest.has_flow:
            raise DrivelogError(
                f"{self.root}: no previous front frames for optical flow; export with --flow"
            )
        # Batches each DataLoader worker has already delivered this epoch (to resume mid-epoch):
        # they are drawn again, without decoding, so that every random stream is where it was.
        self.skip_batches = dict(skip_batches or {})
        # The reader that DataLoader worker 0 plays, the others following in turn. The loader
        # takes batches from its workers round-robin from worker 0: resuming mid-epoch, worker 0
        # must be the reader whose batch was next, or the order (and the losses) would differ.
        self.first_worker = first_worker
        self.epoch = 0
        # Each pass after the first plays the next epoch from its start (skip_batches and
        # first_worker are the first pass's): a persistent DataLoader worker iterates its own
        # copy once per epoch, which set_epoch in the trainer's process cannot reach.
        self.passes_advance_epochs = passes_advance_epochs
        self._passes = 0
        # Where the DataLoader workers' batch blocks come from (drivelog.blocks: reused unless off).
        self.blocks = BlockPool(reuse_blocks)
        self.groups = GroupCache()
        self.opened: dict[str, tuple[Any, Any]] = {}

    def __getstate__(self) -> dict[str, Any]:
        """What a DataLoader worker receives: all but the row groups read here (it reads its
        own)."""
        return {**self.__dict__, "groups": GroupCache(self.groups.budget), "opened": {}}

    def column_values(self, names: list[str]) -> list[np.ndarray]:
        """Whole columns of the split, shard after shard (no images)."""
        tables = [parquet_file(self.root / shard).to_pandas(columns=names) for shard in self.shards]
        return [np.concatenate([t[name].to_numpy() for t in tables]) for name in names]

    def _reader(self) -> tuple[int, int]:
        """(which reader this DataLoader worker is, how many there are); (0, 1) in-process."""
        worker = get_worker_info()
        if worker is None:
            return 0, 1
        return (worker.id + self.first_worker) % worker.num_workers, worker.num_workers

    def set_epoch(self, epoch: int) -> None:
        """Reshuffle for a new epoch (call before iterating, like DistributedSampler)."""
        self.epoch, self._passes = epoch, 0

    def my_shards(self) -> list[str]:
        """The shards this process (rank) and DataLoader worker read this epoch."""
        rank, world = rank_and_world()
        rank = self.rank if self.rank is not None else rank
        world = self.world_size if self.world_size is not None else world
        worker_id, workers = self._reader()
        slot = rank * workers + worker_id
        if not self.shuffle:
            return self.shards[slot :: world * workers]
        return deal_shards(self.shards, self.seed, self.epoch, slot, world * workers)

    def _images(self) -> list[str]:
        """The JPEG columns read: none where the features stand for them."""
        if self.features is not None:
            return []
        return self.cameras + ([FLOW_SOURCE] if self.flow else [])

    def _columns(self) -> list[str]:
        return [*ROW_COLUMNS, *target_columns(self.n), *self._images()]

    def _group(self, table: Any) -> dict[str, Any]:
        """A row group as tensors (views of its packed sample fields), indexed per sample or
        gathered per batch later (no per-row conversion)."""
        n = self.n

        def block(prefix: str) -> np.ndarray:
            return np.asarray(table[[f"{prefix}_{i}" for i in range(n)]], dtype=np.float32)

        def column(name: str, dtype: type) -> np.ndarray:
            return np.array(table[name].to_numpy(), dtype=dtype)

        command = np.zeros((len(table), 3), np.float32)
        command[np.arange(len(table)), column("command", np.int64)] = 1.0
        packed = Packed(
            {
                "targets": np.stack([block("speed"), block("steering")], axis=1),
                "delta": block("delta"),
                "command": command,
                **{name: column(name, np.float32) for name in ("speed", "steering", "weight")},
                **{
                    name: column(name, np.int64)
                    for name in ("episode", "frame", "manoeuvre", "engaged", "intervention")
                },
            }
        )
        return {
            **packed.fields(),
            ARRAYS: packed,
            "timestamp_ns": table["timestamp_ns"].to_numpy(np.int64),
            "images": {camera: table[camera].tolist() for camera in self._images()},
        }

    def _rows(self, rng: np.random.Generator) -> Iterator[tuple[int, dict[str, Any], list[int]]]:
        """Row group after row group of this reader: (shard, the group, its rows drawn, in
        order: a row drawn twice is there twice)."""
        rate = self.epoch_size / self.total_weight if self.total_weight > 0 else 1.0
        for shard in self.my_shards():
            index = self.shards.index(shard)
            files = self._files(shard)
            count = len(files[0].row_groups)
            for g in rng.permutation(count).tolist() if self.shuffle else range(count):
                group = self.groups.get((shard, g), partial(self._read_group, files, g))
                copies = self._draws(group["weight"].numpy(), group["timestamp_ns"], rate, rng)
                yield index, group, np.repeat(np.arange(len(copies)), copies).tolist()

    def _files(self, shard: str) -> tuple[Any, Any]:
        """A shard's Parquet file and its cached features' (None without), opened once."""
        if shard not in self.opened:
            features = self._feature_file(shard) if self.features is not None else None
            self.opened[shard] = (parquet_file(self.root / shard), features)
        return self.opened[shard]

    def _read_group(self, files: tuple[Any, Any], g: int) -> dict[str, Any]:
        pf, cached = files
        table = pf.read_row_group_file(pf.row_groups[g], self._columns(), categories=None)
        group = self._group(table)
        if cached is not None:
            group["features"] = self._feature_group(cached, g, len(table))
        return group

    def _feature_file(self, shard: str) -> Any:
        """The cached features of a shard, opened (fastparquet)."""
        assert self.features is not None
        path = self.features.folder / shard
        if not path.is_file():
            raise DrivelogError(f"{path}: missing; make the features again (drivelog features)")
        return parquet_file(path)

    def _feature_group(self, pf: Any, g: int, rows: int) -> dict[str, list[bytes]]:
        """Row group g of a shard's cached features: per camera, each row's bytes."""
        if len(pf.row_groups) <= g or int(pf.row_groups[g].num_rows) != rows:
            raise DrivelogError(
                f"{pf.fn}: row group {g} does not hold the shard's {rows} rows; the features "
                "are damaged (make them again with drivelog features)"
            )
        columns = self.cameras + ([MOTION] if self.flow else [])
        table = pf.read_row_group_file(pf.row_groups[g], columns, categories=None)
        return {column: table[column].tolist() for column in columns}

    def _draws(
        self, weights: np.ndarray, times: np.ndarray, rate: float, rng: np.random.Generator
    ) -> np.ndarray:
        """How many times each row of a row group is drawn this epoch: a Poisson number with
        mean weight * rate (weighted sampling with replacement, in expectation), or once
        unweighted; never a row past the data fraction's cut."""
        copies = (
            rng.poisson(weights.astype(np.float64) * rate)
            if self.weighted
            else np.ones(len(weights), dtype=np.int64)
        )
        if self.until_ns is not None:
            copies[times > self.until_ns] = 0
        return copies

    def __iter__(self) -> Iterator[dict[str, torch.Tensor]]:
        if self.passes_advance_epochs and self._passes:
            self.epoch, self.skip_batches, self.first_worker = self.epoch + 1, {}, 0
        self._passes += 1
        if self.batch_size is None:
            return self._samples()
        return self._batches(self.batch_size)

    def _batches(self, size: int) -> Iterator[dict[str, torch.Tensor]]:
        """Whole batches made in the worker: each image is decoded straight into the batch's
        shared-memory block, and the block crosses to the trainer in one hand-off."""
        worker = get_worker_info()
        worker_id, _ = self._reader()
        items = self._items()
        skip = self.skip_batches.get(worker_id, 0) * size
        next(islice(items, skip, skip), None)  # the batches delivered before a resume
        while batch := list(islice(items, size)):
            yield self._collate(batch, worker_id, worker is not None)

    def _collate(
        self, items: list[tuple[int, dict[str, Any], int]], worker: int, shared: bool
    ) -> dict[str, torch.Tensor]:
        """The items as a batch: their sample fields gathered, their cached features joined,
        their images decoded straight into it; from a worker (`shared`), all of it in one
        shared-memory block."""
        batch = _gathered(items)
        batch["shard"] = torch.tensor([shard for shard, _, _ in items])
        batch["worker"] = torch.tensor(worker)
        images: Shapes = {}
        if self.features is not None:  # the cameras' cached features in place of their images
            cameras = self.cameras
            rows = [group["features"][camera][k] for _, group, k in items for camera in cameras]
            batch["features"] = torch.from_numpy(self.features.arrays(rows, len(cameras)))
            if self.features.motion is not None and self.flow:
                rows = [group["features"][MOTION][k] for _, group, k in items]
                motion = self.features.arrays(rows, 1, self.features.motion.shape)
                batch["motion"] = torch.from_numpy(motion[:, 0])
        else:
            _, group, k = items[0]
            shape = _image_shape(group["images"][self.cameras[0]][k]) if self.cameras else ()
            images["cameras"] = ((len(items), len(self.cameras), *shape), torch.uint8)
            if self.flow:
                source = group["images"][FLOW_SOURCE][k]
                images["previous"] = ((len(items), *_image_shape(source)), torch.uint8)
        if shared:
            shapes: Shapes = {name: (tuple(t.shape), t.dtype) for name, t in batch.items()}
            block = new_batch(shapes | images, self.blocks)
            for name, values in batch.items():
                block[name].copy_(values)
            batch = block
        else:  # read in the trainer's process: what was gathered and joined is the batch's own
            batch |= {name: torch.empty(size, dtype=t) for name, (size, t) in images.items()}
        if "cameras" in images:
            out = batch["cameras"].numpy()
            for i, (_, group, k) in enumerate(items):
                for c, camera in enumerate(self.cameras):
                    decode_jpeg(group["images"][camera][k], out[i, c])
        if "previous" in images:
            previous = batch["previous"].numpy()
            for i, (_, group, k) in enumerate(items):
                decode_jpeg(group["images"][FLOW_SOURCE][k], previous[i])
        return batch

    def _samples(self) -> Iterator[dict[str, torch.Tensor]]:
        for item in self._items():
            yield self._tensors(*item)

    def _items(self) -> Iterator[tuple[int, dict[str, Any], int]]:
        """(shard, row group, row) in the sampled, shuffled order of this reader: a shuffle
        buffer, each row after it is full swapped for a random one of it. A row group's swaps
        are drawn at once, right after its rows: NumPy's bounded integers drawn together are
        the ones drawn one at a time, so the stream and the order are a draw a row's, at a
        fraction of the cost (a draw a row was a fifth of a small model's data path)."""
        rank, _ = rank_and_world()
        rank = self.rank if self.rank is not None else rank
        rng = np.random.default_rng([self.seed, self.epoch, rank, self._reader()[0]])
        buffer: list[tuple[int, dict[str, Any], int]] = []
        for shard, group, rows in self._rows(rng):
            room = self.buffer_size - len(buffer)
            buffer.extend((shard, group, k) for k in rows[:room])
            if len(rows) <= room:
                continue
            swaps = rng.integers(len(buffer), size=len(rows) - room).tolist()
            for j, k in zip(swaps, rows[room:], strict=True):
                item, buffer[j] = buffer[j], (shard, group, k)
                yield item
        order = rng.permutation(len(buffer)) if self.shuffle else range(len(buffer))
        for j in order:
            yield buffer[int(j)]

    def _tensors(self, shard: int, group: dict[str, Any], k: int) -> dict[str, torch.Tensor]:
        sample = {name: group[name][k] for name in SAMPLE_FIELDS}
        if self.features is not None:
            arrays = [self.features.array(group["features"][c][k]) for c in self.cameras]
            sample["features"] = torch.from_numpy(np.stack(arrays))
            if self.features.motion is not None and self.flow:
                data = group["features"][MOTION][k]
                sample["motion"] = torch.from_numpy(
                    self.features.array(data, self.features.motion.shape).copy()
                )
        else:
            images = [
                torch.from_numpy(decode_jpeg(group["images"][camera][k])) for camera in self.cameras
            ]
            sample["cameras"] = torch.stack(images) if images else torch.zeros(0, dtype=torch.uint8)
        sample["shard"] = torch.tensor(shard)
        if self.flow and self.features is None:
            sample["previous"] = torch.from_numpy(decode_jpeg(group["images"][FLOW_SOURCE][k]))
        return sample
