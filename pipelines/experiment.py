"""`drivelog experiment PLAN.toml --out DIR`: the paper's study as one resumable pipeline.

A plan names the data (datasets, or synthetic drives to make), the training budget and the
seeds of the data-quantity trend. The pipeline exports the shards once (with the previous front
frames, for MVF), pretrains perception once, trains every variant of the paper's Section V
(SV, MV, MVF, SV75, SV50, SV25, SVE2E, SVE2EFT, SVE2EPT), evaluates each on the test split with
`drivelog evaluate`'s own code, drives each closed loop in the test town with `drivelog drive`'s
own code (with a `[drive]` table), and writes Table 1 (open and closed loop), Table 2
(parameters per group), the data-quantity trend (balanced MAE and metres per intervention
against data fraction, mean and spread over seeds) and a Markdown report that sets the paper's
Table 1 beside ours as ratios to SV. With a `[dagger]` table it then runs rounds of learning
from interventions from SV (pipelines/dagger.py). A finished run is never trained or driven
again: an interrupted plan continues with what it has not finished.
"""

from __future__ import annotations

import itertools
import sys
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from drivelog import atomic
from drivelog.config import (
    DRIVE_ATTEMPTS,
    MINUTES,
    MODELS,
    ClosedLoopConfig,
    ExportConfig,
    RouteConfig,
    SynthConfig,
    TrainConfig,
)
from drivelog.dataset import RECORD as DATASET_RECORD
from drivelog.drive.results import m_per_intervention_text, results_table
from drivelog.drive.scores import success_rate
from drivelog.errors import DrivelogError
from drivelog.model import GROUPS, SIGNALS, DrivingPolicy, ModelConfig
from drivelog.records import read_toml
from drivelog.runs import has_record
from drivelog.settings import BATCH, COUNT, IMAGE_SIDE, METRES, SEED, WIDTH, build, number
from drivelog.shards import is_shards, read_manifest, refuse_stale
from drivelog.weights import flow_errors_of, is_current_flow_weights
from pipelines.balance import run_balance
from pipelines.config import BASELINE, BalanceConfig, PretrainConfig
from pipelines.dagger import Dagger, run_dagger
from pipelines.dagger import Inputs as DaggerInputs
from pipelines.dagger import plot as dagger_plot
from pipelines.dagger import report as dagger_report
from pipelines.drive import CORES, run_drive
from pipelines.evaluate import run_evaluate
from pipelines.export import run_export
from pipelines.features import run_features
from pipelines.figures import save_png
from pipelines.ingest import IngestConfig, run_ingest
from pipelines.open_closed import open_closed
from pipelines.open_closed import plot as plot_open_closed
from pipelines.open_closed import report as open_closed_report
from pipelines.paper import TABLE1 as PAPER
from pipelines.paper import closed_loop_figures
from pipelines.pretrain import run_pretrain
from pipelines.pretrain_flow import run_pretrain_flow
from pipelines.routes import run_routes
from pipelines.synth import run_synth
from pipelines.train import run_train

#: What marks a folder as an experiment's (`drivelog experiment` resumes in it).
RECORD = "experiment.json"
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

    train_seeds: tuple[int, ...] = number((0, 2, 3), SEED)
    test_seed: int = number(1, SEED)  # another town than the training drives'
    minutes: float = number(1.5, MINUTES)  # each training drive
    test_minutes: float = number(1.0, MINUTES)
    camera_size: tuple[int, ...] = number((160, 90), IMAGE_SIDE)  # width, height


@dataclass(frozen=True)
class Data:
    """[data]: ingested, annotated and balanced datasets (or [data.synth])."""

    train: tuple[str, ...] = ()
    test: tuple[str, ...] = ()
    synth: SynthData | None = None


@dataclass(frozen=True)
class Training:
    """[training]: the budget of every variant."""

    steps: int = number(200_000, COUNT)
    batch_size: int = number(256, BATCH)
    width: float = number(1.0, WIDTH)
    pretrain_steps: int = number(5000, COUNT)
    # MVF's flow model (drivelog pretrain --flow), at PWC-Net's batch of 8.
    flow_pretrain_steps: int = number(5000, COUNT)
    fine_tune_steps: int = number(50_000, COUNT)  # SVE2EFT's end-to-end stage


