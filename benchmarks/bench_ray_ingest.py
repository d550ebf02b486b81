"""Ingest on Ray: 4 synthetic logs with 1 and with 2 Ray workers, in the same run.

The 4 logs are copies of one synthetic drive with 640x360 cameras (simulating is slower than
ingesting). One local Ray instance of 2 CPUs serves both; a first ingest warms its workers
(each imports drivelog once). Then 1 and 2 workers alternate, best of two each, since the
machine's other load comes and goes. Prints both rates and the speed-up (the bar: 1.5 on 2 cores).

    python benchmarks/bench_ray_ingest.py [--minutes M] [--logs N]
"""

from __future__ import annotations

import argparse
import logging
import shutil
import sys
import tempfile
import time
from pathlib import Path

import ray
from table import report_figure

from drivelog.config import SynthConfig
from pipelines.ingest import IngestConfig, run_ingest
from pipelines.synth import run_synth

REQUIRED = 1.5


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=1.0)
    parser.add_argument("--logs", type=int, default=4)
    args = parser.parse_args()
    root = Path(tempfile.mkdtemp(prefix="bench-ray-"))
    try:
        drive = run_synth(
            root / "drive.mcap",
            "mcap",
            SynthConfig(minutes=args.minutes, seed=3, camera_size=(640, 360)),
        )
        paths = [root / f"drive{i}.mcap" for i in range(args.logs)]
        for path in paths:
            shutil.copyfile(drive.log, path)
        profile = drive.profile
        ray.init(num_cpus=2, include_dashboard=False, logging_level=logging.WARNING)

        def ingest(workers: int, name: str) -> tuple[float, int]:
            start = time.perf_counter()
            cfg = IngestConfig(workers=workers, executor="ray")
            record = run_ingest(paths, profile, root / name, cfg)
            return time.perf_counter() - start, int(record["counts"]["front_frames"])

        ingest(2, "warm-up")
        seconds = {1: float("inf"), 2: float("inf")}
        for attempt in range(2):
            for workers in (1, 2):
                s, frames = ingest(workers, f"ds-{workers}-{attempt}")
                seconds[workers] = min(seconds[workers], s)
    finally:
        ray.shutdown()
        shutil.rmtree(root, ignore_errors=True)

    speed_up = seconds[1] / seconds[2]
    print(f"{args.logs} logs, {frames} front frames, 3 cameras of 640x360")
    for workers, s in seconds.items():
        print(f"ray, {workers} worker(s): {frames / s:7.1f} frames/s ({s:.1f} s)")
    print(f"speed-up 2 / 1 workers: {speed_up:.2f} (required: {REQUIRED})")
    met = report_figure(
        "Ray ingest, 2 workers / 1", speed_up, "the same ingest on 1 Ray worker", at_least=REQUIRED
    )
    return 0 if met else 1


if __name__ == "__main__":
    sys.exit(main())
