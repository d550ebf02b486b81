"""LeRobot export throughput against the video encode alone, in the same run, on the same data.

The dataset: a synthetic drive ingested at 320x180, three cameras, routes and balance run.
`drivelog export --format lerobot` reads every frame's JPEGs, decodes them, encodes one MP4
per camera and writes the rows, stats and metadata. The baseline does only the part it cannot
avoid: encode the same frames (decoded already, in memory) with the same encoder and settings,
camera after camera. Prints both rates and their ratio (the bar: 0.5).

    python benchmarks/bench_lerobot.py [--minutes M]
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from table import report_figure

from drivelog import open_dataset
from drivelog.config import LeRobotConfig, SynthConfig
from drivelog.dataset import KEY
from drivelog.lerobot import VideoWriter
from pipelines.balance import run_balance
from pipelines.ingest import IngestConfig, run_ingest
from pipelines.lerobot import run_export_lerobot
from pipelines.routes import run_routes
from pipelines.synth import run_synth

REQUIRED = 0.5


def encode_alone(root: Path, frames: dict[str, list[np.ndarray]], crf: int) -> tuple[float, float]:
    """Seconds to encode every camera's frames as export does (one episode per camera), and
    the CPU seconds it took (the encoder's own threads included)."""
    start, cpu = time.perf_counter(), time.process_time()
    for camera, images in frames.items():
        height, width = images[0].shape[:2]
        writer = VideoWriter(root, f"bare.{camera}", 15, (width, height), crf)
        writer.start_episode()
        for rgb in images:
            writer.add(rgb)
        writer.end_episode()
        writer.close()
    return time.perf_counter() - start, time.process_time() - cpu


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=1.0)
    args = parser.parse_args()
    root = Path(tempfile.mkdtemp(prefix="bench-lerobot-"))
    try:
        cfg = SynthConfig(minutes=args.minutes, seed=5, camera_size=(320, 180))
        synth = run_synth(root / "drive.mcap", "mcap", cfg)
        run_ingest([synth.log], synth.profile, root / "ds", IngestConfig(workers=2))
        run_routes(root / "ds")
        run_balance(root / "ds")
        dataset = open_dataset(root / "ds")
        keys = dataset.frames()[KEY].to_numpy()
        frames = {c: [dataset.image(c, int(e), int(f)) for e, f in keys] for c in dataset.cameras}
        settings = LeRobotConfig()
        # Each twice, alternating, best of two: the machine's other load comes and goes.
        export_s = bare_s = float("inf")
        bare_cpu = 0.0
        for attempt in range(2):
            start = time.perf_counter()
            info = run_export_lerobot([root / "ds"], root / f"lerobot{attempt}", cfg=settings)
            export_s = min(export_s, time.perf_counter() - start)
            wall, cpu = encode_alone(root / f"bare{attempt}", frames, settings.crf)
            if wall < bare_s:
                bare_s, bare_cpu = wall, cpu
    finally:
        shutil.rmtree(root, ignore_errors=True)
    n = info["total_frames"]
    ratio = bare_s / export_s
    codec = info["drivelog"]["video_codec"]
    print(f"dataset: {n} frames, {len(frames)} cameras at 320x180, {codec}")
    print(f"export --format lerobot: {n / export_s:7.1f} frames/s ({export_s:.1f} s)")
    print(f"video encode alone:      {n / bare_s:7.1f} frames/s ({bare_s:.1f} s)")
    # Why cameras encoded in parallel processes gain nothing here: the encoder's own threads
    # already keep every core busy (docs/lerobot.md).
    print(f"the encoder's cores: {bare_cpu / bare_s:.2f} of {os.cpu_count()} (CPU s / wall s)")
    print(f"ratio export / encode alone: {ratio:.2f} (required: {REQUIRED})")
    met = report_figure(
        "LeRobot export / video encode alone",
        ratio,
        "encoding the same frames, same encoder",
        at_least=REQUIRED,
    )
    return 0 if met else 1


if __name__ == "__main__":
    sys.exit(main())
