"""`drivelog experiment PLAN.toml --out DIR`: the paper's study as one resumable pipeline.

A plan names the data (datasets, or synthetic drives to make), the training budget and the
seeds of the data-quantity trend. The pipeline exports the shards once (with the previous front
frames, for MVF), pretrains perception once, trains every variant of the paper's Section V
(SV, MV, MVF, SV75, SV50, SV25, SVE2E, SVE2EFT, SVE2EPT), evaluates each on the test split with
`drivelog evaluate`'s own code, and writes Table 1 (open loop), Table 2 (parameters per group),
the data-quantity trend (balanced MAE against data fraction, mean and spread over seeds) and a
Markdown report. A finished run is never trained again: an interrupted plan continues with the
variants it has not finished.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from drivelog import atomic
from drivelog.config import MODELS, ExportConfig, SynthConfig, TrainConfig
from drivelog.errors import DrivelogError
from drivelog.model import GROUPS, SIGNALS, DrivingPolicy, ModelConfig
from drivelog.records import read_toml
from drivelog.settings import POSITIVE, build, number
from drivelog.shards import is_shards
from pipelines.balance import run_balance
from pipelines.config import BASELINE, PretrainConfig
from pipelines.evaluate import run_evaluate
from pipelines.export import run_export
from pipelines.ingest import IngestConfig, run_ingest
from pipelines.pretrain import run_pretrain
from pipelines.routes import run_routes
from pipelines.synth import run_synth
from pipelines.train import RUN_RECORD, run_train

#: The paper's variants: the TrainConfig fields each sets, and what its perception starts from.
VARIANTS: dict[str, dict[str, Any]] = {
    "SV": {"model": "sv"},
    "MV": {"model": "mv"},
    "MVF": {"model": "mvf"},
    "SV75": {"model": "sv", "data_fraction": 0.75},
    "SV50": {"model": "sv", "data_fraction": 0.5},
    "SV25": {"model": "sv", "data_fraction": 0.25},
    "SVE2E": {"model": "sv", "e2e": True, "perception": "random"},
    "SVE2EFT": {"model": "sv", "e2e": True, "perception": "SV"},
    "SVE2EPT": {"model": "sv", "e2e": True},
}
TREND = {"SV": 1.0, "SV75": 0.75, "SV50": 0.5, "SV25": 0.25}


@dataclass(frozen=True)
class SynthData:
    """[data.synth]: synthetic drives that the plan makes instead of naming datasets."""

    train_seeds: tuple[int, ...] = (0, 2, 3)
    test_seed: int = 1  # another town than the training drives'
    minutes: float = number(1.5, POSITIVE)  # each training drive
    test_minutes: float = number(1.0, POSITIVE)
    camera_size: tuple[int, ...] = (160, 90)  # width, height


@dataclass(frozen=True)
class Data:
    """[data]: ingested, annotated and balanced datasets (or [data.synth])."""

    train: tuple[str, ...] = ()
    test: tuple[str, ...] = ()
    synth: SynthData | None = None


@dataclass(frozen=True)
class Training:
    """[training]: the budget of every variant."""

    steps: int = number(200_000, POSITIVE)
    batch_size: int = number(256, POSITIVE)
    width: float = number(1.0, POSITIVE)
    pretrain_steps: int = number(5000, POSITIVE)
    fine_tune_steps: int = number(50_000, POSITIVE)  # SVE2EFT's end-to-end stage


@dataclass(frozen=True)
class Trend:
    """[trend]: the seeds that SV, SV75, SV50 and SV25 are trained with."""

    seeds: tuple[int, ...] = (0, 1, 2)


@dataclass(frozen=True)
class Plan:
    """A plan file, checked: its fields are the file's tables and keys."""

    data: Data = field(default_factory=Data)
    training: Training = field(default_factory=Training)
    trend: Trend = field(default_factory=Trend)
    variants: tuple[str, ...] = tuple(VARIANTS)


def load_plan(path: Path) -> Plan:
    """Read a plan; one clear error for a missing file, bad TOML, or an unknown key/variant."""
    plan: Plan = build(Plan, read_toml(path, "plan"), "", path)
    for name in plan.variants:
        if name not in VARIANTS:
            raise DrivelogError(f"{path}: unknown variant {name}; known: {', '.join(VARIANTS)}")
    if "SVE2EFT" in plan.variants and "SV" not in plan.variants:
        raise DrivelogError(f"{path}: SVE2EFT fine-tunes SV: add SV to the variants")
    if plan.data.synth is None and (not plan.data.train or not plan.data.test):
        raise DrivelogError(f"{path}: [data] needs train and test datasets (or [data.synth])")
    if plan.data.synth is not None and len(plan.data.synth.camera_size) != 2:
        raise DrivelogError(f"{path}: data.synth.camera_size must be [width, height]")
    if not plan.trend.seeds:
        raise DrivelogError(f"{path}: [trend] seeds is empty")
    return plan


