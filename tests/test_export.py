"""`drivelog export` and the shard loader: targets, splits, readers, sampling, partitioning."""

from __future__ import annotations

import functools
import gc
import json
import operator
import pickle
import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
import torch

from drivelog import open_dataset
from drivelog.blocks import REUSED_BLOCKS
from drivelog.config import ExportConfig, RouteConfig
from drivelog.dataset import read_parquet
from drivelog.errors import DrivelogError
from drivelog.images import decode_jpeg, jpeg_size
from drivelog.loader import SAMPLE_FIELDS, ShardDataset, deal_shards
from drivelog.runs import header, write_record
from pipelines.balance import run_balance
from pipelines.drive import _training_onset
from pipelines.export import run_export
from pipelines.ingest import IngestConfig, run_ingest
from pipelines.routes import run_routes
from pipelines.synth import SynthOutputs

N = 15  # 1 s at 15 Hz


@pytest.fixture(scope="module")
def datasets(
    synth_logs: dict[str, SynthOutputs], tmp_path_factory: pytest.TempPathFactory
) -> list[Path]:
    """Two ingested, annotated, balanced datasets (the same drive from two formats)."""
    root = tmp_path_factory.mktemp("export")
    out = []
    for fmt in ("mcap", "ros1"):
        path = root / fmt
        run_ingest([synth_logs[fmt].log], synth_logs[fmt].profile, path, IngestConfig(workers=1))
        run_routes(path)
        run_balance(path)
        out.append(path)
    return out


