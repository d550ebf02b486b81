"""Batch memory: a batch's tensors as views of one shared-memory block, which a DataLoader worker
fills again once the process that received it has freed it.

One function, `new_batch(shapes, pool)`, makes a batch's tensors; the loader calls nothing else.

Why. A DataLoader worker hands each tensor's storage to the trainer with a file-descriptor round
trip of its own, paid for in the trainer's process too: a batch whose tensors share one storage
crosses in one round trip. And a fresh shared-memory block costs the kernel a fault and a zeroed
page per 4 KiB (for 64 samples of three 320x180 cameras, 14-17 ms against 42 ms of decoding), so
each worker keeps `REUSED_BLOCKS` blocks. `benchmarks/bench_loader.py` measures it: see
docs/shards.md for the figures with reuse and without.

How. The pool's lease table (shared memory, made with the dataset) has a row per worker process
and a word per block. A worker owns its row by a lock on the row's byte of the table's file,
released when the process ends however it ends. It stamps a block's word with a new generation
when it sends the block; the receiving process zeroes the word when the block's storage is
freed there (a finalizer on the storage, which outlives every view of it). Only the row's owner
stamps words and only the exact generation is zeroed, so a stale word from an earlier owner is
never mistaken for a release. Where no row can be had (a table that is not shared, every row
taken, a torch without the call that gives the table's file), each batch gets a fresh block.

Caveats.
- The release is seen only in the process that received the batch: to hand a batch's tensors
  on to yet another process, clone them first (a pickled `Batch` carries no lease).
- A batch that is kept is never overwritten; keeping many only costs the worker fresh blocks.
- It relies on torch's private `UntypedStorage._share_fd_cpu_` to find the table's file; where
  that is missing, reuse is off by itself.
- Off switch: `ShardDataset(reuse_blocks=False)`, or `DRIVELOG_REUSE_BLOCKS=0` in the
  environment (for `drivelog train`): one fresh block per batch, still one hand-off.
"""

from __future__ import annotations

import fcntl
import math
import os
import uuid
import weakref
from dataclasses import dataclass
from typing import Any

import torch

REUSED_BLOCKS = 6  # batch blocks a DataLoader worker keeps: the queued ones and those in use
REUSE_SWITCH = "DRIVELOG_REUSE_BLOCKS"  # "0" in the environment turns reuse off
LEASE_ROWS = 64  # DataLoader worker processes per pool that can reuse blocks at once

#: The tensors of a batch: name -> (shape, dtype).
Shapes = dict[str, tuple[tuple[int, ...], torch.dtype]]


@dataclass(frozen=True)
class Lease:
    """Which lease word of which table a batch's block was sent under."""

    table: str  # the pool's token
    row: int  # the worker process's row
    slot: int  # the block's slot in that row
    generation: int  # the word's value while the block is out: the worker's pid << 32 | count

    @property
    def owner(self) -> int:
        """The pid of the worker that sent the block."""
        return self.generation >> 32


class Batch(dict[str, torch.Tensor]):
    """A batch of tensors, all views of one block; from a DataLoader worker, a shared-memory
    block that the worker fills again once every tensor of this batch has been freed in the
    process that received it."""

    lease: Lease | None = None

    def __reduce__(self) -> tuple[Any, ...]:
        return _rebuild_batch, (dict(self), self.lease)


class BlockPool:
    """Where the DataLoader workers of one dataset get their blocks. Made where the dataset is
    made (it holds the lease table), and pickled to the workers with it."""

    def __init__(self, reuse: bool | None = None) -> None:
        self.reuse = os.environ.get(REUSE_SWITCH, "1") != "0" if reuse is None else reuse
        self.token = uuid.uuid4().hex
        self.leases = torch.zeros(LEASE_ROWS, REUSED_BLOCKS, dtype=torch.int64).share_memory_()
        _LEASE_TABLES[self.token] = self.leases

    def __setstate__(self, state: dict[str, Any]) -> None:
        # A pool made in one process and used in another releases leases there.
        self.__dict__.update(state)
        _LEASE_TABLES.setdefault(self.token, self.leases)

    def block(self, size: int) -> tuple[torch.Tensor, Lease | None]:
        """A shared block of `size` bytes for a batch this worker sends."""
        if not self.reuse:
            return _shared_block(size), None
        if self.token not in _RINGS:
            _RINGS[self.token] = _BlockRing(self.leases, self.token)
        return _RINGS[self.token].block(size)


