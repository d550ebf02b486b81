"""An experiment's plan (`drivelog experiment PLAN.toml`): its tables and keys, checked whole
before anything runs, the paper's variants, and the runs a plan makes (docs/experiment.md)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from drivelog.config import (
    DRIVE_ATTEMPTS,
    MINUTES,
    ClosedLoopConfig,
    RouteConfig,
    SynthConfig,
    TrainConfig,
)
from drivelog.errors import DrivelogError
from drivelog.records import read_toml
from drivelog.settings import (
    BATCH,
    CHANNEL_SCALE,
    COUNT,
    CPU_IMAGE_SIZE,
    IMAGE_SIDE,
    METRES,
    PROPORTION,
    SEED,
    build,
    number,
)
from pipelines.config import BalanceConfig
from pipelines.dagger import Dagger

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
    camera_size: tuple[int, int] = number(CPU_IMAGE_SIZE, IMAGE_SIDE)  # width, height
    # Of the training drives' junctions, where the route turns (the test drive keeps synth's).
    turn_share: float = number(SynthConfig().turn_share, PROPORTION)
    # The front camera's depth, segmentation and flow (synth --labels), which the pretrainings
    # learn from beside the images; false: perception pretrained by RGB reconstruction alone.
    labels: bool = True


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
    channel_scale: float = number(1.0, CHANNEL_SCALE)
    pretrain_steps: int = number(5000, COUNT)
    # MVF's flow model (drivelog pretrain --flow), at PWC-Net's batch of 8.
    flow_pretrain_steps: int = number(5000, COUNT)
    fine_tune_steps: int = number(50_000, COUNT)  # SVE2EFT's end-to-end stage


@dataclass(frozen=True)
class Trend:
    """[trend]: the seeds that SV, SV75, SV50 and SV25 are trained with."""

    seeds: tuple[int, ...] = number((0, 1, 2), SEED)


@dataclass(frozen=True)
class Table1:
    """[table1]: the seeds that the variants outside the trend (MV, MVF, the end-to-end ones)
    train with, each one of the trend's (SVE2EFT-seedN fine-tunes SV-seedN); empty: the
    trend's first. Table 1's rows are the first's runs; the success-rate findings pool all."""

    seeds: tuple[int, ...] = number((), SEED)


@dataclass(frozen=True)
class Drive:
    """[drive]: every run driven closed loop in the test town (`drivelog drive`)."""

    town: int = number(ClosedLoopConfig().town, SEED)
    attempts: int = number(1, DRIVE_ATTEMPTS)  # drives of each route direction
    # Also driven behind the pace car, as in the paper.
    traffic: tuple[str, ...] = ("SV", "MV", "MVF")
    # Every run driven again in this town too, reported beside the first: a second held-out
    # town, scored once at the end of a study (issue 33), so that no choice is tuned to one.
    second_town: int | None = number(None, SEED)

    @property
    def towns(self) -> tuple[int, ...]:
        return (self.town,) if self.second_town is None else (self.town, self.second_town)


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
    table1: Table1 = field(default_factory=Table1)
    drive: Drive | None = None
    dagger: Dagger | None = None
    variants: tuple[str, ...] = tuple(VARIANTS)

    @property
    def table1_seeds(self) -> tuple[int, ...]:
        """The seeds of the variants outside the trend, Table 1's first ([table1] seeds)."""
        return self.table1.seeds or self.trend.seeds[:1]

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
    if not plan.trend.seeds:
        raise DrivelogError(f"{path}: [trend] seeds is empty")
    for table, seeds in (("trend", plan.trend.seeds), ("table1", plan.table1.seeds)):
        if len(set(seeds)) != len(seeds):  # a run trained once would count twice
            raise DrivelogError(f"{path}: {table}.seeds names a seed twice")
    outside = sorted(set(plan.table1.seeds) - set(plan.trend.seeds))
    if outside:
        raise DrivelogError(
            f"{path}: table1.seeds holds {outside[0]}, which is not one of [trend] seeds "
            "(Table 1's SV is the trend's, and SVE2EFT fine-tunes it)"
        )
    for name in plan.drive.traffic if plan.drive else ():
        if name not in plan.variants:
            raise DrivelogError(f"{path}: drive.traffic names {name}, which is not a variant")
    if plan.drive is not None and plan.drive.second_town is not None:
        trained = set(plan.data.synth.train_seeds if plan.data.synth else ())
        if plan.drive.second_town in {plan.drive.town, *trained}:
            raise DrivelogError(
                f"{path}: drive.second_town {plan.drive.second_town} is the test town or a "
                "training town; give another town's seed"
            )
    if plan.dagger is not None:
        _check_dagger(plan, path)
    return plan


def _check_dagger(plan: Plan, path: Path) -> None:
    """[dagger] builds on SV and on [drive], and never drives where the plan tests."""
    if "SV" not in plan.variants or plan.drive is None:
        raise DrivelogError(f"{path}: [dagger] starts from SV and is scored by [drive]: add both")
    if not plan.dagger_towns:
        raise DrivelogError(f"{path}: [dagger] needs towns (the training drives' towns)")
    tested = {*plan.drive.towns, *([plan.data.synth.test_seed] if plan.data.synth else [])}
    if tested & set(plan.dagger_towns):
        raise DrivelogError(
            f"{path}: dagger.towns holds town {min(tested & set(plan.dagger_towns))}, where the "
            "plan tests; DAgger drives only in training towns"
        )


def planned_runs(plan: Plan) -> list[tuple[str, int]]:
    """(variant, seed) of every run: the trend's variants once per trend seed, the others
    once per [table1] seed."""
    out = []
    for name in plan.variants:
        seeds = plan.trend.seeds if name in TREND else plan.table1_seeds
        out += [(name, seed) for seed in seeds]
    return out


def run_name(variant: str, seed: int) -> str:
    return f"{variant}-seed{seed}"


def train_config(plan: Plan, spec: dict[str, Any], steps: int, seed: int) -> TrainConfig:
    """How a run of the plan trains: the variant's fields, the plan's budget, checkpoints
    and validation at fixed fractions of its steps."""
    return TrainConfig(
        **spec,
        steps=steps,
        batch_size=plan.training.batch_size,
        channel_scale=plan.training.channel_scale,
        seed=seed,
        val_every=max(steps // 2, 1),
        checkpoint_every=max(steps // 4, 1),
        log_every=max(steps // 10, 1),
    )