@pytest.fixture(scope="module")
def shards(datasets: list[Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("shards") / "shards"
    run_export(
        datasets[:1], out, test=datasets[1:], cfg=ExportConfig(shard_mb=0.05, rows_per_group=64)
    )
    return out


def manifest(shards: Path) -> dict:
    return json.loads((shards / "manifest.json").read_text())


def all_rows(shards: Path, split: str) -> pd.DataFrame:
    names = manifest(shards)["splits"][split]["shards"]
    return pd.concat([read_parquet(shards / n) for n in names], ignore_index=True)


def test_targets_are_the_next_frames_of_the_same_episode(
    shards: Path, datasets: list[Path]
) -> None:
    frames = open_dataset(datasets[0]).frames()
    rows = all_rows(shards, "train")
    for k in (0, 5, 100, len(rows) - 1):
        row = rows.iloc[k]
        episode = frames[frames["episode"] == row["episode"]].set_index("frame")
        for n in (0, 1, 7, N - 1):
            later = episode.loc[int(row["frame"]) + n]
            assert row[f"speed_{n}"] == pytest.approx(later["speed"], abs=1e-6)
            assert row[f"steering_{n}"] == pytest.approx(later["steering"], abs=1e-6)
            expected = (later["timestamp_ns"] - row["timestamp_ns"]) / 1e9
            assert row[f"delta_{n}"] == pytest.approx(expected, abs=1e-6)
    # N frames: about the 1 s horizon, a little more where a frame was dropped in between.
    assert rows["delta_0"].eq(0).all() and rows[f"delta_{N - 1}"].between(0.85, 1.1).all()


def test_the_end_of_an_episode_has_no_frames_without_a_full_horizon(
    shards: Path, datasets: list[Path]
) -> None:
    frames = open_dataset(datasets[0]).frames()
    rows = all_rows(shards, "train")
    last = frames.groupby("episode")["frame"].max()
    for episode, top in last.items():
        kept = rows[rows["episode"] == episode]["frame"]
        assert kept.max() == top - (N - 1)  # the last frame with 14 frames after it
    assert manifest(shards)["dropped_without_horizon"]["train_and_val"] == (N - 1) * len(last)


def test_pyarrow_polars_and_duckdb_read_every_shard_as_we_do(shards: Path) -> None:
    import duckdb
    import polars as pl
    import pyarrow.parquet as pq

    for split in ("train", "test"):
        for name in manifest(shards)["splits"][split]["shards"]:
            ours = read_parquet(shards / name)
            for other in (
                pq.read_table(shards / name).to_pandas(),
                pl.read_parquet(shards / name).to_pandas(),
                duckdb.sql(f"select * from '{shards / name}'").df(),
            ):
                pd.testing.assert_frame_equal(ours, other, check_dtype=False)


def test_the_manifest_has_counts_stats_schema_and_fingerprints(shards: Path) -> None:
    m = manifest(shards)
    assert m["splits"]["train"]["rows"] == len(all_rows(shards, "train"))
    assert set(m["splits"]["train"]["stats"]["speed"]) >= {"mean", "std", "min", "max", "q50"}
    assert m["schema"]["front"] and m["schema"]["delta_14"]
    assert all(d["sha256"] for d in m["datasets"]["train"] + m["datasets"]["test"])
    assert len(m["splits"]["train"]["shards"]) > 3  # the size target cut several shards


def test_splits_are_by_episode_and_seeded(datasets: list[Path], tmp_path: Path) -> None:
    cfg = ExportConfig(val_fraction=0.5, shard_mb=1)
    one = run_export(datasets, tmp_path / "a", cfg=cfg)
    two = run_export(datasets, tmp_path / "b", cfg=cfg)
    train, val = all_rows(tmp_path / "a", "train"), all_rows(tmp_path / "a", "val")
    assert set(train["episode"]).isdisjoint(val["episode"]) and len(val) > 0
    assert one.splits == two.splits


def test_data_fraction_keeps_the_earliest_frames(datasets: list[Path], tmp_path: Path) -> None:
    full = run_export(datasets[:1], tmp_path / "full", cfg=ExportConfig(val_fraction=0))
    half = run_export(
        datasets[:1], tmp_path / "half", cfg=ExportConfig(val_fraction=0, data_fraction=0.5)
    )
    assert half.rows("train") == pytest.approx(full.rows("train") / 2, abs=2)
    early = all_rows(tmp_path / "half", "train")["timestamp_ns"].max()
    assert early <= np.median(all_rows(tmp_path / "full", "train")["timestamp_ns"])


def test_weighted_sampling_matches_each_steering_bins_weight_share(
    shards: Path, datasets: list[Path]
) -> None:
    rows = all_rows(shards, "train")
    bins = read_parquet(datasets[0] / "balance.parquet")
    rows = rows.merge(bins[["episode", "frame", "steering_bin"]], on=["episode", "frame"])
    # In float64: chisquare wants the expected counts to sum to the observed within 1.5e-8,
    # which float32 weights summed in another order can miss.
    rows["weight"] = rows["weight"].astype(np.float64)
    share = rows.groupby("steering_bin")["weight"].sum() / rows["weight"].sum()
    key = {
        (e, f): b for e, f, b in rows[["episode", "frame", "steering_bin"]].itertuples(index=False)
    }
    counts: dict[int, int] = {}
    loader = ShardDataset(shards, "train", cameras=[], buffer_size=64)
    for epoch in range(40):
        loader.set_epoch(epoch)
        for sample in loader:
            b = key[(int(sample["episode"]), int(sample["frame"]))]
            counts[b] = counts.get(b, 0) + 1
    total = sum(counts.values())
    observed = pd.Series(counts).reindex(share.index, fill_value=0) / total
    assert (observed - share).abs().max() < 0.02
    from scipy.stats import chisquare

    expected = share.to_numpy() * total
    assert chisquare(observed.to_numpy() * total, expected).pvalue > 1e-3


def test_two_ranks_and_two_workers_read_disjoint_rows(shards: Path) -> None:
    names = manifest(shards)["splits"]["train"]["shards"]
    dealt = [deal_shards(names, seed=3, epoch=1, slot=s, slots=4) for s in range(4)]
    assert sorted(functools.reduce(operator.iadd, dealt, [])) == sorted(names)
    assert all(set(a).isdisjoint(b) for i, a in enumerate(dealt) for b in dealt[i + 1 :])
    ranks = []
    for rank in (0, 1):
        data = ShardDataset(shards, "train", cameras=[], weighted=False, rank=rank, world_size=2)
        ranks.append({(int(s["episode"]), int(s["frame"])) for s in data})
    assert ranks[0].isdisjoint(ranks[1])
    assert len(ranks[0] | ranks[1]) == manifest(shards)["splits"]["train"]["rows"]
    loader = torch.utils.data.DataLoader(
        ShardDataset(shards, "train", cameras=[], weighted=False), batch_size=16, num_workers=2
    )
    seen = [
        (int(e), int(f))
        for batch in loader
        for e, f in zip(batch["episode"], batch["frame"], strict=False)
    ]
    assert len(seen) == len(set(seen)) == manifest(shards)["splits"]["train"]["rows"]


def test_a_workers_batch_reaches_the_trainer_as_views_of_one_shared_block(shards: Path) -> None:
    loader = torch.utils.data.DataLoader(
        ShardDataset(shards, "train", batch_size=8, epoch_size=16), batch_size=None, num_workers=1
    )
    batch = next(iter(loader))
    blocks = {t.untyped_storage().data_ptr() for t in batch.values()}
    assert len(blocks) == 1 and batch["cameras"].is_shared()  # one hand-off per batch
    assert batch["cameras"].shape == (8, 3, 36, 64, 3) and batch["targets"].shape == (8, 2, N)
    assert (batch["command"].sum(dim=1) == 1).all()
    # The same rows as the in-process path, which makes plain tensors.
    again = next(iter(ShardDataset(shards, "train", batch_size=8, epoch_size=16)))
    for name, values in batch.items():
        assert torch.equal(values, again[name]), name


@pytest.mark.parametrize("context", ["fork", "forkserver"])
def test_a_worker_fills_a_block_again_only_once_the_trainer_has_freed_it(
    shards: Path, context: str
) -> None:
    def loader(data: ShardDataset) -> torch.utils.data.DataLoader:
        return torch.utils.data.DataLoader(
            data, batch_size=None, num_workers=1, multiprocessing_context=context
        )

    expected = list(ShardDataset(shards, "train", batch_size=8, epoch_size=8 * 30))
    data = ShardDataset(shards, "train", batch_size=8, epoch_size=8 * 30)
    words = data.blocks.leases[0]  # the worker's row of lease words, one per block it keeps
    # Every batch held: none is overwritten, and the worker's blocks all stay leased.
    held = list(loader(data))
    for batch, again in zip(held, expected, strict=True):
        assert all(torch.equal(batch[name], again[name]) for name in again)
    assert held[0].lease is None  # a received batch carries no lease on to another process
    copied = pickle.loads(pickle.dumps(held[0]))
    assert all(torch.equal(copied[name], values) for name, values in held[0].items())
    assert int(words.count_nonzero()) == REUSED_BLOCKS
    del held, batch, copied
    gc.collect()
    assert int(words.count_nonzero()) == 0  # freed here, so released to the worker
    # Each batch dropped before the next: the worker sends its blocks again and again.
    sends = set()
    for batch, again in zip(loader(data), expected, strict=True):
        assert all(torch.equal(batch[name], again[name]) for name in again)
        sends |= {int(w) & 0xFFFFFFFF for w in words if w}
        del batch
    assert max(sends) > 2 * REUSED_BLOCKS


def test_with_reuse_off_each_batch_gets_a_fresh_block_of_its_own(shards: Path) -> None:
    expected = list(ShardDataset(shards, "train", batch_size=8, epoch_size=8 * 12))
    data = ShardDataset(shards, "train", batch_size=8, epoch_size=8 * 12, reuse_blocks=False)
    held = list(torch.utils.data.DataLoader(data, batch_size=None, num_workers=1))
    for batch, again in zip(held, expected, strict=True):
        assert all(torch.equal(batch[name], again[name]) for name in again)
        assert len({t.untyped_storage().data_ptr() for t in batch.values()}) == 1
    assert len({batch["cameras"].untyped_storage().data_ptr() for batch in held}) == len(held)
    assert int(data.blocks.leases.count_nonzero()) == 0  # no block was leased


def test_two_loaders_over_one_dataset_lease_blocks_apart(shards: Path) -> None:
    expected = list(ShardDataset(shards, "train", batch_size=8, epoch_size=8 * 30))
    data = ShardDataset(shards, "train", batch_size=8, epoch_size=8 * 30)
    one, two = (
        iter(torch.utils.data.DataLoader(data, batch_size=None, num_workers=1)) for _ in "ab"
    )
    held: list[tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]] = []
    for again in expected:
        held += [(next(one), again), (next(two), again)]
        if len(held) > 4:  # each loader's batch is checked again after the other has gone on
            for batch, same in held[:2]:
                assert all(torch.equal(batch[name], same[name]) for name in same)
            del held[:2]
    assert int(data.blocks.leases.any(dim=1).sum()) == 2  # a row of lease words each


def test_the_loader_decodes_the_same_pixels_as_opencv(shards: Path) -> None:
    jpeg = bytes(all_rows(shards, "test")["front"].iloc[0])
    width, height = jpeg_size(jpeg) or (0, 0)
    into = np.empty((height, width, 3), np.uint8)
    assert decode_jpeg(jpeg, into) is not None
    bgr = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    np.testing.assert_array_equal(into, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    with pytest.raises(DrivelogError, match="differ in size"):
        decode_jpeg(jpeg, np.empty((36, 64 * 2, 3), np.uint8))
    with pytest.raises(DrivelogError, match="does not decode"):
        decode_jpeg(b"not a jpeg")


def test_samples_are_tensors_and_evaluation_reads_in_order(shards: Path) -> None:
    data = ShardDataset(shards, "test", weighted=False, shuffle=False)
    samples = list(data)
    first = samples[0]
    assert first["cameras"].shape == (3, 36, 64, 3) and first["cameras"].dtype == torch.uint8
    assert first["targets"].shape == (2, N) and first["delta"].shape == (N,)
    assert first["command"].sum() == 1
    order = [(int(s["episode"]), int(s["frame"])) for s in samples]
    assert order == sorted(order)
    assert len(samples) == manifest(shards)["splits"]["test"]["rows"]


def test_shards_of_another_format_version_are_refused_by_every_reader(
    shards: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The version was written and never checked: a reader took any manifest as its own."""
    newer = tmp_path / "newer"
    shutil.copytree(shards, newer)
    record = json.loads((newer / "manifest.json").read_text())
    (newer / "manifest.json").write_text(json.dumps({**record, "format_version": 4}))
    message = f"{newer}: shards of format version 4; this drivelog reads version 3"
    with pytest.raises(DrivelogError, match=re.escape(message)):
        ShardDataset(newer, "train")
    from cli.main import main

    assert main(["train", str(newer), "--out", str(tmp_path / "run")]) == 1
    expected = f"drivelog train: error: {message}: export them again with it"
    assert capsys.readouterr().err.splitlines() == [expected]
    (newer / "manifest.json").write_text(json.dumps({"format": "someone-elses"}))
    with pytest.raises(DrivelogError, match="not the manifest of drivelog shards"):
        ShardDataset(newer, "train")


def test_the_manifest_says_where_commands_come_on_and_one_training_set_has_one_onset(
    datasets: list[Path], shards: Path, tmp_path: Path
) -> None:
    """The closed loop gives a run's policy its commands as its training data did: the
    manifest records annotate-routes' onset, and datasets annotated with two are refused."""
    assert manifest(shards)["command_onset_m"] == RouteConfig().lookahead_m
    run = tmp_path / "run"
    run.mkdir()
    write_record(run, {**header(), "model": {}, "config": {}, "shards": {"path": str(shards)}})
    assert _training_onset(run) == RouteConfig().lookahead_m
    other = tmp_path / "other"
    shutil.copytree(datasets[1], other)
    run_routes(other, cfg=RouteConfig(lookahead_m=5.0))
    with pytest.raises(DrivelogError, match=r"different distances before a turn \(5 m, 20 m\)"):
        run_export([datasets[0], other], tmp_path / "mixed")
    assert not (tmp_path / "mixed").exists()
    five = run_export([other], tmp_path / "five", cfg=ExportConfig(val_fraction=0))
    assert five.command_onset_m == 5.0
    five_run = {**header(), "model": {}, "config": {}, "shards": {"path": str(tmp_path / "five")}}
    write_record(run, five_run)
    assert _training_onset(run) == 5.0


def test_bad_inputs_are_one_line(
    shards: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(DrivelogError, match="no split 'dev'; it has train, val, test"):
        ShardDataset(shards, "dev")
    with pytest.raises(DrivelogError, match=r"no manifest\.json"):
        ShardDataset(tmp_path, "train")
    from cli.main import main

    assert main(["export", str(tmp_path / "nope"), "--out", str(tmp_path / "s")]) == 1
    assert "not a drivelog dataset" in capsys.readouterr().err
    assert main(["export", str(shards), "--out", str(shards)]) == 1
    assert "inside export's input" in capsys.readouterr().err
    assert main(["export", str(tmp_path / "nope"), "--out", str(shards)]) == 1
    assert "already exists" in capsys.readouterr().err


def test_batches_made_in_the_workers_hold_the_same_rows(shards: Path) -> None:
    single = list(ShardDataset(shards, "test", weighted=False, shuffle=False))
    data = ShardDataset(shards, "test", weighted=False, shuffle=False, batch_size=32)
    loader = torch.utils.data.DataLoader(data, batch_size=None, num_workers=1)
    batches = list(loader)
    assert batches[0]["cameras"].shape == (32, 3, 36, 64, 3)
    assert sum(len(b["frame"]) for b in batches) == len(single)
    assert torch.equal(batches[0]["cameras"][5], single[5]["cameras"])
    assert torch.equal(batches[0]["targets"][5], single[5]["targets"])


def test_a_batch_holds_each_field_of_its_samples_in_their_order(shards: Path) -> None:
    """Batches gather their rows out of several row groups at once (drivelog.loader.Packed):
    every field, in the trainer's process and from a worker, is the samples' own, in order."""
    settings = {"buffer_size": 32, "seed": 1, "epoch_size": 200}
    samples = list(ShardDataset(shards, "train", **settings))
    here = list(ShardDataset(shards, "train", **settings, batch_size=24))
    worker = torch.utils.data.DataLoader(
        ShardDataset(shards, "train", **settings, batch_size=24), batch_size=None, num_workers=1
    )
    for batches in (here, list(worker)):
        assert any(len(set(b["shard"].tolist())) > 1 for b in batches)  # rows of several groups
        for name in (*SAMPLE_FIELDS, "cameras", "shard"):
            together = torch.cat([b[name] for b in batches])
            assert torch.equal(together, torch.stack([s[name] for s in samples])), name
            assert all(b[name].is_contiguous() for b in batches), name


def test_the_shuffle_is_a_buffer_each_later_row_swaps_into_at_a_random_place(
    shards: Path,
) -> None:
    """The loader draws the swaps of a row group's rows together: the order is the one that
    drawing a place for each row in turn gives, from the same stream."""
    data = ShardDataset(shards, "train", cameras=[], buffer_size=16, seed=3)
    data.set_epoch(2)
    rng = np.random.default_rng([3, 2, 0, 0])  # seed, epoch, rank, reader
    buffer: list[tuple[int, int, int]] = []
    expected = []
    for shard, group, rows in data._rows(rng):
        for k in rows:
            item = (shard, int(group["episode"][k]), int(group["frame"][k]))
            if len(buffer) < 16:
                buffer.append(item)
                continue
            j = int(rng.integers(len(buffer)))
            buffer[j], item = item, buffer[j]
            expected.append(item)
    expected += [buffer[int(j)] for j in rng.permutation(len(buffer))]
    got = [(int(s["shard"]), int(s["episode"]), int(s["frame"])) for s in data]
    assert got == expected and len(got) > 3 * 16


def test_each_rows_previous_front_image_is_the_frame_before_even_across_units(
    training_shards: Path,
) -> None:
    units = open_dataset(training_shards.parent / "train").frames().groupby("episode")["unit"]
    assert units.nunique().min() > 1  # every episode crosses from one unit file to the next
    rows = all_rows(training_shards, "train")
    front = {(e, f): bytes(j) for e, f, j in rows[["episode", "frame", "front"]].itertuples(False)}
    checked = 0
    for episode, frame, previous in rows[["episode", "frame", "front_previous"]].itertuples(False):
        before = (episode, frame - 1) if frame > 0 else (episode, frame)  # its own at the start
        assert bytes(previous) == front[before]
        checked += 1
    assert checked == len(rows) > 100


def test_datasets_whose_images_differ_in_size_are_refused_before_any_work(
    datasets: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A batch holds one image size: shards of two would fail in training, late and obscure."""
    small = tmp_path / "small"
    shutil.copytree(datasets[1], small)
    record = json.loads((small / "dataset.json").read_text())
    record["config"]["profile"]["images"] = {
        **record["config"]["profile"]["images"],
        "width": 32,
        "height": 18,
    }
    (small / "dataset.json").write_text(json.dumps(record))
    run_routes(small)  # annotated and balanced again after the record changed
    run_balance(small)
    assert open_dataset(small).image_size == (32, 18) != open_dataset(datasets[0]).image_size
    with pytest.raises(DrivelogError, match=r"images differ in size \(.*32x18 in .*small\)"):
        run_export([datasets[0]], tmp_path / "mixed", test=[small])
    assert not (tmp_path / "mixed").exists()
    from cli.main import main

    assert main(["export", str(datasets[0]), str(small), "--out", str(tmp_path / "m")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "a model sees one size" in err[0]
