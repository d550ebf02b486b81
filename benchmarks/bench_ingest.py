"""Ingest throughput against the bare transcoding loop, in the same run, on the same log.

The log: a synthetic drive with 1280x720 camera JPEGs. Ingest stores them at 320x180. The
baseline does only the image work ingest cannot avoid: decode, resize and encode the same images
(with the same reduced-size decoding), with the same number of worker processes, from bytes
already in memory. Both include starting their process pool. Each repeat runs both, one after
the other; the figure is the median of the repeats' ratios (the bar: 0.9), so that one run
disturbed by the machine's other load neither fails nor passes it. Prints each repeat's rates,
the median, and the gain of reduced-size JPEG decoding over full decoding.

    python benchmarks/bench_ingest.py [--minutes M] [--workers N] [--repeats R]
"""

from __future__ import annotations

import argparse
import multiprocessing
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from table import report_figure

from drivelog.config import SynthConfig
from drivelog.images import Transcoder
from drivelog.logs import open_log
from drivelog.synth.log import CAMERA_TOPICS
from pipelines.ingest import WORKER_PRELOAD, IngestConfig, _worker_init, run_ingest
from pipelines.synth import run_synth

TARGET = Transcoder(320, 180, 90)
FULL = Transcoder(320, 180, 90, reduced_decoding=False)
REQUIRED = 0.9


def _transcode(data: bytes) -> int:
    return len(TARGET.compressed(data))


def bare_loop(images: list[bytes], workers: int) -> float:
    """Seconds to transcode every image with `workers` processes (pool start included)."""
    start = time.perf_counter()
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(WORKER_PRELOAD)  # the same server as ingest's
    with context.Pool(workers, initializer=_worker_init) as pool:
        for _ in pool.imap_unordered(_transcode, images, chunksize=16):
            pass
    return time.perf_counter() - start


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=0.75)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    root = Path(tempfile.mkdtemp(prefix="bench-ingest-"))
    try:
        cfg = SynthConfig(minutes=args.minutes, seed=5, camera_size=(1280, 720))
        synth = run_synth(root / "hd.mcap", "mcap", cfg)
        with open_log(synth.log) as log:
            images = [bytes(m.message.data) for m in log.messages(list(CAMERA_TOPICS.values()))]
        fronts = len(images) // 3

        # Alternating, after one unmeasured run of each (the first starts the process server);
        # the median of the repeats' ratios, as the machine's other load comes and goes.
        rates: list[tuple[float, float]] = []
        for attempt in range(args.repeats + 1):
            shutil.rmtree(root / "ds", ignore_errors=True)
            start = time.perf_counter()
            record = run_ingest(
                [synth.log], synth.profile, root / "ds", IngestConfig(workers=args.workers)
            )
            ingest_s = time.perf_counter() - start
            bare_s = bare_loop(images, args.workers)
            frames = record["counts"]["front_frames"]
            if attempt:
                rates.append((frames / ingest_s, fronts / bare_s))

        sample = images[: min(len(images), 150)]
        t0 = time.perf_counter()
        for data in sample:
            FULL.compressed(data)
        full_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        for data in sample:
            TARGET.compressed(data)
        reduced_s = time.perf_counter() - t0
    finally:
        shutil.rmtree(root, ignore_errors=True)

    print(f"log: {frames} front frames, {len(images)} images of 1280x720 -> 320x180")
    for k, (ingest_fps, bare_fps) in enumerate(rates, 1):
        print(
            f"repeat {k}: ingest {ingest_fps:6.1f} frames/s, bare loop {bare_fps:6.1f} frames/s "
            f"({args.workers} workers): {ingest_fps / bare_fps:.2f}"
        )
    ratio = float(np.median([i / b for i, b in rates]))
    print(f"ratio ingest / bare loop, median of {len(rates)}: {ratio:.2f} (required: {REQUIRED})")
    print(
        f"reduced-size decoding: {len(sample) / reduced_s:.0f} images/s against "
        f"{len(sample) / full_s:.0f} full decoding: {full_s / reduced_s:.1f}x faster"
    )
    met = report_figure(
        "ingest / bare transcode loop (median of repeats)",
        ratio,
        "decode-resize-encode of the same JPEGs, same workers",
        at_least=REQUIRED,
    )
    return 0 if met else 1


if __name__ == "__main__":
    sys.exit(main())
