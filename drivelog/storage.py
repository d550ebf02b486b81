"""Where datasets and shards live: a local folder, or any fsspec URL (s3://, gs://, memory://).

A local path stays a plain `pathlib.Path`, so the local case runs exactly as it always has. A
URL becomes a `upath.UPath`: the same path API, served by the fsspec filesystem of its protocol.
That filesystem's package must be installed (s3fs for s3://, gcsfs for gs://). Logs themselves
are read from local files: the log readers need to seek in them.
"""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeAlias, TypeGuard, cast

from drivelog.errors import DrivelogError

if TYPE_CHECKING:
    import pandas as pd
    from upath import UPath

#: A dataset or shards location: a local path, or a path on an fsspec filesystem.
StoragePath: TypeAlias = "Path | UPath"


def _is_url_path(location: object) -> TypeGuard[UPath]:
    """Whether this is a UPath: one exists only once upath is imported, which as_path defers
    (fsspec takes a fifth of a second to import, and most runs never need it)."""
    upath = sys.modules.get("upath")
    return upath is not None and isinstance(location, upath.UPath)


def as_path(location: str | os.PathLike[str] | StoragePath) -> StoragePath:
    """A path for a location given by a user: a local path, or any fsspec URL (file:// too).

    Raises:
        DrivelogError: the URL's protocol has no fsspec filesystem installed here.
    """
    if isinstance(location, Path) or _is_url_path(location):
        return location
    text = os.fspath(cast("str | os.PathLike[str]", location))
    if "://" not in text:
        return Path(text)
    try:
        from upath import UPath

        return UPath(text)
    except (ImportError, ValueError) as err:
        protocol = text.split("://", 1)[0]
        raise DrivelogError(
            f"{text}: no filesystem for '{protocol}://' ({err}); install its fsspec package "
            "(s3fs, gcsfs, adlfs ...)"
        ) from None


def in_this_process(path: StoragePath) -> bool:
    """Whether a path lives in this process's memory (memory://), out of other processes' reach."""
    return _is_url_path(path) and "memory" in path.fs.protocol


def remove(path: StoragePath) -> None:
    """Remove a file or folder if it exists."""
    if isinstance(path, Path):
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        elif path.exists() or path.is_symlink():
            path.unlink()
    elif path.exists():
        path.fs.rm(path.path, recursive=path.is_dir())


def remove_files(folder: Path, patterns: tuple[str, ...]) -> None:
    """Remove the files in `folder` that match `patterns` (globs), then `folder` itself if that
    leaves it empty: a stage's own files go, a user's beside them stay."""
    if not folder.is_dir():
        return
    for pattern in patterns:
        for path in folder.glob(pattern):
            remove(path)
    remove_if_empty(folder)


def remove_if_empty(folder: Path) -> None:
    """Remove `folder` if it is there and holds nothing."""
    if folder.is_dir() and not any(folder.iterdir()):
        folder.rmdir()


def move(source: StoragePath, target: StoragePath) -> None:
    """Move a file or folder onto a target that does not exist (a file may be replaced).

    Locally a rename, so atomic. On an object store a copy then a delete, object by object;
    each object appears whole, and a reader sees a folder's record only once it is complete,
    since every stage writes its record last.
    """
    if isinstance(source, Path) and isinstance(target, Path):
        source.replace(target)
    elif _is_url_path(source) and _is_url_path(target):
        source.fs.mv(source.path, target.path, recursive=source.is_dir())
    else:
        raise ValueError(f"cannot move {source} to {target}: another filesystem")


def _fs_args(path: StoragePath) -> dict[str, Any]:
    """How fastparquet reaches a path's filesystem (nothing extra for a local path)."""
    if isinstance(path, Path):
        return {}
    fs = path.fs
    return {"open_with": fs.open, "mkdirs": lambda p, exist_ok=True: fs.makedirs(p, exist_ok)}


def write_parquet_file(path: StoragePath, table: pd.DataFrame, **options: Any) -> None:
    """fastparquet.write on any filesystem (not atomic: see drivelog.dataset.write_parquet)."""
    import fastparquet

    name = str(path) if isinstance(path, Path) else path.path
    fastparquet.write(name, table, **options, **_fs_args(path))


def parquet_file(path: StoragePath) -> Any:
    """A fastparquet.ParquetFile on any filesystem."""
    import fastparquet

    if isinstance(path, Path):
        return fastparquet.ParquetFile(str(path))
    return fastparquet.ParquetFile(path.path, fs=path.fs)


__all__ = [
    "StoragePath",
    "as_path",
    "in_this_process",
    "move",
    "parquet_file",
    "remove",
    "write_parquet_file",
]
