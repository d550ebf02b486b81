"""`drivelog experiment`: every variant trained, evaluated and reported; resumable."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from cli.main import main
from drivelog import open_dataset
from drivelog.errors import DrivelogError
from drivelog.loader import ShardDataset
from drivelog.shards import read_manifest
from pipelines.chain import Chain
from pipelines.config import PLANS
from pipelines.experiment import _drive, _synth_data, feature_cameras, run_experiment
from pipelines.experiment_plan import VARIANTS, load_plan, planned_runs, run_name
from pipelines.experiment_report import _towns_side_by_side, findings, interval_verdict

MICRO = """
variants = ["SV", "MV", "MVF", "SV75", "SV50", "SV25", "SVE2E", "SVE2EFT", "SVE2EPT"]
[data.synth]
train_seeds = [0, 2, 3]
test_seed = 1
minutes = 0.3
test_minutes = 0.3
camera_size = [64, 36]
[training]
steps = 3
batch_size = 8
channel_scale = 0.125
pretrain_steps = 2
flow_pretrain_steps = 2
fine_tune_steps = 2
[trend]
seeds = [0, 1]
"""
# The paper's closed-loop comparisons need SV, MV, SVE2E and the trend's ends.
DRIVEN = (
    MICRO.replace(
        'variants = ["SV", "MV", "MVF", "SV75", "SV50", "SV25", "SVE2E", "SVE2EFT", "SVE2EPT"]',
        'variants = ["SV", "MV", "SV25", "SVE2E"]',
    ).replace("seeds = [0, 1]", "seeds = [0]")
    + '[drive]\ntraffic = ["SV"]\nsecond_town = 2000\n'
)
# Two DAgger rounds in one training town build on SV, driven and scored without the pace car.
DAGGER = (
    MICRO.replace(
        'variants = ["SV", "MV", "MVF", "SV75", "SV50", "SV25", "SVE2E", "SVE2EFT", "SVE2EPT"]',
        'variants = ["SV"]',
    ).replace("seeds = [0, 1]", "seeds = [0]")
    + "[drive]\ntraffic = []\n[dagger]\nrounds = 2\ntowns = [2]\n"
)


@pytest.fixture(scope="module")
def experiment(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    """Thirteen runs of a micro plan: about a minute on two cores."""
    root = tmp_path_factory.mktemp("experiment")
    (root / "micro.toml").write_text(MICRO)
    return root / "out", run_experiment(root / "micro.toml", root / "out", lambda _: None)


def test_the_report_has_every_row(experiment: tuple[Path, dict]) -> None:
    out, result = experiment
    assert list(result["table1"]) == [*VARIANTS, "constant"]
    assert set(result["table2"]) == {"SV", "MV", "MVF"}
    assert {r["fraction"] for r in result["trend"].values()} == {1.0, 0.75, 0.5, 0.25}
    assert all(len(r["steering"]["values"]) == 2 for r in result["trend"].values())
    report = (out / "report.md").read_text()
    for variant in VARIANTS:
        assert f"| {variant} | all |" in report
        assert f"| {variant} | lane following |" in report
    for model in ("SV", "MV", "MVF"):
        assert f"| {model} | " in report
    assert "SV against SVE2E" in report and (out / "trend.png").stat().st_size > 0
    # Table 1 as the paper gives it: one MAE and one Bal-MAE per model, ratios to SV beside
    # the paper's (its SVE2E: 0.1410 / 0.0715 = 1.97 and 0.1365 / 0.0630 = 2.17).
    assert "## Table 1 in the paper's form: open loop" in report
    section = report.split("## Table 1 in the paper's form: open loop")[1].split("\n## ")[0]
    rows = {line.split(" | ")[0]: line for line in section.splitlines() if line.startswith("| ")}
    assert rows["| SV"].endswith("| 1.00, 1.00 | 1.00, 1.00 |")
    assert "| 0.1410 | 0.1365 |" in rows["| SVE2E"] and rows["| SVE2E"].endswith(", 2.17 |")
    sve2e = result["table1"]["SVE2E"]["combined"]["mae"] / result["table1"]["SV"]["combined"]["mae"]
    assert f"| {sve2e:.2f}, 1.97 |" in rows["| SVE2E"]
    assert "| - | - |" in rows["| constant"] and rows["| constant"].endswith(", - |")


def test_the_numbers_are_those_of_drivelog_evaluate(
    experiment: tuple[Path, dict], capsys: pytest.CaptureFixture[str]
) -> None:
    out, _ = experiment
    run = out / "runs" / run_name("MVF", 0)
    assert main(["evaluate", str(run), "--shards", str(out / "shards"), "--json"]) == 0
    evaluated = json.loads(capsys.readouterr().out)
    reported = json.loads((out / "table1.json").read_text())["MVF"]
    for signal in ("speed", "steering"):
        assert reported[signal] == pytest.approx(evaluated[signal])
        for command, values in evaluated["commands"].items():
            assert reported["commands"][command][signal] == pytest.approx(values[signal])


def test_every_frozen_perception_variant_trains_from_cached_features(
    experiment: tuple[Path, dict],
) -> None:
    """SV, MV, MVF (its flow model's motion features too) and the trend's runs read the
    pretrained encoder's cached output; the end-to-end variants read the images."""
    out, _ = experiment
    features = next((out / "shards" / "features").iterdir())
    for run in sorted((out / "runs").iterdir()):
        inputs = json.loads((run / "run.json").read_text())["inputs"]
        variant = run.name.split("-seed")[0]
        if variant in ("SV", "MV", "MVF", "SV75", "SV50", "SV25"):
            assert inputs == f"cached features {features}", run.name
        else:
            assert inputs.startswith("images: "), run.name


def test_a_second_run_trains_nothing_again(experiment: tuple[Path, dict]) -> None:
    out, _ = experiment
    before = {p: p.stat().st_mtime_ns for p in (out / "runs").glob("*/model.safetensors")}
    run_experiment(out.parent / "micro.toml", out, lambda _: None)
    after = {p: p.stat().st_mtime_ns for p in (out / "runs").glob("*/model.safetensors")}
    assert before == after and len(before) == 13


def test_a_plans_routes_and_balance_reach_its_drives_and_stale_shards_are_refused(
    experiment: tuple[Path, dict], tmp_path: Path
) -> None:
    """[routes] and [balance] annotate and balance the plan's synthetic drives; shards made
    from them as they were before are not trained on again (another --out is needed)."""
    out = tmp_path / "out"
    for folder in ("data", "shards"):  # a copy: the other tests' plans keep theirs as made
        shutil.copytree(experiment[0] / folder, out / folder)
    plan = tmp_path / "onset.toml"
    plan.write_text(MICRO + '[routes]\nlookahead_m = 5\n[balance]\nwithin = "command"\n')
    with pytest.raises(
        DrivelogError,
        match=r"annotated.* again since; the plan makes it otherwise now: give another --out",
    ):
        run_experiment(plan, out, lambda _: None)
    train = out / "data" / "train"
    routes = json.loads((train / "routes.json").read_text())
    balance = json.loads((train / "balance.json").read_text())
    assert routes["config"]["lookahead_m"] == 5.0 and balance["config"]["within"] == "command"
    assert set(balance["commands"]) >= {"straight"}


def test_drives_made_otherwise_than_the_plan_says_are_refused_before_any_is_made_again(
    experiment: tuple[Path, dict], tmp_path: Path
) -> None:
    """The plan's drives changed under a dataset made from them: refused at once, not after
    minutes of making drives that the dataset step would then refuse."""
    out = tmp_path / "out"
    shutil.copytree(experiment[0] / "data", out / "data")
    shutil.copy(experiment[0] / "experiment.json", out)
    logs = sorted((out / "data").glob("*.mcap"))
    before = [log.stat().st_mtime_ns for log in logs]
    plan = tmp_path / "longer.toml"
    plan.write_text(MICRO.replace("minutes = 0.3\n", "minutes = 0.4\n", 1))
    with pytest.raises(DrivelogError, match=r"train-0\.mcap: made with other settings, and"):
        run_experiment(plan, out, lambda _: None)
    assert [log.stat().st_mtime_ns for log in logs] == before


def test_every_shipped_plan_loads_and_the_turn_studys_rows_differ_as_their_names_say() -> None:
    plans = {p.relative_to(PLANS).as_posix(): load_plan(p) for p in PLANS.rglob("*.toml")}
    assert {"small.toml", "paper.toml", "dagger.toml", "turns/onset20.toml"} <= set(plans)
    rows = {name: plan for name, plan in plans.items() if name.startswith("turns/")}
    control = rows["turns/onset20.toml"]
    assert control.data.synth is not None
    for name, plan in rows.items():
        assert plan.variants == ("SV",) and plan.routes is not None and plan.drive is not None
        stem = name.removeprefix("turns/").removesuffix(".toml")
        if "-seeds" in stem:  # ROW-seedsN: ROW with training seeds 0 to N - 1; -seedsAtoB: A to B
            stem, seeds = stem.split("-seeds")
            first, last = seeds.split("to") if "to" in seeds else (0, int(seeds) - 1)
            assert plan.trend.seeds == tuple(range(int(first), int(last) + 1)), name
            base = rows[f"turns/{stem}.toml"]
            assert replace(plan, trend=base.trend) == base, name
        if stem.startswith("data"):  # dataM-...: M minutes of data, the 20 m onset
            assert plan.data.synth is not None, name
            minutes = float(stem.split("-")[0].removeprefix("data"))
            assert len(plan.data.synth.train_seeds) * plan.data.synth.minutes == minutes, name
            # The control's drives first, or the first of them: one data axis over one sequence.
            seeds, theirs = plan.data.synth.train_seeds, control.data.synth.train_seeds
            shared = min(len(seeds), len(theirs))
            assert seeds[:shared] == theirs[:shared], name
            assert replace(plan.data.synth, train_seeds=theirs) == control.data.synth, name
            onset = 20.0
        elif stem.startswith("turns"):  # turnsP-...: the control's data turning at P % of junctions
            assert plan.data.synth is not None and control.data.synth is not None, name
            share = float(stem.split("-")[0].removeprefix("turns")) / 100
            assert plan.data.synth == replace(control.data.synth, turn_share=share), name
            onset = 20.0
        elif stem.startswith("rgb"):  # rgb-...: the control's drives without their labels
            assert plan.data.synth is not None and control.data.synth is not None, name
            assert plan.data.synth == replace(control.data.synth, labels=False), name
            onset = 20.0
        elif stem.startswith("bins"):  # binsK-...: the control's data (its bins below)
            assert plan.data == control.data, name
            onset = 20.0
        elif stem.startswith("size"):  # sizeW-...: the control's drives W pixels wide
            assert plan.data.synth is not None and control.data.synth is not None, name
            width = int(stem.split("-")[0].removeprefix("size"))
            size = (width, width * 9 // 16)
            assert plan.data.synth == replace(control.data.synth, camera_size=size), name
            onset = 20.0
        else:  # onsetN-...: one dataset for every onset row
            assert plan.data == control.data, name
            onset = float(stem.split("-")[0].removeprefix("onset"))
        assert plan.routes.lookahead_m == onset, name
        for token in stem.split("-"):  # binsK anywhere: balanced over K steering bins
            if token.startswith("bins"):
                bins = int(token.removeprefix("bins"))
                assert control.balance is not None, name
                assert plan.balance == replace(control.balance, steering_bins=bins), name
        budget = {"long": 9600, "longer": 38400, "longest": 76800}
        assert plan.training.steps == budget.get(stem.split("-")[-1], 2400), name


def test_table1_cached_is_table1_without_the_variants_that_train_perception_from_images() -> None:
    full, cached = (load_plan(PLANS / name) for name in ("table1.toml", "table1-cached.toml"))
    assert cached.variants == tuple(v for v in full.variants if not VARIANTS[v].get("e2e"))
    assert cached.variants == ("SV", "MV", "MVF", "SV75", "SV50", "SV25")
    assert replace(cached, variants=full.variants) == full


def test_table1_seeds_train_the_variants_outside_the_trend_and_drive_behind_the_pace_car(
    tmp_path: Path,
) -> None:
    """[table1] seeds: MV and MVF once per seed, the trend's variants once per trend seed;
    every seed's run of a `drive.traffic` variant is driven behind the pace car (its stops are
    pooled), the others without it; a seed outside the trend's is refused."""
    plan_text = (
        'variants = ["SV", "MV", "MVF", "SV50"]\n[data.synth]\n[trend]\nseeds = [0, 1, 2]\n'
        '[drive]\ntraffic = ["SV", "MVF"]\n'
    )
    (tmp_path / "default.toml").write_text(plan_text)
    default = load_plan(tmp_path / "default.toml")
    assert default.table1_seeds == (0,)
    assert ("MV", 0) in planned_runs(default) and ("MV", 1) not in planned_runs(default)
    (tmp_path / "seeds.toml").write_text(plan_text + "[table1]\nseeds = [0, 2]\n")
    plan = load_plan(tmp_path / "seeds.toml")
    runs = planned_runs(plan)
    assert [s for v, s in runs if v == "MV"] == [s for v, s in runs if v == "MVF"] == [0, 2]
    assert [s for v, s in runs if v in ("SV", "SV50")] == [0, 1, 2, 0, 1, 2]

    class Drives:  # what _drive asks of the chain: which runs are driven where
        def __init__(self) -> None:
            self.folders: dict[str, set[str]] = {}

        def drives(self, given: list[str], out: Path, cfg: object, **_: object) -> dict:
            self.folders[out.name] = {Path(p).name for p in given}
            return {}

    chain = Drives()
    folders = {run_name(v, s): tmp_path / run_name(v, s) for v, s in runs}
    assert plan.drive is not None
    _drive(plan, folders, tmp_path, chain, plan.drive.town)
    traffic = {"SV-seed0", "SV-seed2", "MVF-seed0", "MVF-seed2", "constant"}
    assert chain.folders["drives-traffic"] == traffic
    assert chain.folders["drives"] == {run_name(v, s) for v, s in runs} - traffic
    _drive(plan, folders, tmp_path, chain, 2000)  # a second held-out town: folders of its own
    assert chain.folders["drives-traffic-town2000"] == traffic
    assert chain.folders["drives-town2000"] == chain.folders["drives"]
    (tmp_path / "twice.toml").write_text(plan_text + "[table1]\nseeds = [0, 2, 0]\n")
    with pytest.raises(DrivelogError, match=r"table1\.seeds names a seed twice"):
        load_plan(tmp_path / "twice.toml")
    (tmp_path / "twice.toml").write_text(plan_text.replace("[0, 1, 2]", "[1, 1]"))
    with pytest.raises(DrivelogError, match=r"trend\.seeds names a seed twice"):
        load_plan(tmp_path / "twice.toml")
    (tmp_path / "bad.toml").write_text(plan_text + "[table1]\nseeds = [0, 3]\n")
    with pytest.raises(DrivelogError, match=r"table1.seeds holds 3, which is not one of \[trend\]"):
        load_plan(tmp_path / "bad.toml")


def test_a_second_held_out_town_is_neither_the_test_town_nor_a_training_town(
    tmp_path: Path,
) -> None:
    base = 'variants = ["SV"]\n[data.synth]\ntrain_seeds = [0, 2, 3]\n[drive]\ntraffic = []\n'
    (tmp_path / "plan.toml").write_text(base + "second_town = 2000\n")
    drive = load_plan(tmp_path / "plan.toml").drive
    assert drive is not None and drive.towns == (1000, 2000)
    for town in (1000, 2):
        (tmp_path / "plan.toml").write_text(base + f"second_town = {town}\n")
        with pytest.raises(DrivelogError, match=f"drive.second_town {town} is the test town"):
            load_plan(tmp_path / "plan.toml")
    (tmp_path / "plan.toml").write_text(base + "second_town = -1\n")
    with pytest.raises(DrivelogError, match=r"drive\.second_town must be from 0"):
        load_plan(tmp_path / "plan.toml")
    (tmp_path / "plan.toml").write_text(base + "second_town = 7\n[dagger]\ntowns = [7]\n")
    with pytest.raises(DrivelogError, match="holds town 7, where the plan tests"):
        load_plan(tmp_path / "plan.toml")


def test_the_towns_side_by_side_pool_the_seeds_in_each_town(tmp_path: Path) -> None:
    """Each variant's turns and stops over [table1]'s seeds in each town, m/int its first
    seed's run: 1 + 3 of 4 + 4 left turns in the test town, 2 + 2 in the second."""

    def score(left: int, stops: int | None, m: float) -> dict:
        def rate(k: int | None, n: int) -> dict:
            return {"rate": None if k is None else k / n, "n": 0 if k is None else n}

        success = {"left": rate(left, 4), "right": rate(4, 4), "stop_car": rate(stops, 4)}
        figure = {"value": m, "low": m / 2, "high": m * 2}
        return {"success": success, "m_per_intervention": {"manoeuvres": figure}}

    (tmp_path / "plan.toml").write_text(
        'variants = ["SV", "SV50"]\n[data.synth]\n[trend]\nseeds = [0, 1]\n'
        "[table1]\nseeds = [0, 1]\n[drive]\ntraffic = []\nsecond_town = 2000\n"
    )
    plan = load_plan(tmp_path / "plan.toml")
    towns = [
        {"SV-seed0": score(1, None, 100), "SV-seed1": score(3, None, 300)},
        {"SV-seed0": score(2, None, 50), "SV-seed1": score(2, None, 70)},
    ]
    for town in towns:
        town |= {name.replace("SV", "SV50"): s for name, s in town.items()}
    lines = _towns_side_by_side(plan, towns)
    assert "(town 1000 / town 2000)" in lines[1]
    (row,) = (line for line in lines if line.startswith("| SV |"))
    left, right, stop, m = row.strip("| ").split(" | ")[1:]
    assert left.startswith("50 % [22, 78] (n=8; by seed 25 %, 75 %) / 50 % [22, 78] (n=8;")
    assert right.startswith("100 % [68, 100] (n=8")
    assert stop == "- / -"  # never behind the pace car
    assert m == "100 [50, 200] / 50 [25, 100]"


def test_a_plan_caches_the_features_of_the_cameras_its_variants_read_and_no_more() -> None:
    """SV and its trend read the front camera's features; MV and MVF the side cameras' too
    (MVF its flow model's features beside them); the end-to-end variants read images."""
    assert feature_cameras(("SV", "SV75", "SV25")) == ["front"]
    assert feature_cameras(("SVE2E", "SVE2EPT")) == []
    assert feature_cameras(("MVF", "SVE2E")) == ["front", "left", "right"]
    assert feature_cameras(("SV", "SVE2EFT")) == ["front"]
    assert feature_cameras(("SV", "MV", "MVF")) == ["front", "left", "right"]
    assert feature_cameras(tuple(VARIANTS)) == ["front", "left", "right"]


def test_a_plans_drives_carry_labels_unless_it_says_not(tmp_path: Path) -> None:
    synth = (
        "[data.synth]\ntrain_seeds = [0]\nminutes = 0.1\ntest_minutes = 0.1\n"
        "camera_size = [64, 36]\n"
    )
    for labels in (True, False):
        (tmp_path / "plan.toml").write_text(
            'variants = ["SV"]\n' + synth + f"labels = {str(labels).lower()}\n"
        )
        out = tmp_path / str(labels)
        train, test = _synth_data(load_plan(tmp_path / "plan.toml"), out, Chain())
        for dataset in (train, test):
            assert bool(open_dataset(dataset).labels) is labels  # depth, segmentation, flow


def test_the_shipped_plans_load_and_bad_ones_are_refused(tmp_path: Path) -> None:
    small, paper = load_plan(PLANS / "small.toml"), load_plan(PLANS / "paper.toml")
    assert small.variants == paper.variants == tuple(VARIANTS)
    assert paper.training.steps == 200_000 and paper.training.batch_size == 256
    (tmp_path / "bad.toml").write_text('variants = ["SV", "XL"]\n[data.synth]\n')
    with pytest.raises(DrivelogError, match="unknown variant XL"):
        load_plan(tmp_path / "bad.toml")
    (tmp_path / "ft.toml").write_text('variants = ["SVE2EFT"]\n[data.synth]\n')
    with pytest.raises(DrivelogError, match="add SV"):
        load_plan(tmp_path / "ft.toml")
    assert small.drive is not None and small.drive.traffic == ("SV", "MV", "MVF")
    assert paper.drive is None  # real cameras, a synthetic town: see docs/experiment.md
    (tmp_path / "drive.toml").write_text(
        'variants = ["SV"]\n[data.synth]\n[drive]\ntraffic = ["MV"]\n'
    )
    with pytest.raises(DrivelogError, match="names MV, which is not a variant"):
        load_plan(tmp_path / "drive.toml")
    dagger = load_plan(PLANS / "dagger.toml")
    assert dagger.dagger is not None and dagger.dagger_towns == (0, 2, 3)
    for table, error in (
        ("[drive]\ntraffic = []\n[dagger]\ntowns = [1]\n", "holds town 1, where the plan tests"),
        (
            "[drive]\ntraffic = []\n[dagger]\ntowns = [1000]\n",
            "holds town 1000, where the plan tests",
        ),
        ("[dagger]\n", r"starts from SV and is scored by \[drive\]"),
        ('[dagger]\nretrain = "again"\n', "dagger.retrain must be one of"),
        ("[routes]\nlookahead_m = -1\n", "routes.lookahead_m must be from 0 to 1,000"),
        ('[balance]\nwithin = "road"\n', "balance.within must be one of"),
        ("[balance]\nsteering_bins = 0\n", "balance.steering_bins must be from 1 to 1,000"),
    ):
        (tmp_path / "dagger.toml").write_text(f'variants = ["SV"]\n[data.synth]\n{table}')
        with pytest.raises(DrivelogError, match=error):
            load_plan(tmp_path / "dagger.toml")
    (tmp_path / "named.toml").write_text(
        'variants = ["SV"]\n[data]\ntrain = ["a"]\ntest = ["b"]\n[routes]\n'
    )
    with pytest.raises(DrivelogError, match=r"datasets named in \[data\] are used as they are"):
        load_plan(tmp_path / "named.toml")


@pytest.mark.slow
def test_the_small_plan_runs_end_to_end(tmp_path: Path) -> None:
    """The CPU plan as shipped: about 20 minutes on two cores (docs/experiment.md)."""
    result = run_experiment(PLANS / "small.toml", tmp_path, lambda _: None)
    assert list(result["table1"]) == [*VARIANTS, "constant"]
    report = (tmp_path / "report.md").read_text()
    assert all(f"| {variant} | all |" in report for variant in VARIANTS)
    assert "## SV against SVE2E" in report
    sv, e2e = (result["table1"][v]["steering"]["balanced_mae"] for v in ("SV", "SVE2E"))
    assert sv < e2e


def _from_the_micro_plan(
    experiment: tuple[Path, dict], root: Path, name: str, plan: str
) -> tuple[Path, dict]:
    """A plan run in a folder that holds the micro plan's data, shards and encoder (the same
    [data.synth] and budget): a plan goes on from what its folder holds."""
    (root / f"{name}.toml").write_text(plan)
    made = experiment[0]
    for folder in ("data", "shards"):
        shutil.copytree(made / folder, root / "out" / folder)
    shutil.copy(made / "perception.safetensors", root / "out")
    return root / "out", run_experiment(root / f"{name}.toml", root / "out", lambda _: None)


@pytest.fixture(scope="module")
def driven(
    experiment: tuple[Path, dict], tmp_path_factory: pytest.TempPathFactory
) -> tuple[Path, dict]:
    """Four runs of a micro plan, each driven closed loop in two towns (SV-seed0 behind the
    pace car too)."""
    return _from_the_micro_plan(experiment, tmp_path_factory.mktemp("driven"), "driven", DRIVEN)


@pytest.fixture(scope="module")
def dagger(
    experiment: tuple[Path, dict], tmp_path_factory: pytest.TempPathFactory
) -> tuple[Path, dict]:
    """SV of the micro plan driven closed loop, and two DAgger rounds from it."""
    return _from_the_micro_plan(experiment, tmp_path_factory.mktemp("dagger"), "dagger", DAGGER)


@pytest.mark.slow  # 50 closed-loop attempts; the dagger plan drives SV and the constant fast
def test_every_variant_is_driven_and_its_scores_are_those_of_drivelog_drive(
    driven: tuple[Path, dict],
) -> None:
    out, result = driven
    table1 = json.loads((out / "table1.json").read_text())
    static = json.loads((out / "drives" / "results.json").read_text())
    followed = json.loads((out / "drives-traffic" / "results.json").read_text())
    assert set(static) == {"MV-seed0", "SV25-seed0", "SVE2E-seed0"}
    assert set(followed) == {"SV-seed0", "constant"}  # Table 1's run: the first seed's
    for variant, name in (("SV", "SV-seed0"), ("MV", "MV-seed0"), ("constant", "constant")):
        assert table1[variant]["closed_loop"] == {**static, **followed}[name]
    assert followed["SV-seed0"]["distance_m"]["traffic_follow"] > 0
    assert static["MV-seed0"]["distance_m"]["traffic_follow"] == 0
    trend = result["trend"]
    assert len(trend["SV25"]["m_per_intervention"]["values"]) == 1
    report = (out / "report.md").read_text()
    for heading in (
        "## Table 1: closed loop in the test town",
        "## Data quantity (Fig. 5a, closed loop)",
        "## Beside the paper: ratios to SV",
        "## The paper's findings, closed loop",
    ):
        assert heading in report
    assert "| SV | 1.00 / 1.00 |" in report and "| SVE2E | " in report
    assert "SV ahead of SVE2E" in report and "More data drives farther" in report
    assert "MV takes turns better than SV" in report
    assert "MV fails fewer turns than SV through fewer disobeyed navigation" in report
    # The second held-out town: every run driven there too, into folders of its own, and
    # reported after the first, beside it.
    second = {
        **json.loads((out / "drives-town2000" / "results.json").read_text()),
        **json.loads((out / "drives-traffic-town2000" / "results.json").read_text()),
    }
    assert set(second) == {*static, *followed} and second != {**static, **followed}
    assert json.loads((out / "second_town.json").read_text())["scores"] == second
    assert result["second_town"]["scores"] == second
    for heading in (
        "## The two held-out towns side by side (town 1000 / town 2000)",
        "## Table 1: closed loop in the second held-out town (town 2000)",
        "## The paper's findings, closed loop, town 2000",
    ):
        assert report.index(heading) > report.index("## The paper's findings, closed loop\n")


@pytest.mark.slow  # the dagger fixture: two rounds of drives, ingests and training (55 s)
def test_a_second_run_drives_nothing_again(dagger: tuple[Path, dict]) -> None:
    out, result = dagger
    attempts = sorted((out / "drives").glob("attempts/*/*.json"))
    dagger_files = sorted((out / "dagger").glob("**/attempts/*/*.json"))
    dagger_files += sorted((out / "dagger").glob("**/model.safetensors"))
    before = {p: p.stat().st_mtime_ns for p in attempts + dagger_files}
    run_experiment(out.parent / "dagger.toml", out, lambda _: None)
    assert before == {p: p.stat().st_mtime_ns for p in attempts + dagger_files}
    # SV and the constant x 4 attempts; per round 4 attempts in town 2 and the expert's 4 of
    # its control; held out, 3 rounds and 2 controls x 4; 2 rounds' and 2 controls' models.
    assert len(attempts) == 8 and len(dagger_files) == 2 * 4 + 2 * 4 + 5 * 4 + 4
    static = json.loads((out / "drives" / "results.json").read_text())
    assert result["table1"]["SV"]["closed_loop"] == static["SV-seed0"]


def _episode_offsets(datasets: list[Path]) -> list[tuple[int, pd.DataFrame]]:
    """Each exported dataset's frames and the number export adds to its episodes (in order,
    each dataset's after the last one's)."""
    out, first = [], 0
    for path in datasets:
        frames = open_dataset(path).frames()
        out.append((first, frames))
        first += int(frames["episode"].max()) + 1
    return out


@pytest.mark.slow  # the dagger fixture, as above
def test_dagger_rounds_drive_training_towns_and_aggregate_every_drive_once(
    dagger: tuple[Path, dict],
) -> None:
    out, result = dagger
    rounds = result["dagger"]
    assert json.loads((out / "dagger.json").read_text()) == rounds
    assert [row["round"] for row in rounds["rounds"]] == [0, 1, 2]
    heldout = json.loads((out / "dagger" / "heldout" / "results.json").read_text())
    for row in rounds["rounds"]:
        assert row["closed_loop"] == heldout[Path(row["run"]).name]
    drives = [out / "dagger" / f"round-{r}" / "data-town-2" for r in (1, 2)]
    plan_train, plan_test = out / "data" / "train", out / "data" / "test"
    for r in (1, 2):
        folder = out / "dagger" / f"round-{r}"
        # Driven in the training town only, by the last round's policy.
        record = json.loads((folder / "drives-town-2" / "drive.json").read_text())
        assert record["config"]["town"] == 2
        assert [p["name"] for p in record["policies"]] == [["SV-seed0", "round-1"][r - 1]]
        # The aggregate: the plan's training data and every round's drives so far, once each.
        manifest = read_manifest(folder / "shards")
        exported = [plan_train, *drives[:r]]
        assert [d["path"] for d in manifest.data["datasets"]["train"]] == [
            str(p.resolve()) for p in exported
        ]
        assert [d["path"] for d in manifest.data["datasets"]["test"]] == [str(plan_test.resolve())]
    held = json.loads((out / "dagger" / "heldout" / "drive.json").read_text())
    assert held["config"]["town"] == 1000 and not list((out / "dagger").rglob("heldout/**/*.mcap"))

    shards = out / "dagger" / "round-2" / "shards"
    samples = [
        s
        for split in ("train", "val")
        for s in ShardDataset(shards, split, cameras=[], weighted=False, shuffle=False)
    ]
    keys = [(int(s["episode"]), int(s["frame"])) for s in samples]
    assert len(set(keys)) == len(keys)  # no frame twice
    manifest = read_manifest(shards)
    assert len(keys) == manifest.rows("train") + manifest.rows("val")
    # The weights as documented: a frame's balance weight, three times within 3 s of a
    # takeover; the frames the policy drove carry the expert's steering as their targets.
    offsets = _episode_offsets([plan_train, *drives])
    checked = relabelled = 0
    for s in samples:
        episode = int(s["episode"])
        first, frames = next((f, d) for f, d in reversed(offsets) if episode >= f)
        mine = frames[frames["episode"] == episode - first].set_index("frame")
        frame = mine.loc[int(s["frame"])]
        codes = mine["intervention"] if "intervention" in mine else pd.Series(-1, mine.index)
        taken = mine.loc[codes >= 0, "timestamp_ns"].to_numpy()
        near = bool((np.abs(taken - frame["timestamp_ns"]) <= 3e9).any())
        assert float(s["weight"]) == pytest.approx(frame["weight"] * (3.0 if near else 1.0))
        if int(s["engaged"]) == 1:
            steering = s["targets"][1].numpy()
            assert steering == pytest.approx(np.full(steering.shape, frame["expert_steering"]))
            relabelled += 1
        checked += near
    assert relabelled == manifest.data["policy_frames"]["train_and_val"]["relabelled"] > 0
    assert checked == manifest.data["policy_frames"]["train_and_val"]["near_takeover"] > 0
    report = (out / "report.md").read_text()
    assert "## Learning from interventions (DAgger)" in report
    assert f"After the last round: {rounds['verdict']}." in report
    assert (out / "dagger.png").stat().st_size > 0


@pytest.mark.slow  # the dagger fixture, as above
def test_each_round_has_an_expert_only_control_of_as_many_rows_and_steps(
    dagger: tuple[Path, dict],
) -> None:
    out, result = dagger
    rounds, controls = result["dagger"]["rounds"], result["dagger"]["controls"]
    assert [row["round"] for row in controls] == [0, 1, 2] and controls[0] == rounds[0]
    heldout = json.loads((out / "dagger" / "heldout" / "results.json").read_text())
    assert {"round-1", "round-2", "control-1", "control-2"} <= set(heldout)
    plan_train = out / "data" / "train"
    for r in (1, 2):
        mine, theirs = out / "dagger" / f"round-{r}", out / "dagger" / f"control-{r}"
        policy = json.loads((mine / "drives-town-2" / "drive.json").read_text())
        expert = json.loads((theirs / "drives-town-2" / "drive.json").read_text())
        # The same towns and attempts, on the training drives' route odds (synth's 0.5), the
        # expert's cameras at the policy's size.
        assert expert["config"]["camera_size"] == policy["policies"][0]["size"] == [64, 36]
        assert {**policy["config"], "camera_size": [64, 36]} == expert["config"]
        assert expert["config"]["turn_share"] == 0.5
        assert [p["name"] for p in expert["policies"]] == ["expert"]
        # Each of the expert's attempts logged for as long as the round's policy drove it.
        driven = mine / "drives-town-2" / "attempts" / policy["policies"][0]["name"]
        seconds = {
            p.stem: json.loads(p.read_text())["result"]["seconds"] for p in driven.glob("*.json")
        }
        assert expert["log_seconds"] == seconds and len(seconds) == 4
        # The aggregate: the plan's data and every control's expert drives so far, once each.
        manifest = read_manifest(theirs / "shards")
        exported = [
            plan_train,
            *(out / "dagger" / f"control-{k}" / "data-town-2" for k in range(1, r + 1)),
        ]
        assert [d["path"] for d in manifest.data["datasets"]["train"]] == [
            str(p.resolve()) for p in exported
        ]
        row, check = rounds[r], controls[r]
        total = {
            k: sum(v.values()) for k, v in (("round", row["rows"]), ("control", check["rows"]))
        }
        assert abs(total["control"] - total["round"]) <= 0.05 * total["round"]
        # The same recipe: continued from the last control, for as many steps.
        runs = out / "dagger" / "runs"
        record, control = (
            json.loads((runs / f"{name}-{r}" / "run.json").read_text())
            for name in ("round", "control")
        )
        assert record["config"]["steps"] == control["config"]["steps"]
        assert check["closed_loop"] == heldout[f"control-{r}"]
    report = (out / "report.md").read_text()
    assert "| control 2 |" in report and result["dagger"]["control_verdict"] in report


def _rate(value: float | None, low: float, high: float | None) -> dict:
    return {"value": value, "low": low, "high": high}


def test_a_finding_is_reproduced_only_when_the_intervals_part() -> None:
    far, near = _rate(222, 170, 290), _rate(30, 18, 48)
    assert interval_verdict(far, near).startswith("reproduced")
    assert interval_verdict(_rate(120, 60, 210), _rate(90, 45, 170)).startswith("same direction")
    assert interval_verdict(near, far) == "not reproduced"
    assert interval_verdict(_rate(None, 400, None), near).startswith("reproduced")  # none in 1.5 km
    assert interval_verdict(_rate(None, 400, None), _rate(None, 300, None)).startswith("cannot")
    assert interval_verdict(_rate(None, None, None), near).startswith("cannot be judged")


def test_the_data_quantity_finding_reads_the_trend() -> None:
    def trend(means: list[float], std: float) -> dict:
        fractions = (0.25, 0.5, 0.75, 1.0)
        return {
            str(f): {"fraction": f, "m_per_intervention": {"mean": m, "std": std}}
            for f, m in zip(fractions, means, strict=True)
        }

    def finding(means: list[float], std: float) -> str:
        (line,) = findings({}, trend(means, std))
        return line

    assert "reproduced (rising" in finding([44, 67, 154, 222], 10)
    assert "same direction" in finding([44, 67, 154, 222], 100)  # the ends within their s.d.
    assert "same direction" in finding([44, 80, 67, 222], 10)  # not rising at every step
    assert "not reproduced" in finding([222, 154, 67, 44], 10)


def test_the_turn_finding_reads_the_turns_taken() -> None:
    def score(left: tuple[int, int], right: tuple[int, int]) -> dict:
        side = {
            name: {"rate": k / n if n else None, "n": n}
            for name, (k, n) in zip(("left", "right"), (left, right), strict=True)
        }
        return {"success": side}

    def finding(sv: dict, mv: dict) -> str:
        (line,) = findings({"SV": sv, "MV": mv}, {})
        return line

    assert "reproduced (the 95 %" in finding(score((1, 5), (1, 5)), score((5, 5), (4, 5)))
    assert "same direction" in finding(score((3, 5), (3, 5)), score((4, 5), (4, 5)))
    assert "not reproduced" in finding(score((4, 5), (4, 5)), score((3, 5), (3, 5)))
    assert "a policy reached no turn" in finding(score((0, 0), (0, 0)), score((4, 5), (4, 5)))
    assert "here MV 80 % [49, 94] (n=10)" in finding(score((3, 5), (3, 5)), score((4, 5), (4, 5)))


def test_the_disobeyed_navigation_finding_counts_the_turns_that_gave_none() -> None:
    """Fig. 5b's finding: the share of the turns a policy reached (left and right) at which no
    disobeyed-navigation intervention was called; MV's against SV's."""

    def score(turns: int, disobeyed: tuple[int, int]) -> dict:
        side = {"rate": 0.5, "n": turns // 2}
        kinds = {"disobeyed_navigation": 0, "failed_manoeuvre": 3}
        by_command = {
            "straight": {**kinds, "disobeyed_navigation": 7},  # not at a turn: not counted
            "left": {**kinds, "disobeyed_navigation": disobeyed[0]},
            "right": {**kinds, "disobeyed_navigation": disobeyed[1]},
        }
        return {
            "success": {"left": side, "right": side},
            "interventions": {"by_command": by_command},
        }

    def finding(sv: dict, mv: dict) -> str:
        (line,) = (f for f in findings({"SV": sv, "MV": mv}, {}) if "disobeyed" in f)
        return line

    assert "reproduced (the 95 %" in finding(score(20, (6, 4)), score(20, (0, 0)))
    assert "here MV 100 % [84, 100] (n=20) against SV 50 % [30, 70] (n=20)" in finding(
        score(20, (6, 4)), score(20, (0, 0))
    )
    assert "same direction" in finding(score(10, (1, 1)), score(10, (0, 0)))
    assert "not reproduced" in finding(score(10, (0, 0)), score(10, (1, 1)))
    assert "a policy reached no turn" in finding(score(0, (0, 0)), score(10, (0, 0)))


def test_the_stop_finding_reads_the_stops_behind_the_pace_car() -> None:
    def score(stops: int, n: int) -> dict:
        return {"success": {"stop_car": {"rate": stops / n if n else None, "n": n}}}

    def finding(sv: dict, mvf: dict) -> str:
        (line,) = findings({"SV": sv, "MVF": mvf}, {})
        return line

    assert "reproduced (the 95 %" in finding(score(4, 20), score(18, 20))
    assert "same direction" in finding(score(10, 16), score(13, 16))  # the paper's 65 and 81 %
    assert "not reproduced" in finding(score(13, 16), score(10, 16))
    assert "a policy met no stop behind the car" in finding(score(0, 0), score(3, 4))
    assert "here MVF 81 % [57, 93] (n=16) against SV 62 % [39, 82] (n=16)" in finding(
        score(10, 16), score(13, 16)
    )


def test_the_success_rate_findings_pool_every_seeds_outcomes() -> None:
    """With [table1] seeds, MV against SV (turns) and MVF against SV (stops) sum the seeds'
    outcomes: 3 of 5 and 5 of 5 turns make 8 of 10, each seed's rate after the pooled one."""

    def score(turns: tuple[int, int], stops: tuple[int, int]) -> dict:
        def rate(k: int, n: int) -> dict:
            return {"rate": k / n if n else None, "n": n}

        side = rate(*turns)
        return {"success": {"left": side, "right": rate(0, 0), "stop_car": rate(*stops)}}

    first = {"SV": score((1, 5), (1, 5)), "MV": score((3, 5), (0, 0)), "MVF": score((0, 0), (2, 5))}
    pooled = {
        "SV": [first["SV"], score((2, 5), (2, 5))],
        "MV": [first["MV"], score((5, 5), (0, 0))],
        "MVF": [first["MVF"], score((0, 0), (5, 5))],
    }
    turns, stops = (
        next(f for f in findings(first, {}, pooled) if f.startswith(start))
        for start in ("MV takes turns", "MVF stops")
    )
    assert "here MV 80 % [49, 94] (n=10; by seed 60 %, 100 %)" in turns
    assert "against SV 30 % [11, 60] (n=10; by seed 20 %, 40 %)" in turns
    assert "same direction, within noise" in turns  # 49 % against 60 %: the intervals overlap
    assert "here MVF 70 % [40, 89] (n=10; by seed 40 %, 100 %)" in stops
    # Table 1's runs alone: the first seed's outcomes, no seed's figure after them.
    alone = next(f for f in findings(first, {}) if f.startswith("MV takes turns"))
    assert "here MV 60 % [23, 88] (n=5) against SV 20 % [4, 62] (n=5)" in alone
