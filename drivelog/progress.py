"""Progress of long work: frames done, rate and time left, one line per interval."""

from __future__ import annotations

import sys
import time
from typing import TextIO


def counted(n: int, noun: str) -> str:
    """`n` with its noun in the number it needs: "1 episode", "2 episodes", "0 logs"."""
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"


class Progress:
    """Prints `label: done/total unit, rate unit/s, time left` at most once per `interval_s`.

    Stages call `start`, `update` and `finish`; the CLI hands one in, tests and notebooks may
    leave it out.
    """

    def __init__(self, unit: str = "frames", interval_s: float = 1.0, stream: TextIO | None = None):
        self.unit, self.interval_s = unit, interval_s
        self.stream = stream or sys.stderr
        self.label, self.total, self.done = "", 0, 0
        self._t0 = self._last = 0.0

    def start(self, label: str, total: int) -> None:
        self.label, self.total, self.done = label, total, 0
        self._t0 = self._last = time.monotonic()

    def update(self, done: int) -> None:
        self.done = done
        now = time.monotonic()
        if now - self._last >= self.interval_s:
            self._last = now
            self._print(now)

    def finish(self) -> None:
        self._print(time.monotonic(), final=True)

    def line(self, now: float, final: bool = False) -> str:
        elapsed = max(now - self._t0, 1e-9)
        rate = self.done / elapsed
        if final:
            done = f"{self.done} {self.unit} in {elapsed:.1f} s"
            return f"{self.label}: {done} ({rate:.0f} {self.unit}/s)"
        left = (self.total - self.done) / rate if rate > 0 else float("inf")
        return (
            f"{self.label}: {self.done}/{self.total} {self.unit}, {rate:.0f} {self.unit}/s, "
            f"{left:.0f} s left"
        )

    def _print(self, now: float, final: bool = False) -> None:
        print(self.line(now, final), file=self.stream, flush=True)
