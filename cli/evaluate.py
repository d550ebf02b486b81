"""`drivelog evaluate RUN... --shards SHARDS`: MAE and balanced MAE, runs side by side."""

from __future__ import annotations

import argparse
import json
from typing import Any

from cli.argtypes import ANYWHERE, OutputPath, number
from drivelog.progress import Progress
from drivelog.settings import WORKERS
from pipelines.config import BASELINE


def register(commands: Any) -> None:
    parser = commands.add_parser(
        "evaluate",
        help="open-loop MAE and balanced MAE of trained runs on a held-out split",
        description="Predict every row of a split of SHARDS (default test) with each run's final "
        "model and report, as in the paper's Table 1 (Open Loop), the MAE and the balanced MAE "
        "(weighted by the split's own balance weights) of speed and steering, for all frames, "
        "per route command and for lane following only; with the constant predictor (the "
        "training mean) beside them. Writes RUN/eval/SPLIT.json and SPLIT-predictions.parquet. "
        "See docs/evaluate.md.",
    )
    parser.add_argument(
        "runs",
        nargs="+",
        type=OutputPath("folder", in_place=True),
        metavar="RUN",
        help="finished drivelog train runs",
    )
    parser.add_argument(
        "--shards",
        type=ANYWHERE,
        required=True,
        metavar="SHARDS",
        help="the shards (folder or URL)",
    )
    parser.add_argument("--split", default="test", help="test (default), val or train")
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    parser.add_argument(
        "--csv", type=OutputPath("file"), metavar="FILE", help="also write the rows as CSV"
    )
    parser.add_argument(
        "--workers", type=number(int, WORKERS), default=2, help="loader workers (default 2)"
    )
    parser.add_argument(
        "--unweighted",
        action="store_true",
        help="evaluate a split whose datasets were never balanced (balanced MAE = MAE)",
    )
    parser.set_defaults(run=run)


def format_table(results: dict[str, Any]) -> str:
    """Runs side by side: one line per run and subset."""
    from pipelines.evaluate import rows

    names = {name: name if name != BASELINE else "constant (train mean)" for name in results}
    width = max(len(name) for name in names.values()) + 2
    head = (
        f"{'run':{width}s}{'subset':16s}{'frames':>7s}  {'speed MAE':>10s} {'balanced':>9s}  "
        f"{'steer MAE':>10s} {'balanced':>9s}  {'MAE':>7s} {'Bal-MAE':>8s}"
    )
    lines = [head, "-" * len(head)]

    def number(value: float | None, width: int) -> str:
        return f"{value:{width}.4f}" if value is not None else f"{'-':>{width}s}"

    for row in rows(results):
        name = names[row["run"]]
        lines.append(
            f"{name:{width}s}{row['subset']:16s}{row['frames']:7d}  "
            f"{number(row['speed_mae'], 10)} {number(row['speed_balanced_mae'], 9)}  "
            f"{number(row['steering_mae'], 10)} {number(row['steering_balanced_mae'], 9)}  "
            f"{number(row['combined_mae'], 7)} {number(row['combined_balanced_mae'], 8)}"
        )
    first = next(iter(results.values()))
    scale = ", ".join(f"{s} {v:.4g}" for s, v in first["scale"].items())
    lines.append(f"MAE, Bal-MAE: both signals in units of the training split's std ({scale})")
    if first["weights"] == "unweighted":
        lines.append(
            "unweighted: the split has no balance weights, so each balanced MAE is its MAE"
        )
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from pipelines.evaluate import run_evaluate

    results = run_evaluate(
        args.runs,
        args.shards,
        args.split,
        args.workers,
        Progress(),
        unweighted=args.unweighted,
        csv=args.csv,
    )
    if args.json:
        runs = [str(r) for r in args.runs]
        # One run: its metrics at the top level; several: keyed by run. The baseline beside.
        body = results[runs[0]] if len(runs) == 1 else {r: results[r] for r in runs}
        print(json.dumps({**body, BASELINE: results[BASELINE]}, indent=2))
    else:
        print(f"split {args.split} of {args.shards}")
        print(format_table(results))
    return 0
