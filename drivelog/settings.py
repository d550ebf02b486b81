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
from collections.abc import Callable
from typing import Any, Literal, NamedTuple

from drivelog.errors import DrivelogError


class Range(NamedTuple):
    """The values a number key accepts, and how an error says so."""

    words: str
    holds: Callable[[float], bool]


POSITIVE = Range("above 0", lambda v: v > 0)
NOT_NEGATIVE = Range("0 or more", lambda v: v >= 0)
NOT_ZERO = Range("other than 0", lambda v: v != 0)
PERCENT = Range("from 1 to 100", lambda v: 1 <= v <= 100)


def number(default: Any, accepts: Range) -> Any:
    """A number key with its default and the range that `build` checks it against."""
    return dataclasses.field(default=default, metadata={"range": accepts})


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
    if origin is tuple:  # tuple[T, ...]: a TOML array (or argparse's list) of T
        item = typing.get_args(hint)[0]
        if not isinstance(value, list | tuple):
            raise error(f"{where} must be a list of {_PLURAL[item]}, got {shown(value)}")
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
    if accepts is not None and value is not None and not accepts.holds(value):
        raise error(f"{key} must be {accepts.words}, got {shown(value)}")
    return value


def build(
    cls: type[Any], table: Any, where: str, source: Any, error: type[Exception] = DrivelogError
) -> Any:
    """`cls` from the TOML table at `where` ("clock", "data.synth"; "" for the file's top level)
    of the file `source`; a field whose type is a dataclass is built from the sub-table."""
    label = f"{source}: [{where}]" if where else f"{source}:"
    if not isinstance(table, dict):
        raise error(f"{label} must be a table")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(table) - set(fields))
    if unknown:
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