def new_batch(shapes: Shapes, pool: BlockPool | None) -> Batch:
    """Empty tensors of `shapes`, as views of one block: from `pool` in a DataLoader worker,
    ordinary memory with no pool (in the process that iterates the dataset itself)."""
    offsets, size = _layout(shapes)
    if pool is None:
        block, lease = torch.empty(size, dtype=torch.uint8), None
    else:
        block, lease = pool.block(size)
    batch = Batch(
        {
            name: block[offsets[name] : offsets[name] + math.prod(shape) * dtype.itemsize]
            .view(dtype)
            .view(shape)
            for name, (shape, dtype) in shapes.items()
        }
    )
    batch.lease = lease
    return batch


def _layout(shapes: Shapes) -> tuple[dict[str, int], int]:
    """Byte offsets of each tensor in one block, each aligned for any dtype, and its size."""
    offsets, total = {}, 0
    for name, (shape, dtype) in shapes.items():
        offsets[name] = total
        total += -(-math.prod(shape) * dtype.itemsize // 64) * 64
    return offsets, total


# The lease tables of the pools in this process, by token (the pools hold them).
_LEASE_TABLES: weakref.WeakValueDictionary[str, torch.Tensor] = weakref.WeakValueDictionary()
_RINGS: dict[str, _BlockRing] = {}  # in a DataLoader worker: its blocks, per pool


def _rebuild_batch(tensors: dict[str, torch.Tensor], lease: Lease | None) -> Batch:
    batch = Batch(tensors)
    if lease is None or not tensors:
        return batch
    if lease.owner == os.getpid():  # a copy made in the worker itself (DataLoader's convert)
        batch.lease = lease
        return batch
    table = _LEASE_TABLES.get(lease.table)
    if table is not None:  # the first tensor is a view of the block, as are all but `flow`
        storage = next(iter(tensors.values())).untyped_storage()
        done = weakref.finalize(storage, _release, table, lease.row, lease.slot, lease.generation)
        done.atexit = False
    return batch


def _release(table: torch.Tensor, row: int, slot: int, generation: int) -> None:
    # Only the exact generation is cleared: a word the worker has since stamped again stays.
    if int(table[row, slot]) == generation:
        table[row, slot] = 0


class _BlockRing:
    """A DataLoader worker's blocks of one pool, each reused once the trainer frees it."""

    def __init__(self, table: torch.Tensor, token: str) -> None:
        self.table, self.token = table, token
        self.blocks: list[torch.Tensor | None] = [None] * REUSED_BLOCKS
        self.sent = [0] * REUSED_BLOCKS  # the generation each block went out with
        self.count = 0
        self.row = self._own_row()

    def _own_row(self) -> int | None:
        if not self.table.is_shared():
            return None
        try:
            fd, _ = self.table.untyped_storage()._share_fd_cpu_()
        except (AttributeError, RuntimeError):  # a torch without it, or shared another way
            return None
        for row in range(self.table.shape[0]):
            try:
                fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB, 1, row)
            except OSError:
                continue
            return row
        return None

    def block(self, size: int) -> tuple[torch.Tensor, Lease | None]:
        if self.row is not None:
            words = self.table[self.row]
            for slot, block in enumerate(self.blocks):
                if self.sent[slot] and int(words[slot]) == self.sent[slot]:
                    continue  # still held where it was sent
                if block is None or block.numel() != size:
                    block = self.blocks[slot] = _shared_block(size)
                self.count += 1
                generation = (os.getpid() << 32) | self.count
                words[slot] = self.sent[slot] = generation
                return block, Lease(self.token, self.row, slot, generation)
        return _shared_block(size), None


def _shared_block(size: int) -> torch.Tensor:
    block = torch.empty(size, dtype=torch.uint8)
    block.share_memory_()  # in place (torch leaves it unannotated)
    return block
