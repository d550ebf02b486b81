"""`drivelog synth` throughput against JPEG encoding alone, in the same run, on the same frames.

For three cameras at 160x90 and at 320x180: a synthetic drive of `--minutes` (by default the
length synth writes by default, 2 minutes: at half a minute the workers' start, about 2.3 s,
took most of their gain) written with one
process and with `--workers` processes (the bytes must be the same), `--repeats` pairs of them
by turns, the first of a pair alternating, against the floor that no renderer can go under,
encoding the same frames as JPEG (decoded from the log first, so the encode sees the very
pixels the log holds). Prints camera frames per second for each (the best of the repeats), the
ratio of one process to the floor, and the gain of the workers over one process: the median of
the pairs' (the bar: 1.5x with 2 workers on 2 cores; until 2026-12-25 one pair, whose gain read
1.47 to 1.86 from run to run of the same tree).

Then the renderer against the one of `--against` (b260aee, the tree when issue 37 asked for 3x
at 320x180 on one core): that revision's drivelog and pipelines, taken from git (`git archive`,
into a temporary folder: the repository is not touched), and this tree's, each writing the same
half-minute drive at 320x180 in one process in a fresh Python, by turns (`--pairs` times, 5:
until 2026-12-25 3, and this tree's half minute took 2.8 to 4.3 s within one run, six pairs
reading 2.37 to 4.31x); the figure is the median of the pairs' ratios. Skipped, with a line,
where git lacks the revision.

    python benchmarks/bench_synth.py [--minutes M] [--workers N] [--repeats R] [--against REV]
        [--pairs P]
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from table import report_figure

from drivelog.config import SynthConfig
from drivelog.logs import open_log
from drivelog.synth.log import CAMERA_TOPICS
from pipelines.synth import run_synth

REQUIRED = 1.5
SIZES = ((160, 90), (320, 180))
AGAINST = "b260aee"
AGAINST_REQUIRED = 3.0
#: One process writing a drive, timed, in the tree that PYTHONPATH puts first.
_ONE_PROCESS = """
import sys, time
from pathlib import Path
from drivelog.config import SynthConfig
import pipelines.synth
from pipelines.synth import run_synth
if __name__ == "__main__":
    out, minutes, width, height = Path(sys.argv[1]), float(sys.argv[2]), *map(int, sys.argv[3:])
    cfg = SynthConfig(minutes=minutes, seed=3, camera_size=(width, height))
    start = time.perf_counter()
    run_synth(out, "mcap", cfg, workers=1)
    print(pipelines.synth.__file__, time.perf_counter() - start)
"""


def jpeg_alone(log: Path, quality: int) -> tuple[float, int]:
    """Seconds to JPEG-encode every camera frame of the log (decoded first, not timed)."""
    with open_log(log) as reader:
        frames = [
            cv2.imdecode(np.frombuffer(bytes(m.message.data), np.uint8), cv2.IMREAD_COLOR)
            for m in reader.messages(list(CAMERA_TOPICS.values()))
        ]
    params = [int(cv2.IMWRITE_JPEG_QUALITY), quality]
    start = time.perf_counter()
    for bgr in frames:
        cv2.imencode(".jpg", bgr, params)
    return time.perf_counter() - start, len(frames)


def one_process_seconds(tree: Path, out: Path, minutes: float, size: tuple[int, int]) -> float:
    """Seconds for `tree`'s synth to write a drive in one process, in a fresh Python."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    # -P: no working folder on sys.path, whose drivelog/ (the repository root's) would win.
    args = [sys.executable, "-P", "-c", _ONE_PROCESS, str(out), str(minutes), *map(str, size)]
    done = subprocess.run(args, env=env, capture_output=True, text=True, check=True)
    source, seconds = done.stdout.split()[-2:]
    if not Path(source).is_relative_to(tree):
        raise RuntimeError(f"{tree}'s synth was asked for, {source} ran")
    return float(seconds)


