"""Argument types shared by the commands: each rejects a bad value with argparse's usage error."""

from __future__ import annotations

import argparse


def positive(text: str) -> int:
    """An integer of at least 1 (steps, batch sizes, bins, workers)."""
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value} is not a positive number")
    return value


def non_negative(text: str) -> int:
    """An integer of at least 0 (retries)."""
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"{value} is negative")
    return value


def distance(text: str) -> float:
    """A finite distance in metres, 0 or more."""
    value = float(text)
    if not 0 <= value < float("inf"):
        raise argparse.ArgumentTypeError(f"{value} is not a distance of 0 m or more")
    return value


def fraction(text: str) -> float:
    """A share in (0, 1]."""
    value = float(text)
    if not 0 < value <= 1:
        raise argparse.ArgumentTypeError(f"{value} is not in (0, 1]")
    return value
