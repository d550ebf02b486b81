"""Atomic outputs: write beside the target under a temporary name, then rename over it.

A crash leaves at worst a hidden temporary file or folder, never one that looks complete. On
an fsspec filesystem the rename is a move (drivelog.storage.move).
"""

from __future__ import annotations

import fcntl
import functools
import glob
import inspect
import json
import os
import re
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar, cast

from drivelog import __version__
from drivelog.errors import DrivelogError
from drivelog.storage import StoragePath, as_path, move, remove, remove_if_empty

P = TypeVar("P", bound=StoragePath)
F = TypeVar("F", bound=Callable[..., Any])


#: The names written under before a rename: `.TARGET.partial-PID`, and `.TARGET.old-PID` for a
#: folder moved aside. A stage cleaning up after a killed run matches only these.
TEMPORARY = re.compile(r"^\.(?P<target>.+)\.(?P<kind>partial|old)-(?P<pid>\d+)$")


def _temporary(path: P, kind: str = "partial") -> P:
    return cast(P, path.with_name(f".{path.name}.{kind}-{os.getpid()}"))


def make_folder(folder: StoragePath) -> None:
    """Make a folder and those above it, failing in one line where a file stands in the way."""
    for above in [folder, *folder.parents]:
        if above.exists():
            if not above.is_dir():
                holds = f" to hold {folder}" if above != folder else ""
                raise DrivelogError(f"{above}: a file, where a folder must be{holds}")
            break
    folder.mkdir(parents=True, exist_ok=True)


@contextmanager
def atomic_path(path: P, *, same_name: bool = False) -> Iterator[P]:
    """Yield a temporary path to write a file or folder at; rename it to `path` on success.

    With `same_name`, the temporary path bears the target's own name, inside a hidden
    temporary folder: for writers that name what is inside their output after it (rosbag2
    names its storage file after the bag's folder).
    """
    make_folder(path.parent)
    staging = _temporary(path)
    remove(staging)
    tmp = cast(P, staging / path.name) if same_name else staging
    try:
        if same_name:
            staging.mkdir()
        yield tmp
        if path.exists() and path.is_dir() != tmp.is_dir():
            # Never a folder replaced by a file or a file by a folder: one is the user's.
            kinds = ("a folder", "a file") if path.is_dir() else ("a file", "a folder")
            raise DrivelogError(
                f"{path}: {kinds[0]}, where {kinds[1]} must be written; give another output"
            )
        if path.is_dir() and not path.is_symlink():
            # A folder cannot be renamed over another: move the old one aside first.
            old = _temporary(path, "old")
            move(path, old)
            move(tmp, path)
            remove(old)
        else:
            move(tmp, path)
    finally:
        remove(staging)


def refuse_unless_own(path: P, what: str, is_own: Callable[[P], bool]) -> None:
    """Before an output is replaced: refuse unless nothing is at `path`, or an empty folder, or
    what `is_own` recognises (by its record) as drivelog's; `what` names that in the error
    ("a drivelog run (no run.json of one)").

    This is what `--force` may replace, and nothing else: a user's folder or file given as an
    output by mistake is never deleted.

    Raises:
        DrivelogError: `path` holds something else.
    """
    if not path.exists() or _empty_folder(path) or is_own(path):
        return
    raise DrivelogError(
        f"{path}: not {what}; drivelog replaces only what it wrote, so give another output"
    )


def claim(folder: Path, record: str, stage: str, is_older: Callable[[Path], bool]) -> None:
    """For a stage that fills one folder with the outputs of many (demo, experiment): refuse
    a folder that is neither empty nor its own, then mark it as its own with `record`, so that a
    rerun (resuming, or replacing what it wrote) is let in. `is_older` recognises a folder
    written before the record was.

    Raises:
        DrivelogError: a folder of something else.
    """
    refuse_unless_own(
        folder,
        f"a drivelog {stage} folder (no {record} in it)",
        lambda f: (f / record).is_file() or is_older(f),
    )
    if not (folder / record).is_file():
        write_json(folder / record, {"drivelog_version": __version__, "stage": stage})


