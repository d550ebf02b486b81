"""Atomic outputs: write beside the target under a temporary name, then rename over it.

A crash leaves at worst a hidden temporary file or folder, never one that looks complete. On
an fsspec filesystem the rename is a move (drivelog.storage.move).
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any, TypeVar, cast

from drivelog.storage import StoragePath, move, remove

P = TypeVar("P", bound=StoragePath)


def _temporary(path: P) -> P:
    return cast(P, path.with_name(f".{path.name}.partial-{os.getpid()}"))


@contextmanager
def atomic_path(path: P) -> Iterator[P]:
    """Yield a temporary path to write a file or folder at; rename it to `path` on success."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temporary(path)
    remove(tmp)
    try:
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
        remove(tmp)


def write_bytes(path: StoragePath, data: bytes) -> None:
    """Write a whole file atomically."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_text(path: StoragePath, text: str) -> None:
    write_bytes(path, text.encode())


def write_json(path: StoragePath, data: Any) -> None:
    """Write JSON atomically, indented, keys in the order given."""
    write_text(path, json.dumps(data, indent=2) + "\n")
