"""Atomic outputs: write beside the target under a temporary name, then rename over it.

A crash leaves at worst a hidden temporary file or folder, never one that looks complete. On
an fsspec filesystem the rename is a move (drivelog.storage.move).
"""

from __future__ import annotations

import fcntl
import json
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar, cast

from drivelog.errors import DrivelogError
from drivelog.storage import StoragePath, move, remove

P = TypeVar("P", bound=StoragePath)


def _temporary(path: P) -> P:
    return cast(P, path.with_name(f".{path.name}.partial-{os.getpid()}"))


@contextmanager
def atomic_path(path: P, *, same_name: bool = False) -> Iterator[P]:
    """Yield a temporary path to write a file or folder at; rename it to `path` on success.

    With `same_name`, the temporary path bears the target's own name, inside a hidden
    temporary folder: for writers that name what is inside their output after it (rosbag2
    names its storage file after the bag's folder).
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    staging = _temporary(path)
    remove(staging)
    tmp = cast(P, staging / path.name) if same_name else staging
    try:
        if same_name:
            staging.mkdir()
        yield tmp
        if path.is_dir() and not path.is_symlink():
            # A folder cannot be renamed over another: move the old one aside first.
            old = path.with_name(f".{path.name}.old-{os.getpid()}")
            move(path, old)
            move(tmp, path)
            remove(old)
        else:
            move(tmp, path)
    finally:
        remove(staging)


def write_bytes(path: StoragePath, data: bytes) -> None:
    """Write a whole file atomically."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_text(path: StoragePath, text: str) -> None:
    write_bytes(path, text.encode())


def write_json(path: StoragePath, data: Any) -> None:
    """Write JSON atomically, indented, keys in the order given."""
    write_text(path, json.dumps(data, indent=2) + "\n")


@contextmanager
def sole_writer(folder: StoragePath, stage: str) -> Iterator[None]:
    """Hold an exclusive lock on an output folder for the block; a second writer is refused.

    The lock is flock(2) on the folder itself, so no file is added to it, and it goes when the
    process ends, however it ends. A folder at an fsspec URL cannot be locked: writers there
    must not overlap (docs/scale.md).

    Raises:
        DrivelogError: another process holds the folder.
    """
    if not isinstance(folder, Path):
        yield
        return
    folder.mkdir(parents=True, exist_ok=True)
    fd = os.open(folder, os.O_RDONLY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise DrivelogError(
                f"{folder}: another drivelog process is writing to it; wait until it ends, "
                f"or give {stage} another output"
            ) from None
        yield
    finally:
        os.close(fd)
