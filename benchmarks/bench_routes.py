"""Route annotation against synthetic ground truth: turns and per-frame commands.

For each seed, a 20-minute synthetic drive is ingested and annotated, and the turn events and
commands are compared with the drive's truth: precision and recall of turns, directions, frame
agreement, straight crossings taken for turns. Variants: GNSS with 3 m noise; a 10 s GNSS outage
inside each turn (and a few fixes 50 m off); dead reckoning instead of GNSS. Prints one line per
run and exits non-zero below the bars (precision and recall 0.97, no wrong direction, frame
agreement 0.95, no crossing taken for a turn).

    python benchmarks/bench_routes.py [--minutes M] [--seeds 1 2 3]
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
from table import report_figure

from drivelog.config import SynthConfig
from drivelog.dataset import FRAMES, RECORD, open_dataset, read_parquet, write_parquet
from drivelog.synth.truth import RouteScore, score_routes
from pipelines.ingest import IngestConfig, run_ingest
from pipelines.routes import run_routes
from pipelines.synth import run_synth

VARIANTS = ("gnss", "gnss-noise-3m", "gnss-outage-and-outliers", "dead-reckoning")


def _perturbed_copy(dataset: Path, truth: dict, out: Path, seed: int) -> Path:
    """The dataset's frame table with GNSS gone for 10 s around each turn and 50 m outliers."""
    out.mkdir(parents=True)
    shutil.copy(dataset / RECORD, out / RECORD)
    frames = read_parquet(dataset / FRAMES)
    t = frames["timestamp_ns"].to_numpy()
    for turn in truth["turns"]:
        if not turn["complete"]:  # the drive ends inside it
            continue
        middle = (turn["start_ns"] + turn["end_ns"]) // 2
        gone = np.abs(t - middle) <= 5_000_000_000
        frames.loc[gone, ["lat", "lon"]] = np.nan
    rng = np.random.default_rng(seed)
    outliers = rng.choice(len(frames), size=max(len(frames) // 500, 3), replace=False)
    frames.loc[outliers, "lat"] += 50.0 / 111_320.0  # 50 m north
    write_parquet(out / FRAMES, frames)
    return out


def evaluate(seed: int, minutes: float, variant: str, root: Path) -> RouteScore:
    """Synthesise, ingest, annotate and score one drive."""
    noise = 3.0 if variant == "gnss-noise-3m" else SynthConfig.gnss_noise_m
    cfg = replace(
        SynthConfig(minutes=minutes, seed=seed, camera_size=(32, 18)),
        gnss_noise_m=noise,
    )
    name = f"drive-{seed}-{minutes:g}-{noise:g}"
    log = root / f"{name}.mcap"
    if not log.exists():
        synth = run_synth(log, "mcap", cfg)
        run_ingest([synth.log], synth.profile, root / name, IngestConfig(workers=2))
    truth = json.loads((root / f"{name}.truth.json").read_text())
    dataset = root / name
    if variant == "gnss-outage-and-outliers":
        dataset = _perturbed_copy(dataset, truth, root / f"{name}-perturbed", seed)
    source = "dead-reckoning" if variant == "dead-reckoning" else "gnss"
    record = run_routes(dataset, source)
    frames = open_dataset(dataset).frames()
    return score_routes(frames, record["events"], truth)


def passes(score: RouteScore) -> bool:
    return (
        score.precision >= 0.97
        and score.recall >= 0.97
        and score.wrong_direction == 0
        and score.frame_agreement >= 0.95
        and score.crossings_as_turns == 0
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=20.0)
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    args = parser.parse_args()
    root = Path(tempfile.mkdtemp(prefix="bench-routes-"))
    ok = True
    rows = []
    try:
        for seed in args.seeds:
            for variant in VARIANTS:
                score = evaluate(seed, args.minutes, variant, root)
                ok &= passes(score)
                rows.append({"seed": seed, "variant": variant, **score.__dict__})
                print(f"seed {seed} {variant:26s} {score.line()}", flush=True)
    finally:
        shutil.rmtree(root, ignore_errors=True)
    table = pd.DataFrame(rows)
    print(table.groupby("variant")[["precision", "recall", "frame_agreement"]].min().to_string())
    worst = table.groupby("variant")[["precision", "recall", "frame_agreement"]].min()
    ok &= report_figure(
        "routes: worst turn precision",
        float(worst["precision"].min()),
        "the drives' ground truth",
        at_least=0.97,
    )
    ok &= report_figure(
        "routes: worst turn recall",
        float(worst["recall"].min()),
        "the drives' ground truth",
        at_least=0.97,
    )
    ok &= report_figure(
        "routes: worst frame agreement",
        float(worst["frame_agreement"].min()),
        "the drives' ground truth",
        at_least=0.95,
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
