"""Records of what made an output: fingerprints of inputs and hashes of configuration; the
TOML files users write (profiles, plans)."""

from __future__ import annotations

import hashlib
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from drivelog.errors import DrivelogError
from drivelog.storage import StoragePath

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

SAMPLE_BYTES = 1 << 20


def _files(path: Path) -> list[Path]:
    if path.is_dir():
        return sorted(p for p in path.rglob("*") if p.is_file())
    return [path]


def fingerprint(path: Path) -> dict[str, Any]:
    """Path, size and a sampled SHA-256 of a file or folder.

    The hash covers each file's name, size, first and last MiB: it changes whenever a log is
    re-recorded, appended to or truncated, and costs the same for a 1 MB and a 100 GB log. An edit
    that keeps the size and touches only the middle of a file goes unnoticed (use --force).
    """
    digest = hashlib.sha256()
    total = 0
    for file in _files(path):
        size = file.stat().st_size
        total += size
        digest.update(
            f"{file.relative_to(path) if path.is_dir() else file.name}\0{size}\0".encode()
        )
        with file.open("rb") as f:
            digest.update(f.read(SAMPLE_BYTES))
            if size > SAMPLE_BYTES:
                f.seek(max(size - SAMPLE_BYTES, SAMPLE_BYTES))
                digest.update(f.read(SAMPLE_BYTES))
    return {"path": str(path.resolve()), "size": total, "sha256": digest.hexdigest()}


def config_hash(data: Any) -> str:
    """SHA-256 of JSON-serialisable configuration, keys sorted."""
    return hashlib.sha256(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()


def files_hash(paths: Sequence[StoragePath]) -> str:
    """SHA-256 over the whole contents of small files (a profile and its DBC)."""
    digest = hashlib.sha256()
    for path in paths:
        digest.update(path.read_bytes())
    return digest.hexdigest()


def as_recorded(value: Any) -> Any:
    """A value as a JSON record holds it once read back (tuples as lists), to compare a
    setting asked now with the one a record saved."""
    return json.loads(json.dumps(value))


def read_json(path: StoragePath) -> Any:
    """A JSON record, or None if missing or unreadable (a record is then rebuilt)."""
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def is_record(path: StoragePath, format_name: str) -> bool:
    """Whether `path` holds a JSON record of format `format_name`, of any version."""
    record = read_json(path)
    return isinstance(record, dict) and record.get("format") == format_name


def read_versioned(
    path: StoragePath,
    format_name: str,
    version: int,
    foreign: str,
    other_version: str,
    missing: str | None = None,
) -> dict[str, Any]:
    """The JSON record at `path` of format `format_name` at `version`, as its owner reads it.

    Raises:
        DrivelogError: `missing` where there is no file (if given; else `foreign`); `foreign`
            where it is unreadable or of another format; `other_version` (with {found} for
            the version there) where of another version.
    """
    if missing is not None and not path.is_file():
        raise DrivelogError(missing)
    record = read_json(path)
    if not isinstance(record, dict) or record.get("format") != format_name:
        raise DrivelogError(foreign)
    found = record.get("format_version")
    if found != version:
        raise DrivelogError(other_version.replace("{found}", str(found)))  # a path may hold braces
    return record


def read_toml(path: Path, what: str, error: type[DrivelogError] = DrivelogError) -> dict[str, Any]:
    """A TOML file as a dict; one line naming the file when it is missing or not TOML."""
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise error(f"{path}: no such {what}") from None
    except IsADirectoryError:
        raise error(f"{path}: a folder, not a {what} (a TOML file)") from None
    except UnicodeDecodeError:
        raise error(f"{path}: not a text file, so not a {what} (a TOML file)") from None
    except tomllib.TOMLDecodeError as err:
        raise error(f"{path}: not valid TOML: {err}") from None
