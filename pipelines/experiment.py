"""`drivelog experiment PLAN.toml --out DIR`: the paper's study as one resumable pipeline.

A plan (pipelines/experiment_plan.py) names the data (datasets, or synthetic drives to make),
the training budget and the seeds of the data-quantity trend. The pipeline exports the shards
once (with the previous front frames, for MVF), pretrains perception once, trains every variant
of the paper's Section V (SV, MV, MVF, SV75, SV50, SV25, SVE2E, SVE2EFT, SVE2EPT), evaluates
each on the test split with `drivelog evaluate`'s own code, drives each closed loop in the test
town with `drivelog drive`'s own code (with a `[drive]` table; and in a second held-out town
with its `second_town`), and writes the report
(pipelines/experiment_report.py). With a `[dagger]` table it then runs rounds of learning from
interventions from SV (pipelines/dagger.py). Every step is one of pipelines/chain.py's: a
finished one is never done again, so an interrupted plan continues with what it has not
finished, and one whose output was made from other inputs is refused.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

from drivelog import atomic
from drivelog.config import ClosedLoopConfig, ExportConfig, RouteConfig, SynthConfig
from drivelog.dataset import RECORD as DATASET_RECORD
from drivelog.model import ModelConfig
from drivelog.shards import is_shards
from drivelog.weights import flow_errors_of
from pipelines.chain import Chain, RunSpec
from pipelines.config import BASELINE, PretrainConfig
from pipelines.dagger import Inputs as DaggerInputs
from pipelines.dagger import run_dagger
from pipelines.executor import ExecutorConfig, open_executor
from pipelines.experiment_plan import (
    RECORD,
    VARIANTS,
    Plan,
    Routes,
    SynthData,
    load_plan,
    planned_runs,
    run_name,
    train_config,
)
from pipelines.experiment_report import write_report

#: What a refused step of a plan's tells the user (the plan changed under its outputs).
ADVICE = "the plan makes it otherwise now: give another --out"


def _synth_data(plan: Plan, out: Path, chain: Chain) -> tuple[Path, Path]:
    """The plan's synthetic training and test datasets, annotated and balanced as its [routes]
    and [balance] say."""
    spec = plan.data.synth
    assert spec is not None
    routes = RouteConfig(lookahead_m=(plan.routes or Routes()).lookahead_m)
    base = SynthConfig(minutes=spec.minutes, camera_size=spec.camera_size, labels=spec.labels)
    folders = []
    for name, seeds, minutes, share in (
        ("train", spec.train_seeds, spec.minutes, spec.turn_share),
        ("test", (spec.test_seed,), spec.test_minutes, base.turn_share),
    ):
        dataset = out / "data" / name
        made = not (dataset / DATASET_RECORD).is_file()
        planned = [
            (
                out / "data" / f"{name}-{seed}.mcap",
                replace(base, minutes=minutes, seed=seed, turn_share=share),
            )
            for seed in seeds
        ]
        drives = chain.synth_logs(planned, dataset)
        chain.dataset([d.log for d in drives], drives[0].profile, dataset, routes, plan.balance)
        if made:
            chain.echo(f"data: {dataset}")
        folders.append(dataset)
    return folders[0], folders[1]


def _train(
    plan: Plan, out: Path, chain: Chain, weights: Path, flow: Path | None
) -> dict[str, Path]:
    """Every run of the plan, by name (a finished one as it is): at once as the chain's tasks,
    those that fine-tune SV's perception after the SV runs they start from."""
    specs: dict[str, RunSpec] = {}
    for variant, seed in planned_runs(plan):
        spec = dict(VARIANTS[variant])
        perception = spec.pop("perception", "pretrained")
        steps = plan.training.fine_tune_steps if perception == "SV" else plan.training.steps
        cfg = train_config(plan, spec, steps, seed)
        specs[run_name(variant, seed)] = RunSpec(
            out / "shards",
            out / "runs" / run_name(variant, seed),
            cfg,
            perception=weights if perception == "pretrained" else None,
            flow=flow if cfg.model == "mvf" else None,
            init_run=out / "runs" / run_name("SV", seed) if perception == "SV" else None,
        )
    for first in (True, False):
        chain.runs([spec for spec in specs.values() if (spec.init_run is None) == first])
    return {name: spec.out for name, spec in specs.items()}


def _drive(plan: Plan, runs: dict[str, Path], out: Path, chain: Chain, town: int) -> dict[str, Any]:
    """Every run driven closed loop in `town`, and the constant predictor: the runs of
    [table1]'s seeds of the variants in `drive.traffic` into DIR/drives-traffic, with and
    without the pace car; the others into DIR/drives, without it (each folder's name ending
    in -townN in the second town). The scores per run name."""
    assert plan.drive is not None
    cfg = ClosedLoopConfig(town=town, attempts=plan.drive.attempts)
    where = "" if town == plan.drive.town else f"-town{town}"
    traffic = {run_name(v, s) for v in plan.drive.traffic for s in plan.table1_seeds}
    followed = [str(path) for name, path in runs.items() if name in traffic]
    static = [str(path) for name, path in runs.items() if name not in traffic]
    scores: dict[str, Any] = {}
    for given, folder, behind in ((static, "drives", False), (followed, "drives-traffic", True)):
        if given:
            with_baseline = [*given, BASELINE] if behind or not followed else given
            behind_cfg = replace(cfg, traffic=behind)
            drives = out / f"{folder}{where}"
            scores |= chain.drives(with_baseline, drives, behind_cfg, shards=out / "shards")
    return scores


