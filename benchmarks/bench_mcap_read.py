"""Reading an MCAP file in log-time order: drivelog's reader, which checks every chunk's CRC and
its chunk-index entry, against mcap's own SeekingReader, which checks neither.

Both read every message of the same synthetic drive (30 s, 320x180 cameras) in the same
process, best of 3. Prints the ratio; exits non-zero if the checks make drivelog's reader slower
than mcap's by more than a quarter.
"""

from __future__ import annotations

import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from mcap.reader import SeekingReader
from table import report_figure

from drivelog.config import SynthConfig
from drivelog.logs.mcap import McapLog
from pipelines.synth import run_synth

ALLOWED_RATIO = 1.25


def best_of(runs: int, fn: Callable[[], int]) -> tuple[float, int]:
    times, count = [], 0
    for _ in range(runs):
        start = time.perf_counter()
        count = fn()
        times.append(time.perf_counter() - start)
    return min(times), count


def main() -> int:
    with tempfile.TemporaryDirectory() as root:
        log = run_synth(Path(root) / "drive.mcap", "mcap", SynthConfig(minutes=0.5, seed=1)).log

        def drivelog_reader() -> int:
            with McapLog(log) as reader:
                return sum(1 for _ in reader.records())

        def mcap_reader() -> int:
            with log.open("rb") as f:
                return sum(1 for _ in SeekingReader(f).iter_messages(log_time_order=True))

        ours, n_ours = best_of(3, drivelog_reader)
        theirs, n_theirs = best_of(3, mcap_reader)
        size_mb = log.stat().st_size / 1e6
    assert n_ours == n_theirs, (n_ours, n_theirs)
    ratio = ours / theirs
    print(f"synthetic drive: {size_mb:.1f} MB, {n_ours} messages")
    print(f"drivelog (CRCs and index checked): {ours * 1e3:8.1f} ms")
    print(f"mcap SeekingReader (no checks):    {theirs * 1e3:8.1f} ms")
    print(f"time ratio: {ratio:.2f} (allowed: {ALLOWED_RATIO:.2f})")
    met = report_figure(
        "MCAP read time / mcap's SeekingReader",
        ratio,
        "mcap's own reader, no CRC checks",
        at_most=ALLOWED_RATIO,
    )
    return 0 if met else 1


if __name__ == "__main__":
    sys.exit(main())