def against_revision(revision: str, pairs: int, root: Path) -> float | None:
    """The median ratio of `revision`'s one-process synth time to this tree's (half a minute at
    320x180, by turns), or None where git lacks the revision."""
    here = Path(__file__).resolve().parent.parent
    old = root / "against"
    old.mkdir()
    archive = subprocess.run(
        ["git", "-C", str(here), "archive", revision, "drivelog", "pipelines"], capture_output=True
    )
    if archive.returncode != 0:
        print(f"against {revision}: skipped, git has no such revision here")
        return None
    subprocess.run(["tar", "-x", "-C", str(old)], input=archive.stdout, check=True)
    ratios = []
    for k in range(pairs):
        before = one_process_seconds(old, root / f"old-{k}.mcap", 0.5, SIZES[1])
        now = one_process_seconds(here, root / f"new-{k}.mcap", 0.5, SIZES[1])
        ratios.append(before / now)
        print(f"  {revision} {before:6.2f} s, this tree {now:6.2f} s: {before / now:.2f}x")
    return float(np.median(ratios))


def timed_synth(out: Path, cfg: SynthConfig, workers: int) -> float:
    start = time.perf_counter()
    run_synth(out, "mcap", cfg, workers=workers)
    return time.perf_counter() - start


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=SynthConfig().minutes)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--against", default=AGAINST)
    parser.add_argument("--pairs", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    root = Path(tempfile.mkdtemp(prefix="bench-synth-"))
    gains = []
    try:
        for width, height in SIZES:
            cfg = SynthConfig(minutes=args.minutes, seed=3, camera_size=(width, height))
            ones, manys, same = [], [], True
            for k in range(args.repeats):  # by turns, the first of a pair alternating
                one_log, many_log = root / f"{width}-1-{k}.mcap", root / f"{width}-n-{k}.mcap"
                for workers in (1, args.workers) if k % 2 == 0 else (args.workers, 1):
                    took = timed_synth(one_log if workers == 1 else many_log, cfg, workers)
                    (ones if workers == 1 else manys).append(took)
                same &= one_log.read_bytes() == many_log.read_bytes()
            encode, frames = jpeg_alone(one_log, cfg.jpeg_quality)
            gain = float(np.median([a / b for a, b in zip(ones, manys, strict=True)]))
            gains.append(gain if same else 0.0)
            one, many = min(ones), min(manys)
            print(f"three cameras at {width}x{height}, {frames} camera frames:")
            print(f"  synth, 1 process:     {frames / one:8.1f} frames/s (the best of {len(ones)})")
            rate = frames / many
            print(f"  synth, {args.workers} processes:   {rate:8.1f} frames/s (same bytes: {same})")
            print(f"  JPEG encoding alone:  {frames / encode:8.1f} frames/s (the floor)")
            print(f"  1 process / floor:    {encode / one:8.3f}")
            print(
                f"  gain of {args.workers} processes:  {gain:8.2f}x, median of {len(ones)} pairs "
                f"(required >= {REQUIRED})"
            )
        print(f"one process at 320x180, {args.against}'s renderer against this tree's:")
        speedup = against_revision(args.against, args.pairs, root)
    finally:
        shutil.rmtree(root, ignore_errors=True)
    met = [  # every size reported, whether or not one before it met its bar
        report_figure(
            f"synth, {args.workers} processes / 1 at {w}x{h} (median of pairs)",
            g,
            "synth in one process",
            at_least=REQUIRED,
        )
        for (w, h), g in zip(SIZES, gains, strict=True)
    ]
    if speedup is not None:
        met.append(
            report_figure(
                f"synth at 320x180, one process / {args.against}'s (median of pairs)",
                speedup,
                f"{args.against}'s synth, same drive, by turns",
                at_least=AGAINST_REQUIRED,
            )
        )
    return 0 if all(met) else 1


if __name__ == "__main__":
    sys.exit(main())
