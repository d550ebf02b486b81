"""`drivelog evaluate` and `drivelog view`: the metrics by hand, the table, and the recordings."""

from __future__ import annotations

import csv
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from cli.main import main
from drivelog import atomic
from drivelog.config import TrainConfig
from drivelog.evaluate import errors, open_loop_metrics
from drivelog.runs import evaluation_files
from pipelines.train import run_train
from tests.conftest import entities

QUIET = {"echo": lambda _: None}


def table(**columns: list[float]) -> pd.DataFrame:
    return pd.DataFrame(columns)


def four_frames() -> pd.DataFrame:
    """Steering errors 0.1, 0.2, 0.3, 0.4 and speed errors 1, 0, 0, 1, weights 1, 1, 2, 4."""
    return table(
        weight=[1, 1, 2, 4],
        steering=[0.0, 0.0, 0.0, 0.0],
        predicted_steering=[0.1, -0.2, 0.3, -0.4],
        speed=[5.0, 5.0, 5.0, 5.0],
        predicted_speed=[6.0, 5.0, 5.0, 4.0],
    )


def test_balanced_mae_by_hand() -> None:
    # Steering: MAE = 1.0 / 4 = 0.25; balanced = (0.1 + 0.2 + 0.6 + 1.6) / 8 = 2.5 / 8 = 0.3125.
    # Speed: MAE 0.5; balanced (1 + 0 + 0 + 4) / 8 = 0.625.
    t = four_frames()
    out = errors(t)
    assert out["steering"]["mae"] == pytest.approx(0.25)
    assert out["steering"]["balanced_mae"] == pytest.approx(0.3125)
    assert out["speed"]["mae"] == pytest.approx(0.5)
    assert out["speed"]["balanced_mae"] == pytest.approx(0.625)


def test_metrics_per_command_and_for_lane_following() -> None:
    t = table(
        weight=[1, 1, 1, 3],
        command=[0, 0, 1, 2],
        manoeuvre=[-1, 4, 4, 5],
        steering=[0.0, 0.0, 0.0, 0.0],
        predicted_steering=[0.1, 0.3, 0.5, 0.7],
        speed=[0.0] * 4,
        predicted_speed=[0.0] * 4,
    )
    m = open_loop_metrics(t)
    assert m["frames"] == 4
    assert m["commands"]["straight"]["frames"] == 2
    assert m["commands"]["straight"]["steering"]["mae"] == pytest.approx(0.2)
    assert m["commands"]["left"]["steering"]["mae"] == pytest.approx(0.5)
    assert m["commands"]["right"]["steering"]["balanced_mae"] == pytest.approx(0.7)
    # Lane following: only the frame outside every manoeuvre (a straight-through junction
    # frame, manoeuvre 4 with command straight, is not lane following).
    assert m["lane_following"]["frames"] == 1
    assert m["lane_following"]["steering"]["mae"] == pytest.approx(0.1)
    assert m["steering"]["balanced_mae"] == pytest.approx((0.1 + 0.3 + 0.5 + 2.1) / 6)


def test_one_mae_per_model_in_units_of_the_training_std() -> None:
    """The paper's Table 1 gives one MAE and one Bal-MAE per model: each signal's error over
    its training std, averaged over speed and steering. Four frames: speed MAE 0.5 and
    balanced 0.625 over a std of 2; steering 0.25 and 0.3125 over 0.5."""
    t = four_frames()
    scale = {"speed": 2.0, "steering": 0.5}
    combined = errors(t, scale)["combined"]
    assert combined["mae"] == pytest.approx((0.5 / 2 + 0.25 / 0.5) / 2)
    assert combined["balanced_mae"] == pytest.approx((0.625 / 2 + 0.3125 / 0.5) / 2)
    # The referee: the expert scores 0; predicting one signal's mean off by one std scores 1/2.
    expert = t.assign(predicted_steering=t["steering"], predicted_speed=t["speed"])
    assert errors(expert, scale)["combined"] == {"mae": 0.0, "balanced_mae": 0.0}
    off = expert.assign(predicted_speed=t["speed"] + 2.0)
    assert errors(off, scale)["combined"] == {"mae": 0.5, "balanced_mae": 0.5}
    assert "combined" not in errors(t) and errors(t.iloc[:0], scale)["combined"]["mae"] is None