def _synth_data(spec: SynthData, out: Path, echo: Callable[[str], None]) -> tuple[Path, Path]:
    """Make the plan's synthetic training and test datasets (once)."""
    width, height = spec.camera_size
    base = SynthConfig(minutes=spec.minutes, camera_width=width, camera_height=height, labels=True)
    folders = {}
    for name, seeds, minutes in (
        ("train", spec.train_seeds, spec.minutes),
        ("test", (spec.test_seed,), spec.test_minutes),
    ):
        dataset = out / "data" / name
        folders[name] = dataset
        if (dataset / "balance.json").is_file():
            continue
        logs, profile = [], None
        for seed in seeds:
            made = run_synth(
                out / "data" / f"{name}-{seed}.mcap",
                "mcap",
                replace(base, minutes=minutes, seed=int(seed)),
                force=True,
            )
            logs.append(made.log)
            profile = made.profile
        assert profile is not None
        run_ingest(logs, profile, dataset, IngestConfig())
        run_routes(dataset)
        run_balance(dataset)
        echo(f"data: {dataset}")
    return folders["train"], folders["test"]


def _runs(plan: Plan) -> list[tuple[str, int]]:
    """(variant, seed) of every run: the trend's variants once per seed, the others once."""
    out = []
    for name in plan.variants:
        seeds = plan.trend.seeds if name in TREND else plan.trend.seeds[:1]
        out += [(name, seed) for seed in seeds]
    return out


def run_name(variant: str, seed: int) -> str:
    return f"{variant}-seed{seed}"


