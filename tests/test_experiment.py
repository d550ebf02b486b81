"""`drivelog experiment`: every variant trained, evaluated and reported; resumable."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from cli.main import main
from drivelog.errors import DrivelogError
from pipelines.config import PLANS
from pipelines.experiment import VARIANTS, load_plan, run_experiment, run_name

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
width = 0.125
pretrain_steps = 2
fine_tune_steps = 2
[trend]
seeds = [0, 1]
"""


@pytest.fixture(scope="module")
def experiment(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    """Thirteen runs of a micro plan: about 35 s on two cores."""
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


def test_a_second_run_trains_nothing_again(experiment: tuple[Path, dict]) -> None:
    out, _ = experiment
    before = {p: p.stat().st_mtime_ns for p in (out / "runs").glob("*/model.safetensors")}
    run_experiment(out.parent / "micro.toml", out, lambda _: None)
    after = {p: p.stat().st_mtime_ns for p in (out / "runs").glob("*/model.safetensors")}
    assert before == after and len(before) == 13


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


@pytest.mark.slow
def test_the_small_plan_runs_end_to_end(tmp_path: Path) -> None:
    """The CPU plan as shipped: about 8.5 minutes on two cores."""
    result = run_experiment(PLANS / "small.toml", tmp_path, lambda _: None)
    assert list(result["table1"]) == [*VARIANTS, "constant"]
    report = (tmp_path / "report.md").read_text()
    assert all(f"| {variant} | all |" in report for variant in VARIANTS)
    assert "## SV against SVE2E" in report
    sv, e2e = (result["table1"][v]["steering"]["balanced_mae"] for v in ("SV", "SVE2E"))
    assert sv < e2e