def write_bytes(path: StoragePath, data: bytes) -> None:
    """Write a whole file atomically."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_text(path: StoragePath, text: str) -> None:
    write_bytes(path, text.encode())


def write_json(path: StoragePath, data: Any) -> None:
    """Write JSON atomically, indented, keys in the order given."""
    write_text(path, json.dumps(data, indent=2) + "\n")


def refuse_misplaced(
    output: StoragePath,
    stage: str,
    *,
    folder: bool | None = True,
    inputs: Iterable[Any] = (),
    within_inputs: bool = False,
) -> None:
    """Before any work, refuse an output that can only end badly: the current directory (an
    empty path is one), a file where the output is a folder or a folder where it is a file,
    and a path equal to or inside one of the stage's inputs (paths, or lists of them; names
    that are not paths, like `expert`, are passed over). With `within_inputs`, an output may
    lie inside an input (features' cache inside its shards), never be one. `folder` None: the
    output may be either (a log: a ROS 2 bag is a folder, MCAP and ROS 1 logs files).

    Raises:
        DrivelogError: one of those, in one line.
    """
    if not isinstance(output, Path):
        return
    here = output.resolve()
    if here == Path.cwd().resolve() or here == Path(here.anchor):
        raise DrivelogError(
            f"{str(output) or '(empty)'}: the current directory or the root; give {stage} an "
            "output of its own"
        )
    if output.exists() and folder is not None and output.is_dir() != folder:
        kinds = ("a file", "a folder") if folder else ("a folder", "a file")
        raise DrivelogError(f"{output}: {kinds[0]}, where {stage} writes {kinds[1]}")
    for given in _paths(inputs):
        source = given.resolve()
        inside = source in here.parents and not within_inputs
        if given.exists() and (here == source or inside):
            raise DrivelogError(
                f"{output}: inside {stage}'s input {given}; give an output outside its inputs"
            )


def refuse_existing(
    output: StoragePath,
    stage: str,
    force: bool,
    *,
    folder: bool | None = True,
    inputs: Iterable[Any] = (),
) -> None:
    """For a stage that makes its output whole and never resumes it: `refuse_misplaced`, then
    an output already there without --force (which `refuse_unless_own` then narrows to the
    stage's own).

    Raises:
        DrivelogError: either, in one line.
    """
    refuse_misplaced(output, stage, folder=folder, inputs=inputs)
    clear_killed(output)
    if output.exists() and not force and not _empty_folder(output):
        raise DrivelogError(f"{output}: already exists; pass --force to replace it")


def _empty_folder(path: StoragePath) -> bool:
    return path.is_dir() and not any(path.iterdir())


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def clear_killed(output: StoragePath) -> None:
    """Clear what a killed writer of `output` left beside it: its temporaries
    (`.NAME.partial-PID`, `.NAME.old-PID`) whose process is gone. A folder moved aside just
    before its replacement was renamed in (the writer killed between the two renames) is put
    back where it was, not deleted: it is the last whole output. Temporaries of a live process
    are another writer's, and kept.
    """
    if not isinstance(output, Path) or not output.parent.is_dir():
        return
    for path in sorted(output.parent.glob(f".{glob.escape(output.name)}.*-*")):
        found = TEMPORARY.match(path.name)
        if found is None or found["target"] != output.name or _alive(int(found["pid"])):
            continue
        if found["kind"] == "old" and (not output.exists() or _empty_folder(output)):
            remove(output)
            move(path, output)
        else:
            remove(path)


def _paths(inputs: Iterable[Any]) -> Iterator[Path]:
    for given in inputs:
        if isinstance(given, (list, tuple)):
            yield from _paths(given)
        elif isinstance(given, (str, Path)) and str(given):
            yield Path(given)


@contextmanager
def sole_writer(
    output: StoragePath,
    stage: str,
    *,
    folder: bool | None = True,
    inputs: Iterable[Any] = (),
    within_inputs: bool = False,
) -> Iterator[None]:
    """Hold an exclusive lock on an output for the block; a second writer is refused.

    The lock is flock(2) on the output folder itself (made if missing, and removed again if the
    block leaves it empty), so no file is added to it, and it goes when the process ends,
    however it ends. An output that is a file (`folder=False`) is locked only if it exists: two
    writers of a new file each write it whole, by rename, and the last one wins. An output at an
    fsspec URL cannot be locked: writers there must not overlap (docs/scale.md). The ranks of a
    torchrun job other than 0 write nothing of their own and take no lock.

    Before that, `refuse_misplaced` checks the output against `inputs`, and `clear_killed`
    clears what a killed writer left beside it.

    Raises:
        DrivelogError: another process holds the output, or it is misplaced.
    """
    refuse_misplaced(output, stage, folder=folder, inputs=inputs, within_inputs=within_inputs)
    if not isinstance(output, Path) or os.environ.get("RANK", "0") != "0":
        yield
        return
    clear_killed(output)
    made = bool(folder) and not output.exists()
    if folder:
        make_folder(output)
    where = output if folder else output.parent
    if where.is_dir() and not os.access(where, os.W_OK):  # before any work: a read-only disk
        raise DrivelogError(f"{where}: read-only here, so {stage} cannot write its output")
    if not folder and not output.is_file():
        yield
        return
    fd = os.open(output, os.O_RDONLY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise DrivelogError(
                f"{output}: another drivelog process is writing to it; wait until it ends, "
                f"or give {stage} another output"
            ) from None
        yield
    finally:
        os.close(fd)
        if made:
            remove_if_empty(output)


def writes_to(
    argument: str,
    stage: str,
    *,
    folder: bool | None = True,
    inputs: tuple[str, ...] = (),
    within_inputs: bool = False,
) -> Callable[[F], F]:
    """Decorate a stage's run function: it holds `sole_writer` on the output it is given as
    `argument` while it runs, which must lie outside the arguments named in `inputs`. An
    optional output given as None (evaluate's CSV) is not written, and not held."""

    def decorate(run: F) -> F:
        signature = inspect.signature(run)

        @functools.wraps(run)
        def locked(*args: Any, **kwargs: Any) -> Any:
            bound = signature.bind(*args, **kwargs).arguments
            if bound.get(argument) is None:
                return run(*args, **kwargs)
            given = [bound[name] for name in inputs if bound.get(name) is not None]
            output = as_path(bound[argument])
            with sole_writer(
                output, stage, folder=folder, inputs=given, within_inputs=within_inputs
            ):
                return run(*args, **kwargs)

        return cast(F, locked)

    return decorate