@pytest.fixture(scope="module")
def runs(training_shards: Path, tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    root = tmp_path_factory.mktemp("runs")
    tiny = {"channel_scale": 0.125, "batch_size": 8, "checkpoint_every": 10**6, "val_every": 10**6}
    run_train(training_shards, root / "sv", TrainConfig(steps=20, **tiny), **QUIET)
    mvf = TrainConfig(model="mvf", steps=3, **tiny)
    run_train(training_shards, root / "mvf", mvf, flow_weights="random", **QUIET)
    return [root / "sv", root / "mvf"]


def test_evaluate_json_gives_table_1s_columns(
    runs: list[Path], training_shards: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["evaluate", str(runs[0]), "--shards", str(training_shards), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for signal in ("speed", "steering"):
        assert set(out[signal]) == {"mae", "balanced_mae"}
        assert out["constant"][signal]["mae"] > 0
    manifest = json.loads((training_shards / "manifest.json").read_text())
    assert out["frames"] == manifest["splits"]["test"]["rows"]
    assert set(out["commands"]) == {"straight", "left", "right"}
    assert sum(c["frames"] for c in out["commands"].values()) == out["frames"]
    # The numbers are recomputable from the predictions the run keeps.
    metrics_path, predictions_path = evaluation_files(runs[0], "test")
    predictions = pd.read_parquet(predictions_path)
    assert open_loop_metrics(predictions)["steering"] == pytest.approx(out["steering"])
    assert json.loads(metrics_path.read_text())["steering"] == out["steering"]
    # One MAE per model, in the training split's units, the constant's in the same ones.
    assert out["weights"] == "balance" and out["constant"]["scale"] == out["scale"]
    for kind in ("mae", "balanced_mae"):
        units = [out[s][kind] / out["scale"][s] for s in ("speed", "steering")]
        assert out["combined"][kind] == pytest.approx(np.mean(units))
    assert open_loop_metrics(predictions, out["scale"])["combined"] == pytest.approx(
        out["combined"]
    )


def test_a_split_without_balance_weights_is_refused_unless_unweighted(
    runs: list[Path], training_shards: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Shards whose test datasets never went through balance (export fills weight 1 and counts
    the frames in the manifest): their balanced MAE would silently be the MAE."""
    shards = Path(shutil.copytree(training_shards, tmp_path / "shards"))
    manifest = json.loads((shards / "manifest.json").read_text())
    manifest["filled_defaults"]["test"]["weight"] = manifest["splits"]["test"]["rows"]
    (shards / "manifest.json").write_text(json.dumps(manifest))
    args = ["evaluate", str(runs[0]), "--shards", str(shards)]
    assert main(args) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "have no balance weight" in err and "--unweighted" in err
    assert main([*args, "--unweighted"]) == 0
    assert "unweighted: the split has no balance weights" in capsys.readouterr().out
    assert main([*args, "--unweighted", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["weights"] == out["constant"]["weights"] == "unweighted"


def test_several_runs_side_by_side_with_csv(
    runs: list[Path], training_shards: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    report = tmp_path / "table.csv"
    args = ["evaluate", *map(str, runs), "--shards", str(training_shards), "--csv", str(report)]
    assert main(args) == 0
    printed = capsys.readouterr().out
    for run in runs:
        assert re.search(rf"^{re.escape(str(run))}\s+all\s+\d+", printed, re.M)
    assert "constant (train mean)" in printed
    rows = list(csv.DictReader(report.open()))
    assert len(rows) == 3 * 5  # two runs and the baseline; all, 3 commands, lane following
    assert {r["subset"] for r in rows} == {"all", "straight", "left", "right", "lane_following"}


def test_evaluate_errors_are_one_line(
    runs: list[Path], training_shards: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["evaluate", str(tmp_path), "--shards", str(training_shards)]) == 1
    assert "no model.safetensors" in capsys.readouterr().err
    assert main(["evaluate", str(runs[0]), "--shards", str(training_shards), "--split", "x"]) == 1
    assert "no rows in split 'x'" in capsys.readouterr().err


def test_a_run_that_another_process_writes_is_not_evaluated(
    runs: list[Path], training_shards: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    before = sorted((runs[1] / "eval").glob("*")) if (runs[1] / "eval").exists() else []
    with atomic.sole_writer(runs[1], "train"):  # as while `drivelog train --resume` runs
        assert main(["evaluate", *map(str, runs), "--shards", str(training_shards)]) == 1
    assert capsys.readouterr().err.splitlines() == [
        f"drivelog evaluate: error: {runs[1]}: another drivelog process is writing to it; "
        "wait until it ends, or give evaluate another output"
    ]
    after = sorted((runs[1] / "eval").glob("*")) if (runs[1] / "eval").exists() else []
    assert after == before


def test_a_dataset_recording_verifies_and_holds_every_entity(
    training_shards: Path, tmp_path: Path
) -> None:
    dataset = training_shards.parent / "train"
    out = tmp_path / "dataset.rrd"
    assert main(["view", str(dataset), "--save", str(out)]) == 0
    found = entities(out)
    expected = {f"/cameras/{c}" for c in ("front", "left", "right")}
    expected |= {f"/signals/{s}" for s in ("speed", "steering", "throttle", "brake")}
    expected |= {"/route/command", "/route/manoeuvre", "/route/events", "/balance/weight"}
    expected |= {"/map/track", "/map/position"}
    assert expected <= found


def test_a_run_recording_shows_the_plans_against_the_expert(
    training_shards: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "run"
    cfg = TrainConfig(steps=2, channel_scale=0.125, batch_size=4, val_every=10**6)
    run_train(training_shards, run, cfg, **QUIET)
    assert main(["view", str(run)]) == 1
    assert "run drivelog evaluate" in capsys.readouterr().err
    assert main(["evaluate", str(run), "--shards", str(training_shards)]) == 0
    assert main(["view", str(run)]) == 0
    found = entities(run / "view.rrd")
    for signal in ("speed", "steering"):
        assert {f"/plan/{signal}/{k}" for k in ("expert", "predicted", "horizon")} <= found
    assert "/cameras/front" in found


def test_a_log_recording_shows_its_cameras_and_track(training_shards: Path, tmp_path: Path) -> None:
    log = training_shards.parent / "11.mcap"
    out = tmp_path / "log.rrd"
    assert main(["view", str(log), "--save", str(out)]) == 0
    found = entities(out)
    assert {"/map/track", "/map/position"} <= found
    assert len([e for e in found if e.startswith("/cameras/")]) == 3


def test_view_of_nothing_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["view", str(tmp_path / "missing")]) == 1
    assert "no such log, dataset or run" in capsys.readouterr().err
    assert not np.any([p.suffix == ".rrd" for p in tmp_path.iterdir()])


def test_an_mvf_run_recording_shows_its_learned_flow_beside_dis(
    runs: list[Path], training_shards: Path
) -> None:
    mvf = runs[1]
    assert main(["evaluate", str(mvf), "--shards", str(training_shards)]) == 0
    assert main(["view", str(mvf)]) == 0
    assert {"/flow/learned", "/flow/dis", "/cameras/front"} <= entities(mvf / "view.rrd")
