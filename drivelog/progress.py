"""Progress of long work: done, rate and time left, fitted to where it goes.

On a terminal the status is one line redrawn in place, with a bar; into a file (a CI log, `2>
run.log`) it is a line at most every 10 s or every tenth of the work, and the last one; with
`drivelog --quiet`, nothing (`Progress.quiet`). Lines that are news, not status (a log skipped
as unchanged), go through `say` and are printed once, above the status.
"""

from __future__ import annotations

import sys
import time
from typing import ClassVar, TextIO


def counted(n: int, noun: str) -> str:
    """`n` with its noun in the number it needs: "1 episode", "2 episodes", "0 logs"."""
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"


#: A file gets a status line at most this often, or after this share of the work.
FILE_INTERVAL_S = 10.0
FILE_STEP = 0.1
#: A terminal's status line is redrawn at most this often.
TERMINAL_INTERVAL_S = 0.25
BAR_WIDTH = 20


class Progress:
    """Shows `label: done/total unit, rate unit/s, time left` as it goes (see the module).

    Stages call `start`, `update` and `finish` (or `show` with a line of their own); the CLI
    hands one in, tests and notebooks may leave it out.
    """

    #: Set by `drivelog --quiet`: no progress at all, only results, warnings and errors.
    quiet: ClassVar[bool] = False

    def __init__(self, unit: str = "frames", stream: TextIO | None = None) -> None:
        self.unit = unit
        self.stream = stream or sys.stderr
        self.label, self.total, self.done = "", 0, 0
        self._t0 = time.monotonic()
        self._shown_at, self._shown_share = -float("inf"), -1.0
        self._drawn = False  # a terminal status line is on screen, without its newline
        isatty = getattr(self.stream, "isatty", None)
        self.terminal = bool(isatty and isatty())

    def start(self, label: str, total: int) -> None:
        self.label, self.total, self.done = label, total, 0
        self._t0 = time.monotonic()
        self._shown_at, self._shown_share = -float("inf"), -1.0

    def update(self, done: int) -> None:
        self.done = done
        share = done / self.total if self.total else 0.0
        self.show(self.line(time.monotonic()), share)

    def finish(self) -> None:
        self.show(self.line(time.monotonic(), final=True), 1.0, final=True)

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

    def show(self, text: str, share: float, final: bool = False) -> None:
        """A status line for `share` of the work done: drawn if it is due (always if final)."""
        if self.quiet:
            return
        now = time.monotonic()
        if self.terminal:
            if not final and now - self._shown_at < TERMINAL_INTERVAL_S:
                return
            filled = round(BAR_WIDTH * min(max(share, 0.0), 1.0))
            bar = f"[{'#' * filled}{'.' * (BAR_WIDTH - filled)}] "
            self.stream.write(f"\r{bar}{text}\x1b[K" + ("\n" if final else ""))
            self._drawn = not final
        else:
            due = now - self._shown_at >= FILE_INTERVAL_S or share - self._shown_share >= FILE_STEP
            if not (final or due):
                return
            self.stream.write(text + "\n")
        self.stream.flush()
        self._shown_at, self._shown_share = now, share

    def say(self, text: str) -> None:
        """A line of news, printed once (above a terminal's status line), even between
        status updates; not shown with --quiet."""
        if self.quiet:
            return
        if self._drawn:
            self.stream.write("\r\x1b[K")
            self._drawn = False
        self.stream.write(text + "\n")
        self.stream.flush()