@dataclass(frozen=True)
class Trend:
    """[trend]: the seeds that SV, SV75, SV50 and SV25 are trained with."""

    seeds: tuple[int, ...] = number((0, 1, 2), SEED)


@dataclass(frozen=True)
class Drive:
    """[drive]: every run driven closed loop in the test town (`drivelog drive`)."""

    town: int = number(ClosedLoopConfig().town, SEED)
    attempts: int = number(1, DRIVE_ATTEMPTS)  # drives of each route direction
    # Also driven behind the pace car, as in the paper.
    traffic: tuple[str, ...] = ("SV", "MV", "MVF")


@dataclass(frozen=True)
class Routes:
    """[routes]: how annotate-routes commands the synthetic drives' turns."""

    lookahead_m: float = number(RouteConfig().lookahead_m, METRES)  # the command's onset


@dataclass(frozen=True)
class Plan:
    """A plan file, checked: its fields are the file's tables and keys."""

    data: Data = field(default_factory=Data)
    routes: Routes | None = None  # [data.synth] only: a user's datasets are annotated already
    balance: BalanceConfig | None = None  # likewise, for drivelog balance's settings
    training: Training = field(default_factory=Training)
    trend: Trend = field(default_factory=Trend)
    drive: Drive | None = None
    dagger: Dagger | None = None
    variants: tuple[str, ...] = tuple(VARIANTS)

    @property
    def dagger_towns(self) -> tuple[int, ...]:
        """Where the DAgger rounds drive: [dagger] towns, else the synthetic training towns."""
        if self.dagger is None:
            return ()
        if self.dagger.towns or self.data.synth is None:
            return self.dagger.towns
        return self.data.synth.train_seeds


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
    if plan.data.synth is None and (plan.routes is not None or plan.balance is not None):
        raise DrivelogError(
            f"{path}: [routes] and [balance] set how [data.synth]'s drives are annotated and "
            "balanced; datasets named in [data] are used as they are"
        )
    if plan.data.synth is not None and len(plan.data.synth.camera_size) != 2:
        raise DrivelogError(f"{path}: data.synth.camera_size must be [width, height]")
    if not plan.trend.seeds:
        raise DrivelogError(f"{path}: [trend] seeds is empty")
    for name in plan.drive.traffic if plan.drive else ():
        if name not in plan.variants:
            raise DrivelogError(f"{path}: drive.traffic names {name}, which is not a variant")
    if plan.dagger is not None:
        _check_dagger(plan, path)
    return plan


def _check_dagger(plan: Plan, path: Path) -> None:
    """[dagger] builds on SV and on [drive], and never drives where the plan tests."""
    if "SV" not in plan.variants or plan.drive is None:
        raise DrivelogError(f"{path}: [dagger] starts from SV and is scored by [drive]: add both")
    if not plan.dagger_towns:
        raise DrivelogError(f"{path}: [dagger] needs towns (the training drives' towns)")
    tested = {plan.drive.town, *([plan.data.synth.test_seed] if plan.data.synth else [])}
    if tested & set(plan.dagger_towns):
        raise DrivelogError(
            f"{path}: dagger.towns holds town {min(tested & set(plan.dagger_towns))}, where the "
            "plan tests; DAgger drives only in training towns"
        )