def _train_variant(
    plan: Plan, out: Path, shards: Path, weights: Path, variant: str, seed: int
) -> Path:
    spec = dict(VARIANTS[variant])
    perception = spec.pop("perception", "pretrained")
    run = out / "runs" / run_name(variant, seed)
    steps = plan.training.fine_tune_steps if perception == "SV" else plan.training.steps
    cfg = TrainConfig(
        **spec,
        steps=steps,
        batch_size=plan.training.batch_size,
        width=plan.training.width,
        seed=seed,
        val_every=max(steps // 2, 1),
        checkpoint_every=max(steps // 4, 1),
        log_every=max(steps // 10, 1),
    )
    resume = (run / RUN_RECORD).is_file()
    run_train(
        shards,
        run,
        cfg,
        resume=resume,
        perception_weights=weights if perception == "pretrained" else None,
        init_run=out / "runs" / run_name("SV", seed) if perception == "SV" else None,
        echo=lambda line: None,
    )
    return run


def parameter_table(width: float = 1.0) -> dict[str, dict[str, int]]:
    """Table 2: parameters per group for each model (all groups, as the paper counts them)."""
    return {
        kind.upper(): DrivingPolicy(ModelConfig(kind=kind, width=width)).parameter_counts()
        for kind in MODELS
    }


def _trend(metrics: dict[str, Any], plan: Plan) -> dict[str, Any]:
    """Balanced MAE against data fraction: per fraction, the values over seeds, mean and std."""
    out: dict[str, Any] = {}
    for variant, fraction in TREND.items():
        if variant not in plan.variants:
            continue
        row: dict[str, Any] = {"fraction": fraction}
        for signal in SIGNALS:
            values = [
                metrics[run_name(variant, s)][signal]["balanced_mae"] for s in plan.trend.seeds
            ]
            row[signal] = {
                "values": values,
                "mean": float(np.mean(values)),
                "std": float(np.std(values)),
            }
        out[variant] = row
    return out


def _plot_trend(trend: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
    rows = sorted(trend.values(), key=lambda r: r["fraction"])
    x = [100 * r["fraction"] for r in rows]
    for ax, signal in zip(axes, SIGNALS, strict=True):
        mean = np.array([r[signal]["mean"] for r in rows])
        std = np.array([r[signal]["std"] for r in rows])
        ax.errorbar(x, mean, yerr=std, marker="o", capsize=4)
        ax.set_xlabel("training data used (%)")
        ax.set_ylabel(f"{signal} balanced MAE")
        ax.set_title(f"{signal}: mean and s.d. over seeds")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    with atomic.atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    plt.close(fig)


def _report(
    plan: Plan,
    plan_path: Path,
    table1: dict[str, Any],
    table2: dict[str, dict[str, int]],
    trend: dict[str, Any],
) -> str:
    def cell(m: dict[str, Any], signal: str) -> str:
        values = (m[signal]["mae"], m[signal]["balanced_mae"])
        return " | ".join(f"{v:.4f}" if v is not None else "-" for v in values)

    t, seeds = plan.training, plan.trend.seeds
    lines = [
        f"# Experiment report: {plan_path.name}",
        "",
        f"Training: {t.steps} steps, batch {t.batch_size}, width {t.width:g}; perception "
        f"pretrained for {t.pretrain_steps} steps; SVE2EFT fine-tuned for {t.fine_tune_steps} "
        f"steps. Table 1 uses seed {seeds[0]}; the trend all seeds ({', '.join(map(str, seeds))}).",
        "",
        "## Table 1: open loop on the test split",
        "",
        "| model | subset | frames | speed MAE | speed balanced MAE | steering MAE | "
        "steering balanced MAE |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, m in table1.items():
        subsets = {"all": m, **m["commands"], "lane following": m["lane_following"]}
        for subset, values in subsets.items():
            lines.append(
                f"| {name} | {subset} | {values['frames']} | {cell(values, 'speed')} | "
                f"{cell(values, 'steering')} |"
            )
    lines += [
        "",
        "## Table 2: parameters per group",
        "",
        "| model | perception | sensor fusion | control | total |",
        "|---|---|---|---|---|",
    ]
    for model, counts in table2.items():
        cells = " | ".join(f"{counts[g]:,}" for g in (*GROUPS, "total"))
        lines.append(f"| {model} | {cells} |")
    lines += ["", "## Data quantity (Fig. 5a, open loop)", "", "![trend](trend.png)", ""]
    lines += ["| data | speed balanced MAE | steering balanced MAE |", "|---|---|---|"]
    for row in sorted(trend.values(), key=lambda r: -r["fraction"]):
        cells = " | ".join(f"{row[s]['mean']:.4f} ± {row[s]['std']:.4f}" for s in SIGNALS)
        lines.append(f"| {100 * row['fraction']:.0f} % | {cells} |")
    if "SV" in table1 and "SVE2E" in table1:
        sv, e2e = (table1[n]["steering"]["balanced_mae"] for n in ("SV", "SVE2E"))
        verdict = "beats" if sv < e2e else "does not beat"
        lines += [
            "",
            "## SV against SVE2E",
            "",
            f"SV (pretrained, frozen perception) {verdict} SVE2E (random initialisation, end "
            f"to end) on steering balanced MAE: {sv:.4f} against {e2e:.4f} "
            f"({100 * (e2e - sv) / e2e:+.1f} % of SVE2E's).",
        ]
    return "\n".join(lines) + "\n"


def run_experiment(
    plan_path: Path, out: Path, echo: Callable[[str], None] | None = None
) -> dict[str, Any]:
    """Run a plan into OUT (resumable); return Table 1, Table 2 and the trend."""
    echo = echo or (lambda line: print(line, file=sys.stderr, flush=True))
    plan = load_plan(plan_path)
    out.mkdir(parents=True, exist_ok=True)
    if plan.data.synth is not None:
        made = _synth_data(plan.data.synth, out, echo)
        train, test = [made[0]], [made[1]]
    else:
        train, test = [Path(p) for p in plan.data.train], [Path(p) for p in plan.data.test]
    shards = out / "shards"
    if not is_shards(shards):
        run_export(train, shards, test=test, cfg=ExportConfig(flow=True))
    echo(f"shards: {shards}")
    weights = out / "perception.safetensors"
    if not weights.is_file():
        run_pretrain(
            train,
            weights,
            PretrainConfig(steps=plan.training.pretrain_steps, width=plan.training.width),
            echo=lambda line: None,
        )
    echo(f"perception: {weights}")
    runs = {}
    planned = _runs(plan)
    for k, (variant, seed) in enumerate(planned, start=1):
        runs[run_name(variant, seed)] = _train_variant(plan, out, shards, weights, variant, seed)
        echo(f"[{k}/{len(planned)}] trained {run_name(variant, seed)}")
    results = run_evaluate(list(runs.values()), shards, "test")
    metrics = {name: results[str(path)] for name, path in runs.items()}
    table1 = {v: metrics[run_name(v, plan.trend.seeds[0])] for v in plan.variants}
    table1["constant"] = results[BASELINE]
    table2 = parameter_table(plan.training.width)
    trend = _trend(metrics, plan)
    atomic.write_json(out / "table1.json", table1)
    atomic.write_json(out / "table2.json", {"width": plan.training.width, "models": table2})
    atomic.write_json(out / "trend.json", trend)
    if trend:
        _plot_trend(trend, out / "trend.png")
    atomic.write_text(out / "report.md", _report(plan, plan_path, table1, table2, trend))
    echo(f"report: {out / 'report.md'}")
    return {"table1": table1, "table2": table2, "trend": trend, "runs": metrics}
