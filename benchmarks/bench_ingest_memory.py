"""Peak memory of ingest does not grow with the log's length.

Ingests a short and a three-times-longer synthetic log, each in a fresh process with one worker,
and prints each process's peak resident memory (ru_maxrss) and their ratio.

    python benchmarks/bench_ingest_memory.py [--minutes M]
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from table import report_figure

from drivelog.config import SynthConfig
from pipelines.synth import run_synth

REPO = Path(__file__).resolve().parents[1]


def peak_rss_mb(log: Path, profile: Path, out: Path) -> float:
    script = (
        "from pathlib import Path; from pipelines.ingest import IngestConfig, run_ingest; "
        f"run_ingest([Path({str(log)!r})], Path({str(profile)!r}), Path({str(out)!r}), "
        "IngestConfig(workers=1))"
    )
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=REPO)
    _, status, usage = os.wait4(proc.pid, 0)
    if status != 0:
        raise SystemExit(f"ingest of {log} failed")
    return usage.ru_maxrss / 1024


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=2.0, help="the short log's length")
    args = parser.parse_args()
    root = Path(tempfile.mkdtemp(prefix="bench-memory-"))
    try:
        peaks = {}
        for minutes in (args.minutes, 3 * args.minutes):
            cfg = SynthConfig(minutes=minutes, seed=2, camera_size=(640, 360))
            synth = run_synth(root / f"drive-{minutes:g}.mcap", "mcap", cfg)
            peaks[minutes] = peak_rss_mb(synth.log, synth.profile, root / f"ds-{minutes:g}")
            size = synth.log.stat().st_size / 1e6
            print(f"{minutes:g} min log ({size:.0f} MB): peak RSS {peaks[minutes]:.0f} MB")
    finally:
        shutil.rmtree(root, ignore_errors=True)
    short, long = peaks[args.minutes], peaks[3 * args.minutes]
    print(f"peak memory ratio, 3x longer log: {long / short:.2f}")
    met = report_figure(
        "ingest peak memory, 3x longer log",
        long / short,
        "the same ingest of a log a third as long",
        at_most=1.25,
    )
    return 0 if met else 1


if __name__ == "__main__":
    sys.exit(main())