def _dagger(
    plan: Plan, out: Path, data: tuple[list[Path], list[Path]], runs: dict[str, Path], chain: Chain
) -> dict[str, Any]:
    """The [dagger] rounds, from the first seed's SV run, scored as [drive] scores the runs."""
    assert plan.dagger is not None and plan.drive is not None
    seed = plan.trend.seeds[0]
    steps = plan.dagger.steps or plan.training.steps
    inputs = DaggerInputs(
        train=data[0],
        test=data[1],
        shards=out / "shards",
        perception=out / "perception.safetensors",
        first=runs[run_name("SV", seed)],
        training=train_config(plan, VARIANTS["SV"], steps, seed),
        heldout=ClosedLoopConfig(town=plan.drive.town, attempts=plan.drive.attempts),
        turn_share=(plan.data.synth or SynthData()).turn_share,
    )
    return run_dagger(plan.dagger, plan.dagger_towns, inputs, out, chain)


def _prepare(plan: Plan, out: Path, chain: Chain) -> tuple[list[Path], list[Path], Path | None]:
    """The plan's data, shards, perception (with its cached features) and MVF's flow model;
    the training and test datasets and the flow model (None without MVF)."""
    if plan.data.synth is not None:
        made = _synth_data(plan, out, chain)
        train, test = [made[0]], [made[1]]
    else:
        train, test = [Path(p) for p in plan.data.train], [Path(p) for p in plan.data.test]
    shards = out / "shards"
    chain.shards(train, shards, test, ExportConfig(flow=True))
    chain.echo(f"shards: {shards}")
    weights = out / "perception.safetensors"
    t = plan.training
    chain.perception(
        train, weights, PretrainConfig(steps=t.pretrain_steps, channel_scale=t.channel_scale)
    )
    chain.echo(f"perception: {weights}")
    flow = None
    if "MVF" in plan.variants:
        cfg = PretrainConfig(
            steps=t.flow_pretrain_steps, batch_size=8, channel_scale=t.channel_scale
        )
        flow = chain.flow(train, out / "flow.safetensors", cfg, test)
    # Every variant with this frozen encoder trains from its cached output (docs/features.md),
    # MVF from the frozen flow model's too.
    cameras = feature_cameras(plan.variants)
    if cameras:
        cached = chain.features(shards, weights, t.channel_scale, cameras, flow)
        chain.echo(f"features: {cached['folder']}")
    return train, test, flow


def feature_cameras(variants: tuple[str, ...]) -> list[str]:
    """The cameras whose cached features the variants read: those of every variant that
    trains on a frozen encoder (the end-to-end variants read images, so a plan of those alone
    caches none), in the rig's order (MV's: front, left, right)."""
    cameras: set[str] = set()
    for name in variants:
        spec = VARIANTS[name]
        if not spec.get("e2e", False):
            cameras |= set(ModelConfig(kind=spec["model"]).cameras)
    return sorted(cameras, key=ModelConfig(kind="mv").cameras.index)


@atomic.writes_to("out", "experiment", inputs=("plan_path",))
def run_experiment(
    plan_path: Path,
    out: Path,
    echo: Callable[[str], None] | None = None,
    executor: ExecutorConfig | None = None,
) -> dict[str, Any]:
    """Run a plan into OUT (resumable); return Table 1 (with each variant's `closed_loop`
    scores when the plan drives), Table 2, the trend and every run's open-loop metrics.
    `executor`: where the runs are trained and the attempts driven (default: a process per
    core here); the results are the same to the bit on any.

    OUT must be empty or an experiment's (its RECORD): the plan is checked whole before."""
    echo = echo or (lambda line: print(line, file=sys.stderr, flush=True))
    plan = load_plan(plan_path)
    # One connection to a Ray cluster for the whole plan: one that is not there fails now.
    with open_executor(executor or ExecutorConfig("local")):
        atomic.claim(out, RECORD, "experiment", lambda f: is_shards(f / "shards"))
        chain = Chain(echo=echo, advice=ADVICE, executor=executor)
        train, test, flow = _prepare(plan, out, chain)
        runs = _train(plan, out, chain, out / "perception.safetensors", flow)
        results = chain.evaluate(list(runs.values()), out / "shards")
        towns = plan.drive.towns if plan.drive else ()
        closed = [_drive(plan, runs, out, chain, town) for town in towns]
        dagger = _dagger(plan, out, (train, test), runs, chain) if plan.dagger else None
        flow_scores = flow_errors_of(flow) if flow is not None else None
        metrics = {name: results[str(path)] for name, path in runs.items()}
        result = write_report(
            plan,
            plan_path,
            out,
            {**metrics, BASELINE: results[BASELINE]},
            closed,
            dagger,
            flow_scores,
        )
        echo(f"report: {out / 'report.md'}")
    return result