def _synth_data(plan: Plan, out: Path, echo: Callable[[str], None]) -> tuple[Path, Path]:
    """Make the plan's synthetic training and test datasets (once), annotated and balanced as
    its [routes] and [balance] say (each stage skips itself when its record matches)."""
    spec = plan.data.synth
    assert spec is not None
    routes = RouteConfig(lookahead_m=(plan.routes or Routes()).lookahead_m)
    width, height = spec.camera_size
    base = SynthConfig(minutes=spec.minutes, camera_width=width, camera_height=height, labels=True)
    folders = {}
    for name, seeds, minutes in (
        ("train", spec.train_seeds, spec.minutes),
        ("test", (spec.test_seed,), spec.test_minutes),
    ):
        dataset = out / "data" / name
        folders[name] = dataset
        if (dataset / DATASET_RECORD).is_file():
            run_routes(dataset, cfg=routes)
            run_balance(dataset, plan.balance)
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
        run_routes(dataset, cfg=routes)
        run_balance(dataset, plan.balance)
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
    plan: Plan, out: Path, shards: Path, weights: Path, variant: str, seed: int, flow: Path | None
) -> Path:
    spec = dict(VARIANTS[variant])
    perception = spec.pop("perception", "pretrained")
    run = out / "runs" / run_name(variant, seed)
    steps = plan.training.fine_tune_steps if perception == "SV" else plan.training.steps
    cfg = _train_config(plan, spec, steps, seed)
    resume = has_record(run)
    run_train(
        shards,
        run,
        cfg,
        resume=resume,
        perception_weights=weights if perception == "pretrained" else None,
        flow_weights=flow if cfg.model == "mvf" else None,
        init_run=out / "runs" / run_name("SV", seed) if perception == "SV" else None,
        echo=lambda line: None,
    )
    return run


def _flow_model(plan: Plan, out: Path, train: list[Path], test: list[Path]) -> Path:
    """MVF's flow model, pretrained once on the training data and scored on the test data's
    true flow (OUT/flow.safetensors; its end-point errors in its metadata)."""
    flow = out / "flow.safetensors"
    if not is_current_flow_weights(flow):
        cfg = PretrainConfig(
            steps=plan.training.flow_pretrain_steps, batch_size=8, width=plan.training.width
        )
        run_pretrain_flow(train, flow, cfg, heldout=test, echo=lambda line: None)
    return flow


