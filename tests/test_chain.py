"""The chain of stages (pipelines/chain.py): a step whose record matches is current and is not
done again, one made from other inputs is refused in one line, a fresh chain makes it again,
and the same inputs give the same bytes."""

from __future__ import annotations

import shutil
from dataclasses import replace
from pathlib import Path

import pytest

from drivelog.config import ExportConfig, SynthConfig, TrainConfig
from drivelog.errors import DrivelogError
from drivelog.model import ModelConfig
from drivelog.runs import final_model
from drivelog.trainer import pretrain_checkpoint
from pipelines.chain import Chain, RunSpec
from pipelines.config import PretrainConfig
from pipelines.pretrain import run_pretrain
from pipelines.pretrain_flow import run_pretrain_flow

DRIVE = SynthConfig(minutes=0.3, seed=0, camera_size=(64, 36), labels=True)
EXPORT = ExportConfig(val_fraction=0.0, shard_mb=1)
PRETRAIN = PretrainConfig(steps=2, batch_size=4, channel_scale=0.125, workers=0)
TRAIN = TrainConfig(steps=10, batch_size=8, channel_scale=0.125, log_every=5, val_every=10)


def _made(chain: Chain, root: Path) -> dict[str, Path]:
    """logs → dataset → shards → perception → features → a 10-step run, into ROOT."""
    drive = chain.logs(root / "d.mcap", DRIVE)
    chain.dataset([drive.log], drive.profile, root / "ds")
    chain.shards([root / "ds"], root / "shards", [], EXPORT)
    chain.perception([root / "ds"], root / "w.safetensors", PRETRAIN)
    cameras = list(ModelConfig(kind=TRAIN.model).cameras)
    chain.features(root / "shards", root / "w.safetensors", PRETRAIN.channel_scale, cameras)
    run = chain.run(root / "shards", root / "run", TRAIN, perception=root / "w.safetensors")
    return {"log": drive.log, "shards": root / "shards", "run": run}


def _stamps(*paths: Path) -> list[int]:
    return [p.stat().st_mtime_ns for p in paths]


@pytest.fixture(scope="module")
def made(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return _made(Chain(), tmp_path_factory.mktemp("chain"))


def _outputs(made: dict[str, Path]) -> list[Path]:
    root = made["shards"].parent
    return [
        made["log"],
        made["shards"] / "manifest.json",
        root / "w.safetensors",
        final_model(made["run"]),
    ]


def test_a_current_step_is_not_done_again_and_one_made_otherwise_is_refused(
    made: dict[str, Path],
) -> None:
    chain, root = Chain(advice="give another --out"), made["shards"].parent
    before = _stamps(*_outputs(made))
    assert _made(chain, root) == made and _stamps(*_outputs(made)) == before
    weights = root / "w.safetensors"
    other_export = replace(EXPORT, horizon_s=0.5)
    with pytest.raises(DrivelogError, match="made from other inputs or settings; give another"):
        chain.shards([root / "ds"], made["shards"], [], other_export)
    with pytest.raises(DrivelogError, match="made from other inputs or settings; give another"):
        chain.perception([root / "ds"], weights, replace(PRETRAIN, steps=3))
    with pytest.raises(DrivelogError, match="another configuration"):
        chain.run(made["shards"], made["run"], replace(TRAIN, steps=12), perception=weights)
    assert _stamps(*_outputs(made)) == before


@pytest.mark.parametrize("kind", ["perception", "flow"])
def test_an_interrupted_pretraining_goes_on_from_its_checkpoint(
    made: dict[str, Path], tmp_path: Path, kind: str
) -> None:
    """A plan stopped during a pretraining continues it (the same bytes as a run straight
    through), as its runs continue theirs."""
    dataset, cfg = [made["shards"].parent / "ds"], replace(PRETRAIN, steps=4, batch_size=2)
    pretrain = run_pretrain_flow if kind == "flow" else run_pretrain
    straight, stopped = tmp_path / "straight.safetensors", tmp_path / "stopped.safetensors"
    options = {"heldout": dataset} if kind == "flow" else {}
    pretrain(dataset, straight, cfg, echo=lambda _: None, **options)  # type: ignore[operator]
    pretrain(dataset, stopped, cfg, echo=lambda _: None, stop_after=2)  # type: ignore[operator]
    assert pretrain_checkpoint(stopped).is_file()
    if kind == "flow":
        Chain().flow(dataset, stopped, cfg, dataset)
    else:
        Chain().perception(dataset, stopped, cfg)
    assert stopped.read_bytes() == straight.read_bytes()
    assert not pretrain_checkpoint(stopped).exists()
    # The checkpoint is read, not written over: one of another configuration is refused.
    other = tmp_path / "other.safetensors"
    pretrain(dataset, other, replace(cfg, seed=1), echo=lambda _: None, stop_after=1, **options)  # type: ignore[operator]
    with pytest.raises(DrivelogError, match="another configuration or other data"):
        if kind == "flow":
            Chain().flow(dataset, other, cfg, dataset)
        else:
            Chain().perception(dataset, other, cfg)
    assert pretrain_checkpoint(other).is_file()


def test_runs_trained_at_once_go_on_past_one_that_fails_and_name_it(
    made: dict[str, Path], tmp_path: Path
) -> None:
    weights = made["shards"].parent / "w.safetensors"
    refused = RunSpec(made["shards"], made["run"], replace(TRAIN, steps=12), perception=weights)
    fresh = RunSpec(made["shards"], tmp_path / "new", replace(TRAIN, seed=5), perception=weights)
    lines: list[str] = []
    with pytest.raises(DrivelogError) as raised:
        Chain(echo=lines.append).runs([refused, fresh])
    assert str(raised.value).startswith(f"{made['run']}: DrivelogError: ")
    assert "another configuration" in str(raised.value)
    assert len(lines) == 1 and lines[0].endswith("/2] trained new")
    assert final_model(tmp_path / "new").is_file()


def test_a_log_is_made_again_whenever_its_record_does_not_match(tmp_path: Path) -> None:
    """Nothing trains on a log itself: a log of other settings is simply made again."""
    short = replace(DRIVE, minutes=0.1)
    log = Chain().logs(tmp_path / "d.mcap", short).log
    first = log.read_bytes()
    assert Chain().logs(log, short).messages is None  # current: the earlier run's
    Chain().logs(log, replace(short, seed=1))
    assert log.read_bytes() != first


def test_a_fresh_chain_makes_every_step_again_to_the_same_bytes(
    made: dict[str, Path], tmp_path: Path
) -> None:
    """Every output written anew, and the same inputs give the same log, shards and weights."""
    root = made["shards"].parent
    shutil.copytree(root, tmp_path / "copy")  # with its times
    copy = {name: tmp_path / "copy" / path.relative_to(root) for name, path in made.items()}
    before = _stamps(*_outputs(copy))
    _made(Chain(fresh=True), tmp_path / "copy")
    assert all(a != b for a, b in zip(_stamps(*_outputs(copy)), before, strict=True))
    assert made["log"].read_bytes() == copy["log"].read_bytes()
    shards = sorted(p.relative_to(made["shards"]) for p in made["shards"].rglob("*.parquet"))
    assert shards and all(
        (made["shards"] / s).read_bytes() == (copy["shards"] / s).read_bytes() for s in shards
    )
    assert final_model(made["run"]).read_bytes() == final_model(copy["run"]).read_bytes()
