"""Stale is never silent (issue 36, item 1): a later stage made from a dataset before it was
ingested again is named by ingest, refused by export, and shards made from a dataset that
changed since are refused by train, each in one line naming the command to run."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest

from cli.main import main
from drivelog.config import ExportConfig, RouteConfig, TrainConfig
from drivelog.errors import DrivelogError
from pipelines.balance import run_balance
from pipelines.config import BalanceConfig
from pipelines.export import run_export
from pipelines.ingest import IngestConfig, run_ingest
from pipelines.routes import run_routes
from pipelines.synth import SynthOutputs
from pipelines.train import run_train

ONE = IngestConfig(workers=1)


def annotated(synth: dict[str, SynthOutputs], out: Path, logs: tuple[str, ...] = ("mcap",)) -> Path:
    run_ingest([synth[k].log for k in logs], synth["mcap"].profile, out, ONE)
    run_routes(out)
    run_balance(out)
    return out


def test_a_reingest_that_changes_the_dataset_names_its_stale_stages(
    synth_logs: dict[str, SynthOutputs], tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    out = annotated(synth_logs, tmp_path / "ds")
    caplog.set_level(logging.WARNING)
    run_ingest([synth_logs["mcap"].log], synth_logs["mcap"].profile, out, ONE)  # unchanged
    assert "stale" not in caplog.text
    run_ingest([synth_logs[k].log for k in ("mcap", "ros1")], synth_logs["mcap"].profile, out, ONE)
    assert (
        f"{out}: its route commands and weights were made before this ingest and are stale: run "
        f"drivelog annotate-routes {out} and then drivelog balance {out}"
    ) in caplog.text


def test_export_refuses_missing_or_stale_routes_and_balance(
    synth_logs: dict[str, SynthOutputs], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Export used to warn that routes.parquet was left out and write shards in which every
    frame was straight, of weight 1, with exit 0."""
    out = tmp_path / "ds"
    run_ingest([synth_logs["mcap"].log], synth_logs["mcap"].profile, out, ONE)
    with pytest.raises(DrivelogError) as err:
        run_export([out], tmp_path / "a")
    assert str(err.value) == (
        f"{out}: route commands: none (drivelog annotate-routes {out}); weights: none (drivelog "
        f"balance {out}); run what it names, or pass --allow-unannotated to export its frames "
        "as straight, of weight 1"
    )
    run_routes(out)
    with pytest.raises(DrivelogError, match=rf"^{out}: weights: none \(drivelog balance {out}\);"):
        run_export([out], tmp_path / "b")
    run_balance(out)
    run_export([out], tmp_path / "c")
    run_ingest([synth_logs[k].log for k in ("mcap", "ros1")], synth_logs["mcap"].profile, out, ONE)
    stale = rf"route commands: made before its last ingest \(drivelog annotate-routes {out}\)"
    with pytest.raises(DrivelogError, match=stale):
        run_export([out], tmp_path / "d")
    code = main(["export", str(out), "--out", str(tmp_path / "e")])
    err_lines = capsys.readouterr().err.splitlines()
    assert code == 1 and len(err_lines) == 1 and "--allow-unannotated" in err_lines[0]
    assert not (tmp_path / "e").exists()
    manifest = run_export([out], tmp_path / "f", cfg=ExportConfig(allow_unannotated=True))
    assert manifest.data["filled_defaults"]["train"]["command"] > 0  # as the user asked, counted


def test_train_refuses_shards_whose_dataset_changed_since_export(
    synth_logs: dict[str, SynthOutputs], tmp_path: Path
) -> None:
    out = annotated(synth_logs, tmp_path / "ds")
    shards = tmp_path / "shards"
    run_export([out], shards, cfg=ExportConfig(val_fraction=0))
    tiny = TrainConfig(steps=1, batch_size=4, channel_scale=0.125, workers=0, log_every=1)
    run_balance(out, BalanceConfig(steering_bins=4))  # weights of other bins
    with pytest.raises(DrivelogError, match=rf"made from {out.resolve()}, which was balanced"):
        run_train(shards, tmp_path / "run", tiny, echo=lambda _: None)
    run_ingest([synth_logs[k].log for k in ("mcap", "ros1")], synth_logs["mcap"].profile, out, ONE)
    with pytest.raises(DrivelogError, match="which was ingested and annotated and balanced again"):
        run_train(shards, tmp_path / "run", tiny, echo=lambda _: None)
    assert not (tmp_path / "run").exists()


def test_weights_balanced_within_commands_go_stale_with_the_commands(
    synth_logs: dict[str, SynthOutputs], tmp_path: Path
) -> None:
    out = tmp_path / "ds"
    run_ingest([synth_logs["mcap"].log], synth_logs["mcap"].profile, out, ONE)
    run_routes(out)
    run_balance(out, BalanceConfig(within="command"))
    run_export([out], tmp_path / "a")
    run_routes(out, cfg=RouteConfig(lookahead_m=5))  # the commands come on elsewhere now
    with pytest.raises(DrivelogError, match="weights: balanced within commands annotated again"):
        run_export([out], tmp_path / "b")
    record = run_balance(out, BalanceConfig(within="command"))  # balanced again: current
    assert record["config"]["routes_sha256"] is not None
    run_export([out], tmp_path / "c")


def test_training_without_a_validation_split_says_so(
    synth_logs: dict[str, SynthOutputs], tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """One drive gave an empty validation split, and train then logged no validation metrics
    without a word (issue 36)."""
    out = annotated(synth_logs, tmp_path / "ds")
    shards = tmp_path / "shards"
    run_export([out], shards, cfg=ExportConfig(val_fraction=0))
    caplog.set_level(logging.WARNING)
    tiny = TrainConfig(steps=1, batch_size=4, channel_scale=0.125, workers=0, log_every=1)
    run_train(shards, tmp_path / "run", tiny, echo=lambda _: None)
    assert f"{shards}: the validation split is empty" in caplog.text
