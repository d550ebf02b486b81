"""Settings as frozen dataclasses, made from plain values in one way.

A table of a TOML file (a vehicle profile's `[clock]`, an experiment plan's `[training]`) becomes
its dataclass through `build`, a parsed command line through `from_args`. The dataclass is the
specification: its fields are the keys it accepts, their annotations the types, their defaults
the defaults, and `number(default, RANGE)` the values a number accepts. An unknown key, a
missing required key, a wrong type or a value out of range is one error that names the file
(or option) and the key; an unknown key's error lists what the table accepts.

Standard library only, like drivelog.config: the command line uses it before any heavy import.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import types
import typing
from typing import Any, Literal, NamedTuple

from drivelog.errors import DrivelogError


class Range(NamedTuple):
    """The values a number key accepts: from `low` to `high` (both finite), `low` itself left
    out where `above`; with `either_sign`, the same bounds on the value's size, of either sign
    (a scale that may flip a signal). Every number has an upper bound: a hostile 1e308 is one
    error, never an overflow or a multi-gigabyte allocation later on."""

    low: float
    high: float
    above: bool = False
    either_sign: bool = False

    @property
    def words(self) -> str:
        low, high = _bound(self.low), _bound(self.high)
        low = f"above {low}" if self.above else f"from {low}"
        ends = f"{low} and at most {high}" if self.above else f"{low} to {high}"
        return f"{ends} in size, of either sign" if self.either_sign else ends

    def holds(self, value: float) -> bool:
        size = abs(value) if self.either_sign else value
        return (size > self.low if self.above else size >= self.low) and size <= self.high


def _bound(value: float) -> str:
    return f"{int(value):,}" if float(value).is_integer() and abs(value) < 1e10 else f"{value:g}"


#: Ranges that many settings share.
COUNT = Range(1, 10**9)  # steps, intervals, attempts
SEED = Range(0, 2**32 - 1)  # numpy's seeds (and so every town's)
SHARE = Range(0, 1, above=True)  # a fraction of the data, some of it kept
PROPORTION = Range(0, 1)  # a fraction, none or all of it too
PERCENT = Range(1, 100)  # JPEG quality
IMAGE_SIDE = Range(8, 4096)  # pixels of a stored or rendered image, each side
#: The image size (width, height) that synth logs and ingest's stored images default to.
IMAGE_SIZE = (320, 180)
#: The smaller size that runs on two CPU cores: the demo's and the plans' cameras, and the
#: simulator's when nothing says otherwise (a run's own size wins in drivelog drive).
CPU_IMAGE_SIZE = (160, 90)
CHANNEL_SCALE = Range(0, 8, above=True)  # the model's channel multiplier
#: Keys that settings files spelled otherwise before, by their old name: the error says the new.
RENAMED = {"width": "channel_scale"}
BATCH = Range(1, 4096)
LEARNING_RATE = Range(0, 10, above=True)
WORKERS = Range(0, 256)  # processes (0: in the calling process)
METRES = Range(0, 1000)  # a distance along a route
BINS = Range(1, 1000)


def number(
    default: Any, accepts: Range, help: str | None = None, metavar: str | None = None
) -> Any:
    """A number key with its default and the range that `build` checks it against; `help`
    (which may say `{default}`) and `metavar` are its command-line option's, where it has one
    (cli.argtypes.add_settings)."""
    return dataclasses.field(
        default=default, metadata={"range": accepts, "help": help, "metavar": metavar}
    )


def switch(help: str) -> Any:
    """A yes-or-no key, off by default; `help` is its command-line switch's."""
    return dataclasses.field(default=False, metadata={"help": help})


def choice(default: str, help: str) -> Any:
    """A key of a `Literal` type with its default; `help` (which may say `{default}`) is its
    command-line option's, whose choices are the type's values."""
    return dataclasses.field(default=default, metadata={"help": help})