def _train_config(plan: Plan, spec: dict[str, Any], steps: int, seed: int) -> TrainConfig:
    return TrainConfig(
        **spec,
        steps=steps,
        batch_size=plan.training.batch_size,
        width=plan.training.width,
        seed=seed,
        val_every=max(steps // 2, 1),
        checkpoint_every=max(steps // 4, 1),
        log_every=max(steps // 10, 1),
    )


def parameter_table(width: float = 1.0) -> dict[str, dict[str, int]]:
    """Table 2: parameters per group for each model (all groups, as the paper counts them)."""
    return {
        kind.upper(): DrivingPolicy(ModelConfig(kind=kind, width=width)).parameter_counts()
        for kind in MODELS
    }


def _trend(metrics: dict[str, Any], closed: dict[str, Any] | None, plan: Plan) -> dict[str, Any]:
    """Balanced MAE (and, driven, metres per intervention on the manoeuvre attempts) against
    data fraction: per fraction, the values over seeds, mean and std."""
    out: dict[str, Any] = {}
    for variant, fraction in TREND.items():
        if variant not in plan.variants:
            continue
        runs = [run_name(variant, s) for s in plan.trend.seeds]
        series = {signal: [metrics[r][signal]["balanced_mae"] for r in runs] for signal in SIGNALS}
        if closed is not None:
            figures = [_figure(closed[r], "m_per_intervention", "manoeuvres") for r in runs]
            series["m_per_intervention"] = [f or 0.0 for f in figures]  # None: drove nowhere
        row: dict[str, Any] = {"fraction": fraction}
        for name, values in series.items():
            row[name] = {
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

    rows = sorted(trend.values(), key=lambda r: r["fraction"])
    panels = [(s, f"{s} balanced MAE") for s in SIGNALS]
    if "m_per_intervention" in rows[0]:
        panels.append(("m_per_intervention", "m per intervention (closed loop)"))
    fig, axes = plt.subplots(1, len(panels), figsize=(4.5 * len(panels), 3.5))
    x = [100 * r["fraction"] for r in rows]
    for ax, (name, label) in zip(axes, panels, strict=True):
        mean = np.array([r[name]["mean"] for r in rows])
        std = np.array([r[name]["std"] for r in rows])
        ax.errorbar(x, mean, yerr=std, marker="o", capsize=4)
        ax.set_xlabel("training data used (%)")
        ax.set_ylabel(label)
        ax.set_title("mean and s.d. over seeds")
        ax.grid(alpha=0.3)
    save_png(fig, path)


def _drive(
    plan: Plan, runs: dict[str, Path], shards: Path, out: Path, echo: Callable[[str], None]
) -> dict[str, Any]:
    """Every run driven closed loop, and the constant predictor: the Table 1 runs (the first
    seed's) of the variants in `drive.traffic` into DIR/drives-traffic, with and without the
    pace car; the others into DIR/drives, without it. The scores per run name."""
    assert plan.drive is not None
    cfg = ClosedLoopConfig(town=plan.drive.town, attempts=plan.drive.attempts)
    traffic = {run_name(v, plan.trend.seeds[0]) for v in plan.drive.traffic}
    followed = [str(path) for name, path in runs.items() if name in traffic]
    static = [str(path) for name, path in runs.items() if name not in traffic]
    scores: dict[str, Any] = {}
    for given, folder, behind in ((static, "drives", False), (followed, "drives-traffic", True)):
        if given:
            with_baseline = [*given, BASELINE] if behind or not followed else given
            behind_cfg = replace(cfg, traffic=behind)
            scores |= run_drive(
                with_baseline, out / folder, behind_cfg, shards=shards, echo=echo, workers=CORES
            )
    return scores


def _report(
    plan: Plan,
    plan_path: Path,
    table1: dict[str, Any],
    table2: dict[str, dict[str, int]],
    trend: dict[str, Any],
    closed: dict[str, Any] | None,
) -> str:
    def cell(m: dict[str, Any], signal: str) -> str:
        return " | ".join(_number(m[signal][kind]) for kind in ("mae", "balanced_mae"))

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
    lines += _open_loop_beside_paper(table1)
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
    if closed is not None:
        assert plan.drive is not None
        lines += _closed_loop_report(plan.drive, closed, trend)
    return "\n".join(lines) + "\n"


def _open_loop_beside_paper(table1: dict[str, Any]) -> list[str]:
    """Table 1's open-loop columns as the paper gives them (one MAE, one balanced MAE per
    model), each variant's ratio to SV beside the paper's."""
    scale = ", ".join(f"{s} {v:.4g}" for s, v in next(iter(table1.values()))["scale"].items())
    lines = [
        "",
        "## Table 1 in the paper's form: open loop",
        "",
        "One MAE and one balanced MAE per model: speed and steering each in units of the "
        f"training split's weighted standard deviation ({scale}), averaged. The paper states "
        "no normalisation, so its absolute figures and ours are not on one scale; the ratios "
        "to SV are.",
        "",
        "| model | MAE | Bal-MAE | the paper's MAE | the paper's Bal-MAE | MAE / SV's: ours, "
        "the paper's | Bal-MAE / SV's: ours, the paper's |",
        "|---|---|---|---|---|---|---|",
    ]
    sv = table1.get("SV", {}).get("combined")
    for name, metrics in table1.items():
        ours = metrics["combined"]
        paper = PAPER[name].open_loop if name in PAPER else None
        cells = [_number(ours["mae"]), _number(ours["balanced_mae"])]
        cells += [_number(paper[0]), _number(paper[1])] if paper else ["-", "-"]
        for k, kind in enumerate(("mae", "balanced_mae")):
            mine = _number(ours[kind] / sv[kind], 2) if sv and ours[kind] and sv[kind] else "-"
            theirs = _number(paper[k] / PAPER["SV"].open_loop[k], 2) if paper else "-"
            cells.append(f"{mine}, {theirs}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines


def _number(value: float | None, digits: int = 4) -> str:
    return f"{value:.{digits}f}" if value is not None else "-"


def _closed_loop_report(drive: Drive, closed: dict[str, Any], trend: dict[str, Any]) -> list[str]:
    """Table 1's closed-loop columns, Fig. 5a and 5b closed loop, the paper's figures beside
    ours as ratios to SV, and which of its findings these drives reproduce."""
    lines = [
        "",
        f"## Table 1: closed loop in the test town (town {drive.town})",
        "",
        f"Every run driven by `drivelog drive` (docs/drive.md): {drive.attempts} attempt(s) of "
        "each route direction, routes A and B; "
        + (f"{', '.join(drive.traffic)} also behind the pace car. " if drive.traffic else "")
        + "Rates with their 95 % intervals. The last table is Fig. 5b, interventions by type.",
        "",
        results_table(closed).rstrip("\n"),
    ]
    if trend and "m_per_intervention" in next(iter(trend.values())):
        lines += ["", "## Data quantity (Fig. 5a, closed loop)", ""]
        lines += ["| data | m per intervention (manoeuvres) | per seed |", "|---|---|---|"]
        for row in sorted(trend.values(), key=lambda r: -r["fraction"]):
            m = row["m_per_intervention"]
            seeds = ", ".join(f"{v:.0f}" for v in m["values"])
            lines.append(
                f"| {100 * row['fraction']:.0f} % | {m['mean']:.0f} ± {m['std']:.0f} | {seeds} |"
            )
    if "SV" in closed:
        lines += _beside_paper(closed)
    lines += ["", "## The paper's findings, closed loop", ""]
    lines += [f"- {finding}" for finding in _findings(closed, trend)]
    return lines


_RATIOS = (
    ("m/int: manoeuvres", "m_per_intervention", "manoeuvres"),
    ("m/int: LF only", "m_per_intervention", "lane_following"),
    ("m/int: traffic follow", "m_per_intervention", "traffic_follow"),
    ("turn left", "success", "left"),
    ("turn right", "success", "right"),
    ("stop: car", "success", "stop_car"),
)


def _figure(score: dict[str, Any], group: str, key: str) -> float | None:
    """One closed-loop figure of drivelog's scores as the paper prints it (m/int, or a rate).
    With no intervention, m/int is the distance itself (the rate had the next metre brought
    one: a lower bound, so that seeds can be averaged and ratios taken)."""
    if group == "success":
        rate: float | None = score["success"][key]["rate"]
        return rate
    if score["distance_m"][key] <= 0:
        return None
    value = score["m_per_intervention"][key]["value"]
    return float(value) if value is not None else float(score["distance_m"][key])


def _beside_paper(closed: dict[str, Any]) -> list[str]:
    def ratio(value: float | None, sv: float | None) -> str:
        return "-" if value is None or not sv else f"{value / sv:.2f}"

    lines = [
        "",
        "## Beside the paper: ratios to SV",
        "",
        "Each cell is the variant's figure over SV's, ours / the paper's (its Table 1). "
        "A run with no intervention counts its distance as its m/int (a lower bound).",
        "",
        "| model | " + " | ".join(label for label, _, _ in _RATIOS) + " |",
        "|---|" + "---|" * len(_RATIOS),
    ]
    paper_sv = closed_loop_figures(PAPER["SV"])
    for name in (n for n in PAPER if n in closed):
        paper = closed_loop_figures(PAPER[name])
        cells = []
        for _, group, key in _RATIOS:
            ours = ratio(_figure(closed[name], group, key), _figure(closed["SV"], group, key))
            theirs = ratio(paper[group][key], paper_sv[group][key])
            cells.append(f"{ours} / {theirs}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines


def _verdict(
    better: dict[str, Any], worse: dict[str, Any], missing: str = "a policy drove no distance"
) -> str:
    """Whether `better`'s figure (m/int, or a success rate) is above `worse`'s: by the 95 %
    intervals, by the point figures only, or not. `missing` says why a figure can be absent."""
    low, high = better["low"], worse["high"]
    if low is None or worse["low"] is None:
        return f"cannot be judged ({missing})"
    if better["value"] is None and worse["value"] is None:
        return "cannot be judged (neither had an intervention)"
    if high is not None and low > high:
        return "reproduced (the 95 % intervals do not overlap)"
    point = better["value"] if better["value"] is not None else np.inf
    other = worse["value"] if worse["value"] is not None else np.inf
    if point > other:
        return "same direction, within noise (the 95 % intervals overlap)"
    return "not reproduced"


def _findings(closed: dict[str, Any], trend: dict[str, Any]) -> list[str]:
    """The paper's three closed-loop findings that the plan's variants can test, each judged."""
    out = []
    if "SV" in closed and "SVE2E" in closed:
        sv, e2e = (closed[n]["m_per_intervention"]["manoeuvres"] for n in ("SV", "SVE2E"))
        out.append(
            "SV ahead of SVE2E (paper: 222 against 30 m/int on manoeuvres): "
            + _verdict(sv, e2e)
            + f"; here {_m(sv)} against {_m(e2e)}."
        )
    if trend and "m_per_intervention" in next(iter(trend.values())):
        rows = sorted(trend.values(), key=lambda r: r["fraction"])
        means = [r["m_per_intervention"]["mean"] for r in rows]
        spread = rows[0]["m_per_intervention"]["std"] + rows[-1]["m_per_intervention"]["std"]
        rising = all(b >= a for a, b in itertools.pairwise(means))
        if means[-1] - means[0] > spread and rising:
            verdict = "reproduced (rising at every step, the ends apart by more than their s.d.)"
        elif means[-1] > means[0]:
            verdict = (
                "same direction, within noise (more data drives farther, but not at every "
                "step or not beyond the s.d.)"
            )
        else:
            verdict = "not reproduced"
        shown = ", ".join(
            f"{100 * r['fraction']:.0f} %: {m:.0f}" for r, m in zip(rows, means, strict=True)
        )
        out.append(
            f"More data drives farther (paper: 44, 67, 154, 222 m/int): {verdict}; here {shown}."
        )
    if "SV" in closed and "MV" in closed:
        turns = {n: _turn_success(closed[n]) for n in ("SV", "MV")}
        out.append(
            "MV takes turns better than SV (paper: SV drives past narrow side roads and cuts "
            "the kerb, MV does not; its success rates, left 70 % and right 86 %, are about "
            "SV's 74 % and 87 %), as the success rate of left and right turns together: "
            + _verdict(turns["MV"], turns["SV"], "a policy reached no turn")
            + f"; here MV {_percent(turns['MV'])} against SV {_percent(turns['SV'])}."
        )
    return out or ["none: the plan lacks the variants that the paper's findings compare"]


def _turn_success(score: dict[str, Any]) -> dict[str, Any]:
    """The success rate of left and right turns together, with its Wilson interval."""
    outcomes = []
    for side in ("left", "right"):
        rate, n = score["success"][side]["rate"], score["success"][side]["n"]
        done = round(rate * n) if n else 0
        outcomes += [True] * done + [False] * (n - done)
    rate = success_rate(outcomes)
    return {**rate, "value": rate["rate"]}


def _percent(value: dict[str, Any]) -> str:
    if value["value"] is None:
        return "- (no turn)"
    return (
        f"{100 * value['value']:.0f} % [{100 * value['low']:.0f}, {100 * value['high']:.0f}] "
        f"(n={value['n']})"
    )


def _m(value: dict[str, Any]) -> str:
    return m_per_intervention_text(value, " m")


@atomic.writes_to("out", "experiment", inputs=("plan_path",))
def run_experiment(
    plan_path: Path, out: Path, echo: Callable[[str], None] | None = None
) -> dict[str, Any]:
    """Run a plan into OUT (resumable); return Table 1 (with each variant's `closed_loop`
    scores when the plan drives), Table 2, the trend and every run's open-loop metrics.

    OUT must be empty or an experiment's (its RECORD): the plan is checked whole before."""
    echo = echo or (lambda line: print(line, file=sys.stderr, flush=True))
    plan = load_plan(plan_path)
    atomic.claim(out, RECORD, "experiment", lambda f: is_shards(f / "shards"))
    if plan.data.synth is not None:
        made = _synth_data(plan, out, echo)
        train, test = [made[0]], [made[1]]
    else:
        train, test = [Path(p) for p in plan.data.train], [Path(p) for p in plan.data.test]
    shards = out / "shards"
    if not is_shards(shards):
        run_export(train, shards, test=test, cfg=ExportConfig(flow=True))
    else:
        advice = "the plan annotates or balances it otherwise now: give another --out"
        refuse_stale(shards, read_manifest(shards), [*train, *test], advice)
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
    flow = _flow_model(plan, out, train, test) if "MVF" in plan.variants else None
    # Every variant with this frozen encoder trains from its cached output (docs/features.md).
    cached = run_features(shards, weights, width=plan.training.width, echo=lambda line: None)
    echo(f"features: {cached['folder']}")
    runs = {}
    planned = _runs(plan)
    for k, (variant, seed) in enumerate(planned, start=1):
        runs[run_name(variant, seed)] = _train_variant(
            plan, out, shards, weights, variant, seed, flow
        )
        echo(f"[{k}/{len(planned)}] trained {run_name(variant, seed)}")
    results = run_evaluate(list(runs.values()), shards, "test")
    metrics = {name: results[str(path)] for name, path in runs.items()}
    closed = _drive(plan, runs, shards, out, echo) if plan.drive else None
    dagger = _dagger(plan, out, train, test, weights, runs, echo) if plan.dagger else None
    first = {v: run_name(v, plan.trend.seeds[0]) for v in plan.variants}
    table1 = {v: metrics[name] for v, name in first.items()}
    table1["constant"] = results[BASELINE]
    closed_table = None
    if closed is not None:
        closed_table = {v: closed[name] for v, name in first.items()}
        closed_table["constant"] = closed[BASELINE]
        for v, score in closed_table.items():
            table1[v] = {**table1[v], "closed_loop": score}
    table2 = parameter_table(plan.training.width)
    trend = _trend(metrics, closed, plan)
    atomic.write_json(out / "table1.json", table1)
    atomic.write_json(out / "table2.json", {"width": plan.training.width, "models": table2})
    atomic.write_json(out / "trend.json", trend)
    if trend:
        _plot_trend(trend, out / "trend.png")
    report = _report(plan, plan_path, table1, table2, trend, closed_table)
    if dagger is not None:
        atomic.write_json(out / "dagger.json", dagger)
        dagger_plot(dagger, out / "dagger.png")
        report += "\n".join(dagger_report(dagger)) + "\n"
    flow_scores = flow_errors_of(flow) if flow is not None else None
    if flow_scores is not None:
        report += "\n".join(_flow_report(flow_scores)) + "\n"
    if closed is not None:
        against = open_closed({**metrics, BASELINE: results[BASELINE]}, closed)
        atomic.write_json(out / "open_closed.json", against)
        plot_open_closed(against, out / "open_closed.png")
        report += "\n".join(open_closed_report(against, "open_closed.png")) + "\n"
    atomic.write_text(out / "report.md", report)
    echo(f"report: {out / 'report.md'}")
    result = {"table1": table1, "table2": table2, "trend": trend, "runs": metrics}
    if flow_scores is not None:
        result["flow"] = flow_scores
    return result | ({"dagger": dagger} if dagger is not None else {})


def _flow_report(scores: dict[str, Any]) -> list[str]:
    return [
        "",
        "## MVF's flow model",
        "",
        f"End-point error against the test drive's true flow, over {scores['pairs']} frame "
        f"pairs (docs/flow.md): learned {scores['learned']:.2f} px, DIS "
        f"{scores['dis']:.2f} px, zero flow {scores['zero']:.2f} px.",
    ]


def _dagger(
    plan: Plan,
    out: Path,
    train: list[Path],
    test: list[Path],
    weights: Path,
    runs: dict[str, Path],
    echo: Callable[[str], None],
) -> dict[str, Any]:
    """The [dagger] rounds, from the first seed's SV run, scored as [drive] scores the runs."""
    assert plan.dagger is not None and plan.drive is not None
    seed = plan.trend.seeds[0]
    steps = plan.dagger.steps or plan.training.steps
    inputs = DaggerInputs(
        train=train,
        test=test,
        shards=out / "shards",
        perception=weights,
        first=runs[run_name("SV", seed)],
        training=_train_config(plan, VARIANTS["SV"], steps, seed),
        heldout=ClosedLoopConfig(town=plan.drive.town, attempts=plan.drive.attempts),
    )
    return run_dagger(plan.dagger, plan.dagger_towns, inputs, out, echo)
