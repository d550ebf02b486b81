"""Datasets and shards at fsspec URLs: fsspec's local (file://) and memory filesystems."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from upath import UPath

from cli.main import main
from drivelog.dataset import open_dataset
from drivelog.errors import DrivelogError
from drivelog.loader import ShardDataset
from drivelog.storage import StoragePath, as_path
from pipelines.balance import run_balance
from pipelines.export import run_export
from pipelines.ingest import IngestConfig, run_ingest
from pipelines.routes import run_routes
from pipelines.synth import SynthOutputs
from tests.conftest import entities, files

ONE = IngestConfig(workers=1)
INGEST = ("dataset.json", "frames.parquet", "logs/")  # what ingest writes


def test_a_plain_path_stays_a_pathlib_path_and_a_url_becomes_a_upath() -> None:
    assert type(as_path("some/dataset")) is type(Path("some/dataset"))
    assert isinstance(as_path("memory://bucket/ds"), UPath)
    assert as_path("file:///tmp/ds").fs.protocol[0] == "file"


def test_a_url_whose_filesystem_is_not_installed_is_one_clear_error() -> None:
    with pytest.raises(DrivelogError, match="no filesystem for 'nosuchfs://'"):
        as_path("nosuchfs://bucket/ds")


def files_of_ingest(dataset: Path) -> dict[str, bytes]:
    """The files ingest wrote in a dataset, leaving out what later stages added."""
    return {k: v for k, v in files(dataset).items() if k.startswith(INGEST)}


@pytest.fixture(scope="module")
def local_pipeline(
    synth_logs: dict[str, SynthOutputs], tmp_path_factory: pytest.TempPathFactory
) -> tuple[Path, Path]:
    drive = synth_logs["mcap"]
    root = tmp_path_factory.mktemp("local")
    run_ingest([drive.log], drive.profile, root / "ds", ONE)
    run_routes(root / "ds")
    run_balance(root / "ds")
    run_export([root / "ds"], root / "shards")
    return root / "ds", root / "shards"


@pytest.mark.parametrize("scheme", ["file", "memory"])
def test_ingest_to_a_url_writes_the_same_bytes_as_to_a_folder(
    scheme: str,
    synth_logs: dict[str, SynthOutputs],
    local_pipeline: tuple[Path, Path],
    tmp_path: Path,
) -> None:
    drive = synth_logs["mcap"]
    url = f"file://{tmp_path}/ds" if scheme == "file" else f"memory://{tmp_path.name}/ds"
    run_ingest([drive.log], drive.profile, as_path(url), ONE)
    assert files(as_path(url)) == files_of_ingest(local_pipeline[0])


def test_every_stage_and_the_loader_work_on_an_in_memory_filesystem(
    synth_logs: dict[str, SynthOutputs], local_pipeline: tuple[Path, Path], tmp_path: Path
) -> None:
    drive = synth_logs["mcap"]
    local_ds, local_shards = local_pipeline
    ds = as_path(f"memory://{tmp_path.name}/ds")
    shards = as_path(f"memory://{tmp_path.name}/shards")
    run_ingest([drive.log], drive.profile, ds, ONE)
    run_routes(ds)
    run_balance(ds)
    manifest = run_export([ds], shards)

    for record in ("routes.json", "balance.json"):
        ours, theirs = (json.loads((d / record).read_text()) for d in (ds, local_ds))
        ours.pop("created", None), theirs.pop("created", None)
        assert ours == theirs
    pd.testing.assert_frame_equal(open_dataset(ds).frames(), open_dataset(local_ds).frames())
    assert open_dataset(ds).image_bytes("front", 0, 3) == open_dataset(local_ds).image_bytes(
        "front", 0, 3
    )
    theirs = json.loads((local_shards / "manifest.json").read_text())
    assert manifest.data["splits"] == theirs["splits"]
    assert manifest.data["schema"] == theirs["schema"]
    assert manifest.data["datasets"]["train"][0]["path"] == str(ds)

    ours = ShardDataset(shards, "train", weighted=False, shuffle=False)
    reference = ShardDataset(local_shards, "train", weighted=False, shuffle=False)
    pairs = list(zip(ours, reference, strict=True))
    assert len(pairs) == manifest.rows("train") > 0
    for a, b in pairs:
        for key in ("cameras", "targets", "command", "weight"):
            np.testing.assert_array_equal(a[key].numpy(), b[key].numpy())


def test_a_memory_dataset_is_ingested_in_this_process_whatever_the_workers(
    synth_logs: dict[str, SynthOutputs], local_pipeline: tuple[Path, Path], tmp_path: Path
) -> None:
    drive = synth_logs["mcap"]
    ds = as_path(f"memory://{tmp_path.name}/ds")
    run_ingest([drive.log], drive.profile, ds, IngestConfig(workers=2))
    assert files(ds) == files_of_ingest(local_pipeline[0])
    with pytest.raises(DrivelogError, match="cannot be written by Ray workers"):
        run_ingest([drive.log], drive.profile, ds, IngestConfig(executor="ray"))


@pytest.fixture
def memory_dataset(synth_logs: dict[str, SynthOutputs], tmp_path: Path) -> StoragePath:
    """The small drive ingested into fsspec's memory filesystem."""
    drive = synth_logs["mcap"]
    ds = as_path(f"memory://{tmp_path.name}/ds")
    run_ingest([drive.log], drive.profile, ds, ONE)
    return ds


def test_a_rerun_on_a_url_skips_the_unchanged_log(
    synth_logs: dict[str, SynthOutputs], memory_dataset: StoragePath
) -> None:
    drive, ds = synth_logs["mcap"], memory_dataset
    record = next((ds / "logs").iterdir()) / "record.json"
    first = record.fs.info(record.path)["created"]
    run_ingest([drive.log], drive.profile, ds, ONE)
    assert record.fs.info(record.path)["created"] == first  # not written again


def test_a_dataset_at_a_url_is_viewed_into_a_recording_beside_it(
    memory_dataset: StoragePath, tmp_path: Path
) -> None:
    ds = memory_dataset
    assert main(["view", str(ds)]) == 0
    local = tmp_path / "view.rrd"
    local.write_bytes((ds / "view.rrd").read_bytes())
    assert "/cameras/front" in entities(local)  # `rerun rrd verify` passes on it too