def shown(value: Any, limit: int = 60) -> str:
    """A value as an error shows it: its repr, cut short."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


_PLURAL = {str: "strings", int: "whole numbers", float: "numbers"}


def _check_type(value: Any, hint: Any, where: str, error: type[Exception]) -> Any:
    """`value` as the type `hint` names (a TOML integer for a float field becomes a float)."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        options = [a for a in typing.get_args(hint) if a is not type(None)]
        return None if value is None else _check_type(value, options[0], where, error)
    if origin is Literal:
        allowed = typing.get_args(hint)
        if value not in allowed:
            raise error(
                f"{where} must be one of {', '.join(map(repr, allowed))}, got {shown(value)}"
            )
        return value
    if origin is tuple:  # tuple[T, ...] or tuple[T, T]: a TOML array (or argparse's list) of T
        items = typing.get_args(hint)
        item = items[0]
        if not isinstance(value, list | tuple):
            raise error(f"{where} must be a list of {_PLURAL[item]}, got {shown(value)}")
        if Ellipsis not in items and len(value) != len(items):
            raise error(f"{where} must be {len(items)} {_PLURAL[item]}, got {shown(value)}")
        try:
            return tuple(_check_type(v, item, where, error) for v in value)
        except error:
            raise error(f"{where} must be a list of {_PLURAL[item]}, got {shown(value)}") from None
    if hint is bool:
        if not isinstance(value, bool):
            raise error(f"{where} must be true or false, got {shown(value)}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise error(f"{where} must be a number, got {shown(value)}")
        if not math.isfinite(value):
            raise error(f"{where} must be a finite number, got {shown(value)}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise error(f"{where} must be a whole number, got {shown(value)}")
        return value
    if hint is str:
        if not isinstance(value, str) or not value:
            raise error(f"{where} must be a non-empty string, got {shown(value)}")
        return value
    raise TypeError(f"unsupported field type {hint}")  # a bug in a settings dataclass


def _checked(
    f: dataclasses.Field[Any], hint: Any, value: Any, key: str, error: type[Exception]
) -> Any:
    value = _check_type(value, hint, key, error)
    accepts: Range | None = f.metadata.get("range")
    items = value if isinstance(value, tuple) else (value,)  # a list's range is each item's
    if accepts is not None and value is not None:
        for item in items:
            if not accepts.holds(item):
                raise error(f"{key} must be {accepts.words}, got {shown(item)}")
    return value


def _numeric(hint: Any) -> bool:
    """Whether a field holds numbers: int or float, alone, optional or in a tuple."""
    if hint in (int, float):
        return True
    return any(_numeric(a) for a in typing.get_args(hint) if a is not Ellipsis)


_RANGED: set[type[Any]] = set()


def _require_ranges(cls: type[Any]) -> None:
    """Every number field of a settings dataclass declares its range: a field added without
    one fails the first build (a bug, caught by any test that builds the class)."""
    if cls in _RANGED:
        return
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if _numeric(hints[f.name]) and "range" not in f.metadata:
            raise TypeError(f"{cls.__name__}.{f.name} is a number without its range (number())")
    _RANGED.add(cls)


def build(
    cls: type[Any], table: Any, where: str, source: Any, error: type[Exception] = DrivelogError
) -> Any:
    """`cls` from the TOML table at `where` ("clock", "data.synth"; "" for the file's top level)
    of the file `source`; a field whose type is a dataclass is built from the sub-table."""
    _require_ranges(cls)
    label = f"{source}: [{where}]" if where else f"{source}:"
    if not isinstance(table, dict):
        raise error(f"{label} must be a table")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(table) - set(fields))
    if unknown:
        renamed = RENAMED.get(unknown[0])
        if renamed in fields:
            raise error(f"{label} '{unknown[0]}' is named '{renamed}' now")
        raise error(f"{label} unknown key '{unknown[0]}'; allowed: {', '.join(fields)}")
    values = {}
    for name, f in fields.items():
        path = f"{where}.{name}" if where else name
        if name in table:
            table_type = _dataclass_in(hints[name])
            if table_type is not None:
                values[name] = build(table_type, table[name], path, source, error)
            else:
                values[name] = _checked(f, hints[name], table[name], f"{source}: {path}", error)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise error(f"{label} missing required key '{name}'")
    return cls(**values)


def _dataclass_in(hint: Any) -> type[Any] | None:
    """The dataclass that a field's type names (alone or with None), if any."""
    options = (
        typing.get_args(hint)
        if typing.get_origin(hint) in (typing.Union, types.UnionType)
        else (hint,)
    )
    found = [a for a in options if dataclasses.is_dataclass(a)]
    return found[0] if found else None  # type: ignore[return-value]


def from_args(cls: type[Any], args: argparse.Namespace, **dests: str) -> Any:
    """`cls` from a parsed command line: each field from the option of its name, or of the dest
    that `dests` names for it (`horizon_s="horizon"`), checked as `build` checks a key; a field
    without an option keeps its default."""
    _require_ranges(cls)
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    if set(dests) - set(fields):
        raise TypeError(f"{cls.__name__} has no field {sorted(set(dests) - set(fields))[0]}")
    values = {}
    for name, f in fields.items():
        dest = dests.get(name, name)
        if hasattr(args, dest):
            option = "--" + dest.replace("_", "-")
            values[name] = _checked(f, hints[name], getattr(args, dest), option, DrivelogError)
        elif name in dests:
            raise TypeError(f"the command line has no option for {cls.__name__}.{name}")
    return cls(**values)
