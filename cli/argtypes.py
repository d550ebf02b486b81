"""Argument types shared by the commands: each rejects a bad value with argparse's usage error.

Every number an option takes is read by `number` against a declared `Range` (drivelog.settings),
mostly the range of the settings field the option sets (`setting`): empty, NaN, infinite,
non-numeric and out-of-range values are exit 2 with one line, before any work, and a test walks
every command's options to hold every number to it (tests/test_arguments.py).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import typing
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from drivelog.errors import DrivelogError
from drivelog.settings import IMAGE_SIDE, Range
from drivelog.storage import StoragePath, as_path

if TYPE_CHECKING:
    from pipelines.executor import ExecutorConfig


class NumberType:
    """An argparse type: a number of `kind` within `accepts`; `accepts` is kept for the test
    that walks every option."""

    def __init__(
        self, kind: type[int] | type[float], accepts: Range, field: str | None = None
    ) -> None:
        self.kind = kind
        self.accepts = accepts
        self.field = field  # the settings key it sets: what `--config FILE.toml` names it by
        self.__name__ = kind.__name__  # argparse names the type in its "invalid int value"

    def __call__(self, text: str) -> int | float:
        try:
            value = self.kind(text)
        except ValueError:
            words = "a whole number" if self.kind is int else "a number"
            raise argparse.ArgumentTypeError(f"'{text}' is not {words}") from None
        if not math.isfinite(value) or not self.accepts.holds(value):
            raise argparse.ArgumentTypeError(f"{text} is not {self.accepts.words}")
        return value


def number(kind: type[int] | type[float], accepts: Range) -> NumberType:
    """A number option that sets no settings field (a loader's workers)."""
    return NumberType(kind, accepts)


def add_workers(parser: argparse.ArgumentParser, help_text: str) -> None:
    """`--workers N` (1 to 256, default None: the command's own default): processes at once."""
    parser.add_argument("--workers", type=number(int, Range(1, 256)), default=None, help=help_text)


def add_resume(parser: argparse.ArgumentParser, resume_help: str) -> None:
    """`--resume` and `--stop-after N`: a training that stops with a checkpoint and goes on."""
    from drivelog.settings import COUNT

    parser.add_argument("--resume", action="store_true", help=resume_help)
    parser.add_argument(
        "--stop-after",
        type=number(int, COUNT),
        metavar="N",
        help="stop after N steps of this invocation, with a checkpoint (continue with --resume)",
    )


def add_executor(parser: argparse.ArgumentParser, what: str) -> None:
    """`--executor local|ray` and `--ray-address`: where a command's tasks (`what`) run."""
    from pipelines.executor import EXECUTORS

    parser.add_argument(
        "--executor",
        choices=EXECUTORS,
        default="local",
        help=f"run the {what} in processes here (local) or as Ray tasks on a cluster (ray; "
        "pip install -e '.[ray]'); docs/scale.md",
    )
    parser.add_argument(
        "--ray-address",
        metavar="ADDRESS",
        help="the Ray cluster (host:port or ray://host:port); default: RAY_ADDRESS, the cluster "
        "`ray start` made on this machine, or else a new one here",
    )


def check_executor(args: argparse.Namespace) -> None:
    """`--ray-address` only with `--executor ray`."""
    if args.ray_address and args.executor != "ray":
        raise DrivelogError("--ray-address needs --executor ray")


def executor_from(args: argparse.Namespace) -> ExecutorConfig:
    """The ExecutorConfig that `--executor`, `--ray-address` and `--workers` give (default
    workers: one per core here, the cluster's CPUs on Ray)."""
    from pipelines.drive import CORES
    from pipelines.executor import ExecutorConfig

    check_executor(args)
    local = None if args.executor == "ray" else CORES
    return ExecutorConfig(args.executor, args.workers or local, args.ray_address)


def setting(cls: type[Any], name: str) -> NumberType:
    """The type of the option that sets `cls.name`: the field's own kind and declared range."""
    found = {f.name: f for f in dataclasses.fields(cls)}[name]
    hint = typing.get_type_hints(cls)[name]
    kinds = [k for k in (int, float) if k is hint or k in typing.get_args(hint)]
    return NumberType(kinds[0], found.metadata["range"], name)


def add_settings(
    parser: argparse.ArgumentParser,
    cls: type[Any],
    *names: str,
    flags: dict[str, str] | None = None,
    dests: dict[str, str] | None = None,
) -> None:
    """One option per field of `cls` named, in order: `--the-name` (or the flag that `flags`
    gives for it, and the destination `dests` gives), with the field's default and the help
    (its `{default}` filled in) and metavar that the field declares. A number field's kind
    and range are its type; a `bool` field is a switch (`store_true`); a `Literal` field's
    values are its choices."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    hints = typing.get_type_hints(cls)
    defaults = cls()
    for name in names:
        meta, default, hint = fields[name].metadata, getattr(defaults, name), hints[name]
        if meta.get("help") is None:
            raise TypeError(f"{cls.__name__}.{name} declares no help for its option")
        extra: dict[str, Any] = {"metavar": meta["metavar"]} if meta.get("metavar") else {}
        if dests and name in dests:
            extra["dest"] = dests[name]
        if hint is bool:
            extra["action"] = "store_true"
        elif typing.get_origin(hint) is Literal:
            extra["choices"] = typing.get_args(hint)
        else:
            extra["type"] = setting(cls, name)
        parser.add_argument(
            (flags or {}).get(name, "--" + name.replace("_", "-")),
            default=default,
            help=meta["help"].format(default=default),
            **extra,
        )


def camera_size(text: str) -> tuple[int, int]:
    """WIDTHxHEIGHT, each side within the image range."""
    side = NumberType(int, IMAGE_SIDE)
    parts = text.lower().split("x")
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"'{text}' is not WIDTHxHEIGHT, e.g. 1280x720")
    width, height = (side(part) for part in parts)
    return int(width), int(height)


camera_size.accepts = IMAGE_SIDE  # type: ignore[attr-defined]


class OutputPath:
    """The type of an argument that names what a command writes: a local path or, with `url`,
    any fsspec URL. `cli.main` puts every value of such an argument through the one output
    guard (drivelog.atomic.refuse_misplaced) before the command runs, and tests/test_outputs.py
    walks every command's output arguments with hostile paths; so a command added later is
    guarded and tested by declaring its output this way.

    `kind`: what the command writes there: a folder, a file, or a log (a ROS 2 bag is a
    folder, an MCAP or ROS 1 log a file). `in_place`: the command adds to
    an existing folder of its own format (a dataset, a run), which its stage checks, so it is
    not held to the rules for a new output (`.` may be a dataset). `within_inputs`: the output
    may lie inside an input (features' cache in its shards), never be one.
    """

    def __init__(
        self,
        kind: Literal["folder", "file", "log"],
        *,
        url: bool = False,
        in_place: bool = False,
        within_inputs: bool = False,
    ) -> None:
        self.kind = kind
        self.url = url
        self.in_place = in_place
        self.within_inputs = within_inputs
        self.__name__ = "path"

    def __call__(self, text: str) -> StoragePath:
        # What it adds to is read first, so an empty one is refused as an input's is.
        return _path(text, self.url) if self.in_place else as_path(text) if self.url else Path(text)


class InputPath:
    """The type of an argument that names what a command reads: a local path or, with `url`,
    any fsspec URL. An empty one is a usage error: `Path("")` is the current directory, which
    `view ""` once read as a log and wrote its recording into."""

    def __init__(self, *, url: bool = False) -> None:
        self.url = url
        self.__name__ = "path"

    def __call__(self, text: str) -> StoragePath:
        return _path(text, self.url)


def _path(text: str, url: bool) -> StoragePath:
    """A path that something is read from: never empty."""
    if not text.strip():
        raise argparse.ArgumentTypeError("an empty path; give . for the current folder")
    return as_path(text) if url else Path(text)


#: The two input kinds, as the commands take them.
LOCAL, ANYWHERE = InputPath(), InputPath(url=True)
