"""The chain of stages (pipelines/chain.py): a step whose record matches is current and is not
done again, one made from other inputs is refused in one line, a fresh chain makes it again,
and the same inputs give the same bytes."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest
from safetensors.torch import load_file

from drivelog.config import ExportConfig, SynthConfig, TrainConfig
from drivelog.errors import DrivelogError
from drivelog.runs import final_model
from pipelines.chain import Chain
from pipelines.config import PretrainConfig

DRIVE = SynthConfig(minutes=0.3, seed=0, camera_width=64, camera_height=36, labels=True)
EXPORT = ExportConfig(val_fraction=0.0, shard_mb=1)
PRETRAIN = PretrainConfig(steps=2, batch_size=4, width=0.125, workers=0)
TRAIN = TrainConfig(steps=10, batch_size=8, width=0.125, log_every=5, val_every=10)


def _made(chain: Chain, root: Path) -> dict[str, Path]:
    """logs → dataset → shards → perception → features → a 10-step run, into ROOT."""
    drive = chain.logs(root / "d.mcap", DRIVE)
    chain.dataset([drive.log], drive.profile, root / "ds")
    chain.shards([root / "ds"], root / "shards", [], EXPORT)
    chain.perception([root / "ds"], root / "w.safetensors", PRETRAIN)
    chain.features(root / "shards", root / "w.safetensors", PRETRAIN.width)
    run = chain.run(root / "shards", root / "run", TRAIN, perception=root / "w.safetensors")
    return {"log": drive.log, "shards": root / "shards", "run": run}


def _stamps(*paths: Path) -> list[int]:
    return [p.stat().st_mtime_ns for p in paths]


def test_a_current_step_is_not_done_again_and_one_made_otherwise_is_refused(
    tmp_path: Path,
) -> None:
    chain = Chain(advice="give another --out")
    made = _made(chain, tmp_path)
    manifest = made["shards"] / "manifest.json"
    weights, model = tmp_path / "w.safetensors", final_model(made["run"])
    before = _stamps(made["log"], manifest, weights, model)
    again = _made(chain, tmp_path)
    assert again == made and _stamps(made["log"], manifest, weights, model) == before

    other_export = replace(EXPORT, horizon_s=0.5)
    with pytest.raises(DrivelogError, match="made from other inputs or settings; give another"):
        chain.shards([tmp_path / "ds"], made["shards"], [], other_export)
    with pytest.raises(DrivelogError, match="made from other inputs or settings; give another"):
        chain.perception([tmp_path / "ds"], weights, replace(PRETRAIN, steps=3))
    with pytest.raises(DrivelogError, match="another configuration"):
        chain.run(made["shards"], made["run"], replace(TRAIN, steps=12), perception=weights)
    assert _stamps(made["log"], manifest, weights, model) == before

    # A log is made again whenever its record does not match: nothing trains on a log itself.
    chain.logs(made["log"], replace(DRIVE, seed=1))
    assert _stamps(made["log"])[0] != before[0]


def test_a_fresh_chain_makes_every_step_again(tmp_path: Path) -> None:
    made = _made(Chain(), tmp_path)
    weights, model = tmp_path / "w.safetensors", final_model(made["run"])
    before = _stamps(made["log"], made["shards"] / "manifest.json", weights, model)
    _made(Chain(fresh=True), tmp_path)
    after = _stamps(made["log"], made["shards"] / "manifest.json", weights, model)
    assert all(a != b for a, b in zip(after, before, strict=True))


def test_the_same_inputs_give_the_same_bytes(tmp_path: Path) -> None:
    """The small chain twice, in two folders: the same log, shards and trained weights."""
    first, second = (_made(Chain(), tmp_path / name) for name in ("a", "b"))
    assert first["log"].read_bytes() == second["log"].read_bytes()
    shards = sorted(p.relative_to(first["shards"]) for p in first["shards"].rglob("*.parquet"))
    assert shards and all(
        (first["shards"] / s).read_bytes() == (second["shards"] / s).read_bytes() for s in shards
    )
    weights = [load_file(final_model(made["run"])) for made in (first, second)]
    assert weights[0].keys() == weights[1].keys()
    assert all(weights[0][k].equal(weights[1][k]) for k in weights[0])
