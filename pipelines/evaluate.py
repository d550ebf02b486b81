"""`drivelog evaluate RUN... --shards SHARDS`: open-loop metrics of trained runs on a split.

Each run's final model predicts every row of the split, in order and unweighted; the metrics
(`drivelog.evaluate`) are computed against the expert, and so are those of the constant predictor
(the training split's weighted mean, what a model that learnt nothing would say). Each run gets
RUN/eval/SPLIT.json (the metrics) and RUN/eval/SPLIT-predictions.parquet (per frame: expert,
prediction and slope, for `drivelog view RUN`).
"""

from __future__ import annotations

import csv as csv_module
import io
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import DataLoader

from drivelog import atomic
from drivelog.dataset import write_parquet
from drivelog.errors import DrivelogError
from drivelog.evaluate import EVAL_BATCH, constant_predictions, open_loop_metrics, predict
from drivelog.features import cached_features
from drivelog.loader import ShardDataset
from drivelog.model import SIGNALS, DrivingPolicy
from drivelog.progress import Progress
from drivelog.records import files_hash
from drivelog.runs import evaluation_files, final_model
from drivelog.shards import MANIFEST, ShardManifest, read_manifest
from drivelog.storage import StoragePath
from drivelog.train import model_from_checkpoint, target_stats
from pipelines.config import BASELINE

#: The columns of `evaluate --csv`: one row per run and subset (`rows`).
CSV_COLUMNS = (
    "run",
    "subset",
    "frames",
    *(f"{signal}_{kind}" for signal in (*SIGNALS, "combined") for kind in ("mae", "balanced_mae")),
)


def is_rows_csv(path: Path) -> bool:
    """Whether a file is a CSV that `evaluate --csv` wrote: its header is ours."""
    with path.open("rb") as f:
        first = f.readline(4096)
    return first.decode("utf-8", "replace").strip() == ",".join(CSV_COLUMNS)


@atomic.writes_to("csv", "evaluate", folder=False, inputs=("runs", "shards"))
def run_evaluate(
    runs: list[Path],
    shards: StoragePath,
    split: str = "test",
    workers: int = 2,
    progress: Progress | None = None,
    *,
    unweighted: bool = False,
    csv: Path | None = None,
) -> dict[str, Any]:
    """Metrics per run (keyed by the run's path as given) and for the constant predictor.

    unweighted: evaluate a split whose datasets were never balanced (its balanced MAE is then
        its MAE, and the metrics say `"weights": "unweighted"`).
    csv: also write the rows (`rows`) there; a file there already is replaced only if it is
        such a CSV (checked before any work).

    Raises:
        DrivelogError: a run without a final model, shards without the split or an empty one,
            a split without balance weights (unless `unweighted`), a run that another drivelog
            process is writing (training it, evaluating it).
    """
    if csv is not None:
        atomic.refuse_unless_own(
            csv, "a CSV that drivelog evaluate wrote (its header)", is_rows_csv
        )
    manifest = read_manifest(shards)
    if manifest.rows(split) == 0:
        have = [s for s, v in manifest.splits.items() if v.rows]
        raise DrivelogError(f"{shards}: no rows in split '{split}'; it has {', '.join(have)}")
    unbalanced = manifest.data["filled_defaults"]["test" if split == "test" else "train"]["weight"]
    if unbalanced and not unweighted:
        raise DrivelogError(
            f"{shards}: {unbalanced} frames of the datasets of split '{split}' have no balance "
            "weight (never through drivelog balance), so its balanced MAE would be its MAE; "
            "balance them and export again, or pass --unweighted"
        )
    finals = {str(run): final_model(run) for run in runs}
    with ExitStack() as held:  # each run's eval/ is written by this process alone
        for run in {run.resolve(): run for run in runs}.values():
            held.enter_context(atomic.sole_writer(run, "evaluate"))
        models = {name: model_from_checkpoint(path) for name, path in finals.items()}
        weights = "unweighted" if unbalanced else "balance"
        results = _evaluate(models, shards, manifest, split, weights, workers, progress)
    if csv is not None:
        _write_rows(csv, rows(results))
    return results


def _write_rows(path: Path, flat: list[dict[str, Any]]) -> None:
    text = io.StringIO()
    writer = csv_module.DictWriter(text, fieldnames=CSV_COLUMNS)
    writer.writeheader()
    writer.writerows(flat)
    atomic.write_text(path, text.getvalue())


def _evaluate(
    models: dict[str, DrivingPolicy],
    shards: StoragePath,
    manifest: ShardManifest,
    split: str,
    weights: str,
    workers: int,
    progress: Progress | None,
) -> dict[str, Any]:
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    results: dict[str, Any] = {}
    table = None
    stats = target_stats(ShardDataset(shards, "train", cameras=[]))
    # `combined`'s units: each signal's weighted std over the whole training split, the same
    # for every run (SV25's own quarter would give it other units) and the constant predictor.
    scale = {signal: std for signal, (_, std) in stats.items()}
    common = {"split": split, "weights": weights, "scale": scale}
    identity = {"path": str(shards.resolve()), "sha256": files_hash([shards / MANIFEST])}
    for name, policy in models.items():
        # The run's encoder, whatever trained it: where a cache of its very weights is there,
        # its features are those the images would give.
        features, _ = cached_features(shards, policy, True)
        data = ShardDataset(
            shards,
            split,
            cameras=list(policy.cfg.cameras),
            weighted=False,
            shuffle=False,
            batch_size=EVAL_BATCH,
            flow=policy.cfg.flow,
            features=features,
        )
        workers_used = min(workers, len(data.shards))
        if progress is not None:
            label = f"evaluate {name}" + (" from cached features" if features else "")
            progress.start(label, manifest.rows(split))
        batches = DataLoader(data, batch_size=None, num_workers=workers_used)
        table = predict(policy.to(device), _counted(batches, progress), device)
        if progress is not None:
            progress.finish()
        metrics = {"run": name, **common, "shards": identity, **open_loop_metrics(table, scale)}
        json_path, predictions_path = evaluation_files(Path(name), split)
        write_parquet(predictions_path, table)
        atomic.write_json(json_path, metrics)
        results[name] = metrics
    assert table is not None
    means = {s: mean for s, (mean, _) in stats.items()}
    results[BASELINE] = {
        "run": BASELINE,
        **common,
        "mean": means,
        **open_loop_metrics(constant_predictions(table, means), scale),
    }
    return results


def _counted(batches: Any, progress: Progress | None) -> Any:
    done = 0
    for batch in batches:
        done += len(batch["frame"])
        if progress is not None:
            progress.update(done)
        yield batch


def rows(results: dict[str, Any]) -> list[dict[str, Any]]:
    """The results as flat rows: per run, all frames, each command, lane following."""
    out = []
    for name, metrics in results.items():
        subsets = {
            "all": metrics,
            **metrics["commands"],
            "lane_following": metrics["lane_following"],
        }
        for subset, values in subsets.items():
            row: dict[str, Any] = {"run": name, "subset": subset, "frames": values["frames"]}
            for signal in (*SIGNALS, "combined"):
                row[f"{signal}_mae"] = values[signal]["mae"]
                row[f"{signal}_balanced_mae"] = values[signal]["balanced_mae"]
            out.append(row)
    return out
