"""`drivelog train` and `drivelog pretrain`: learning, resume, checkpoints, weights, torchrun."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from torch.utils.data import DataLoader

from cli.main import main
from drivelog import trainer
from drivelog.errors import DrivelogError
from drivelog.evaluate import constant_predictions, open_loop_metrics, predict
from drivelog.loader import GroupCache, ShardDataset
from drivelog.model import DrivingPolicy, ModelConfig
from drivelog.runs import METRICS, final_model, latest_checkpoint, read_run
from drivelog.train import (
    CHECKPOINT_FORMAT,
    TrainConfig,
    batch_loss,
    make_optimizer,
    model_from_checkpoint,
    read_metadata,
    write_safetensors,
)
from drivelog.weights import load_perception
from pipelines.config import PretrainConfig
from pipelines.features import perception_scale
from pipelines.pretrain import run_pretrain
from pipelines.train import run_train

REPO = Path(__file__).resolve().parents[1]
TINY = {"channel_scale": 0.125, "workers": 2, "checkpoint_every": 10**6, "val_every": 10**6}


def losses(run: Path) -> dict[int, float]:
    rows = [json.loads(line) for line in (run / METRICS).read_text().splitlines()]
    return {r["step"]: r["loss"] for r in rows if "loss" in r}


def first_batch(shards: Path, size: int, split: str = "train") -> dict[str, torch.Tensor]:
    data = ShardDataset(
        shards, split, cameras=["front"], weighted=False, shuffle=False, batch_size=size
    )
    return next(iter(data))


def test_a_tiny_model_overfits_a_small_batch(training_shards: Path) -> None:
    torch.manual_seed(0)
    batch = first_batch(training_shards, 16)
    policy = DrivingPolicy(ModelConfig(channel_scale=0.125))
    cfg = TrainConfig(steps=150, lr=0.02, e2e=True)
    optimizer, schedule = make_optimizer(policy, cfg)
    trace = []
    for _ in range(cfg.steps):
        loss, _ = batch_loss(policy, policy, batch, cfg)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        schedule.step()
        trace.append(loss.item())
    assert trace[-1] < 0.05 * trace[0]


def test_sv_beats_the_constant_predictor_on_held_out_episodes(
    training_shards: Path, tmp_path: Path
) -> None:
    cfg = TrainConfig(steps=300, batch_size=32, **{**TINY, "channel_scale": 0.25})
    run_train(training_shards, tmp_path / "run", cfg, echo=lambda _: None)
    policy = model_from_checkpoint(tmp_path / "run" / "model.safetensors")
    test = ShardDataset(
        training_shards, "test", cameras=["front"], weighted=False, shuffle=False, batch_size=64
    )
    table = predict(policy, DataLoader(test, batch_size=None), torch.device("cpu"))
    manifest = json.loads((training_shards / "manifest.json").read_text())
    stats = manifest["splits"]["train"]["stats"]
    constant = constant_predictions(table, {s: stats[s]["mean"] for s in ("speed", "steering")})
    model, baseline = open_loop_metrics(table), open_loop_metrics(constant)
    assert model["frames"] == manifest["splits"]["test"]["rows"]
    assert model["steering"]["balanced_mae"] <= 0.7 * baseline["steering"]["balanced_mae"]


def test_two_halves_with_a_restart_equal_one_straight_run(
    training_shards: Path, tmp_path: Path
) -> None:
    """A small epoch, so that the restart and the run both cross epochs; two loader workers.
    After 5 steps (worker 0's 3 batches and worker 1's 2, both still delivering) worker 1's
    batch is next, but a new loader begins with worker 0: it used to take worker 0's and
    diverge from step 6."""
    cfg = TrainConfig(steps=100, batch_size=8, log_every=1, epoch_size=240, **TINY)
    quiet = {"echo": lambda _: None}
    run_train(training_shards, tmp_path / "straight", cfg, **quiet)
    straight = losses(tmp_path / "straight")
    assert sorted(straight) == list(range(1, 101))
    a = load_file(str(tmp_path / "straight" / "model.safetensors"))
    for first_part in (50, 5):
        halves = tmp_path / f"halves-{first_part}"
        first = run_train(training_shards, halves, cfg, stop_after=first_part, **quiet)
        assert first["status"] == "stopped" and first["steps_done"] == first_part
        second = run_train(training_shards, halves, cfg, resume=True, **quiet)
        assert second["status"] == "complete" and second["steps_this_run"] == 100 - first_part
        resumed = losses(halves)
        assert sorted(resumed) == list(range(1, 101))
        for step in straight:
            assert resumed[step] == pytest.approx(straight[step], abs=1e-6), (first_part, step)
        b = load_file(str(halves / "model.safetensors"))
        assert all(torch.allclose(a[k], b[k], atol=1e-6) for k in a if k.startswith("model."))


def _frames_of(batches: object) -> list[list[int]]:
    return [b["frame"].tolist() for b in batches]  # type: ignore[attr-defined]


@pytest.mark.parametrize("workers", [0, 2])
def test_a_persistent_loader_plays_epoch_after_epoch_as_new_loaders_did(
    training_shards: Path, workers: int
) -> None:
    """The trainer's one loader per run: each pass of a dataset with passes_advance_epochs is
    the next epoch, as a new dataset per epoch was; the skip (a resume mid-epoch) holds for the
    first pass only. With workers, their copies persist and advance on their own."""
    options = {"batch_size": 8, "epoch_size": 64, "seed": 3}

    def fresh(epoch: int, **more: object) -> list[list[int]]:
        data = ShardDataset(training_shards, "train", **options, **more)  # type: ignore[arg-type]
        data.set_epoch(epoch)
        return _frames_of(DataLoader(data, batch_size=None, num_workers=workers))

    skip = {0: 1, 1: 1} if workers else {0: 2}
    data = ShardDataset(
        training_shards, "train", skip_batches=skip, passes_advance_epochs=True, **options
    )
    data.set_epoch(4)
    loader = DataLoader(data, batch_size=None, num_workers=workers, persistent_workers=workers > 0)
    passes = [_frames_of(loader) for _ in range(3)]
    assert passes == [fresh(4, skip_batches=skip), fresh(5), fresh(6)]
    assert passes[1] != passes[2] and len(passes[1]) > len(passes[0])


@pytest.mark.parametrize("batches, size", [(16, 32 * 2**20), (3, 32 * 2**20), (16, 1)])
def test_read_ahead_in_the_trainers_process_its_passes_are_the_datasets_passes(
    training_shards: Path, monkeypatch: pytest.MonkeyPatch, batches: int, size: int
) -> None:
    """Read in the trainer's process, batches are read several at a time, across the ends of
    epochs (trainer.ReadAhead, up to a count and a size of batches): each pass is still its
    epoch's batches, in their order, a resume's skip in the first pass only."""
    monkeypatch.setattr(trainer, "READ_AHEAD_BATCHES", batches)
    monkeypatch.setattr(trainer, "READ_AHEAD_BYTES", size)
    options = {"batch_size": 8, "epoch_size": 40, "seed": 3, "skip_batches": {0: 2}}

    def passes(ahead: bool) -> list[list[list[int]]]:
        data = ShardDataset(
            training_shards,
            "train",
            passes_advance_epochs=True,
            **options,  # type: ignore[arg-type]
        )
        data.set_epoch(4)
        loader = trainer.ReadAhead(data) if ahead else data
        return [_frames_of(loader) for _ in range(5)]

    read = passes(True)
    assert read == passes(False) and read[1] != read[2]


def test_read_ahead_ends_a_pass_with_no_batch_at_once_and_passes_on_errors() -> None:
    class Passes:
        """Passes of 3, 0 and 2 batches, over and over; the seventh raises."""

        def __init__(self) -> None:
            self.n = 0

        def __iter__(self) -> Iterator[dict[str, torch.Tensor]]:
            n, self.n = self.n, self.n + 1
            if n == 6:
                raise DrivelogError("pass 6 is damaged")
            return iter([{"x": torch.tensor([n, i])} for i in range((3, 0, 2)[n % 3])])

    read = trainer.ReadAhead(Passes())
    got = [[b["x"].tolist() for b in read] for _ in range(4)]
    assert got == [[[0, 0], [0, 1], [0, 2]], [], [[2, 0], [2, 1]], [[3, 0], [3, 1], [3, 2]]]
    assert read.read  # it read into the passes after the fourth
    with pytest.raises(DrivelogError, match="pass 6 is damaged"):
        [list(read) for _ in range(3)]


def test_a_reader_reads_a_split_that_fits_from_disk_once_across_epochs(
    training_shards: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Small epochs over a small split read every row group each epoch: the reader keeps what
    it read (GroupCache, by bytes), so that the disk is read once; beyond its budget it reads
    again. The batches are the same either way."""
    reads: list[tuple[int, int]] = []
    read_group = ShardDataset._read_group

    def counted(self: ShardDataset, files: tuple[object, object], g: int) -> dict[str, object]:
        reads.append((id(files[0]), g))
        return read_group(self, files, g)  # type: ignore[arg-type]

    monkeypatch.setattr(ShardDataset, "_read_group", counted)
    options = {"batch_size": 8, "epoch_size": 16, "passes_advance_epochs": True}
    kept = ShardDataset(training_shards, "train", **options)  # type: ignore[arg-type]
    passes = [_frames_of(kept) for _ in range(3)]
    groups = len(set(reads))
    assert len(reads) == groups and kept.groups.size > 0
    reads.clear()
    tight = ShardDataset(training_shards, "train", **options)  # type: ignore[arg-type]
    tight.groups = GroupCache(budget=1)
    assert [_frames_of(tight) for _ in range(3)] == passes
    assert len(reads) == 3 * groups and tight.groups.size == 0


def test_a_checkpoint_holds_the_model_optimizer_schedule_and_rng(
    training_shards: Path, tmp_path: Path
) -> None:
    cfg = TrainConfig(model="mvf", steps=4, batch_size=4, **TINY)
    with pytest.raises(DrivelogError, match="--flow-weights FLOW"):
        run_train(training_shards, tmp_path / "run", cfg, echo=lambda _: None)
    record = run_train(
        training_shards, tmp_path / "run", cfg, flow_weights="random", echo=lambda _: None
    )
    assert record["flow"] == "random initialisation"
    assert record["parameters"] == DrivingPolicy(ModelConfig("mvf", 0.125)).parameter_counts()
    tensors = load_file(str(tmp_path / "run" / "model.safetensors"))
    assert "rng.torch" in tensors
    assert any(k.startswith("optimizer.") and k.endswith("momentum_buffer") for k in tensors)
    policy = model_from_checkpoint(tmp_path / "run" / "model.safetensors")
    assert policy.cfg.kind == "mvf"
    assert torch.equal(policy.state_dict()["target_std"], tensors["model.target_std"])
    # A checkpoint from before MVF had a flow model: its configuration names the random flow
    # encoder's channels. An SV or MV of then loads; an MVF of then is refused in one line.
    metadata = read_metadata(tmp_path / "run" / "model.safetensors")
    config = {**json.loads(metadata["model_config"]), "flow_channels": [64, 128, 256, 448]}
    old = {"model_config": json.dumps({**config, "kind": "sv"})}
    sv = DrivingPolicy(ModelConfig("sv", 0.125)).state_dict()
    write_safetensors(
        tmp_path / "sv.safetensors", {f"model.{k}": v for k, v in sv.items()}, {**metadata, **old}
    )
    assert model_from_checkpoint(tmp_path / "sv.safetensors").cfg.kind == "sv"
    stale = {k.replace("model.flow_net.", "model.flow_encoder."): v for k, v in tensors.items()}
    old = {"model_config": json.dumps(config)}
    write_safetensors(tmp_path / "mvf.safetensors", stale, {**metadata, **old})
    with pytest.raises(DrivelogError, match="an MVF from before its flow model"):
        model_from_checkpoint(tmp_path / "mvf.safetensors")


def test_equal_tensors_and_metadata_are_written_as_equal_bytes(tmp_path: Path) -> None:
    """safetensors orders the metadata by a hash map, another order each time; drivelog's
    files have it sorted, so the same weights are the same file."""
    tensors = {"b": torch.ones(2, dtype=torch.float16), "a": torch.arange(3.0)}
    metadata = {f"key{i}": f'"quoted", é, line\n{i}' for i in range(8)}
    for i in range(5):
        write_safetensors(tmp_path / f"{i}.safetensors", tensors, metadata)
    files = {(tmp_path / f"{i}.safetensors").read_bytes() for i in range(5)}
    assert len(files) == 1
    assert read_metadata(tmp_path / "0.safetensors") == metadata
    read = load_file(str(tmp_path / "0.safetensors"))
    assert all(torch.equal(read[k], v) for k, v in tensors.items())


def test_frozen_perception_stays_as_loaded_and_e2e_trains_it(
    training_shards: Path, tmp_path: Path
) -> None:
    dataset = training_shards.parent / "train"
    weights = tmp_path / "perception.safetensors"
    summary = run_pretrain(
        [dataset],
        weights,
        PretrainConfig(steps=30, batch_size=8, channel_scale=0.125),
        lambda _: None,
    )
    assert summary["final_loss"] < summary["first_loss"]
    cfg = TrainConfig(steps=5, batch_size=8, **TINY)
    quiet = {"echo": lambda _: None, "perception_weights": weights}
    run_train(training_shards, tmp_path / "frozen", cfg, **quiet)
    run_train(
        training_shards, tmp_path / "e2e", TrainConfig(**{**cfg.to_dict(), "e2e": True}), **quiet
    )
    pretrained = load_file(str(weights))
    frozen = model_from_checkpoint(tmp_path / "frozen" / "model.safetensors")
    e2e = model_from_checkpoint(tmp_path / "e2e" / "model.safetensors")
    for key, value in frozen.encoder.state_dict().items():
        assert torch.equal(value, pretrained[f"encoder.{key}"])
    moved = [
        not torch.equal(v, pretrained[f"encoder.{k}"]) for k, v in e2e.encoder.state_dict().items()
    ]
    assert any(moved)


def test_a_users_own_weights_load_and_bad_ones_are_refused(tmp_path: Path) -> None:
    source = DrivingPolicy(ModelConfig(channel_scale=0.125))
    torch.save(source.encoder.state_dict(), tmp_path / "mine.pt")
    target = DrivingPolicy(ModelConfig(channel_scale=0.125))
    assert load_perception(target, tmp_path / "mine.pt") == len(source.encoder.state_dict())
    assert torch.equal(target.encoder.stem[0].weight, source.encoder.stem[0].weight)
    wider = DrivingPolicy(ModelConfig(channel_scale=0.25))
    with pytest.raises(DrivelogError, match=r"has shape .*another --channel-scale"):
        load_perception(wider, tmp_path / "mine.pt")
    (tmp_path / "junk.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(DrivelogError, match="not a readable safetensors file"):
        load_perception(target, tmp_path / "junk.safetensors")
    with pytest.raises(DrivelogError, match="no such perception weights file"):
        load_perception(target, tmp_path / "missing.safetensors")


def test_the_data_fraction_keeps_the_earliest_frames(training_shards: Path) -> None:
    half = ShardDataset(
        training_shards, "train", cameras=[], batch_size=64, seed=3, data_fraction=0.5
    )
    times, episodes, frames = half.column_values(["timestamp_ns", "episode", "frame"])
    cut = np.quantile(times, 0.5, method="lower")
    early = times <= cut
    assert half.until_ns == cut and half.epoch_size == int(early.sum())
    allowed = set(zip(episodes[early].tolist(), frames[early].tolist(), strict=True))
    drawn = [
        (int(e), int(f))
        for batch in half
        for e, f in zip(batch["episode"], batch["frame"], strict=True)
    ]
    assert len(drawn) > 0.8 * half.epoch_size
    assert set(drawn) <= allowed


def test_the_cli_refuses_what_it_cannot_do(
    training_shards: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    base = ["train", str(training_shards), "--channel-scale", "0.125", "--batch-size", "4"]
    assert main([*base, "--steps", "2", "--out", str(tmp_path / "run")]) == 0
    assert main([*base, "--steps", "2", "--out", str(tmp_path / "run")]) == 1
    assert "a run is there; pass --resume" in capsys.readouterr().err
    assert main([*base, "--steps", "2", "--out", str(tmp_path / "run"), "--resume"]) == 0
    assert "already trained" in capsys.readouterr().err
    assert main([*base, "--steps", "3", "--out", str(tmp_path / "run"), "--resume"]) == 1
    assert "another configuration" in capsys.readouterr().err
    (tmp_path / "not-shards").mkdir()
    assert main(["train", str(tmp_path / "not-shards"), "--out", str(tmp_path / "x")]) == 1
    assert "no manifest.json" in capsys.readouterr().err


def test_force_replaces_a_run_and_keeps_the_users_files_and_any_other_folder(
    training_shards: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    base = [
        "train",
        str(training_shards),
        "--channel-scale",
        "0.125",
        "--batch-size",
        "4",
        "--steps",
    ]
    run = tmp_path / "run"
    assert main([*base, "3", "--out", str(run)]) == 0
    (run / "notes.md").write_text("what I tried")
    (run / "checkpoints" / "which-one.txt").write_text("step 3 looked best")
    (run / "eval").mkdir()
    (run / "eval" / "test.json").write_text("{}")  # as drivelog evaluate writes it
    (run / "eval" / "plots.ipynb").write_text("{}")
    assert main([*base, "2", "--out", str(run), "--force"]) == 0
    assert (run / "notes.md").read_text() == "what I tried"
    assert json.loads((run / "run.json").read_text())["steps_done"] == 2
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == [
        "step-00000002.safetensors",
        "which-one.txt",
    ]
    assert [p.name for p in (run / "eval").iterdir()] == ["plots.ipynb"]

    thesis = tmp_path / "thesis"
    thesis.mkdir()
    (thesis / "chapter1.tex").write_text("\\chapter{Driving}")
    assert main([*base, "2", "--out", str(thesis), "--force"]) == 1
    assert "not a drivelog run" in capsys.readouterr().err
    assert [p.name for p in thesis.iterdir()] == ["chapter1.tex"]


def test_the_run_record_reads_as_a_typed_record_and_others_are_one_line(
    training_shards: Path, tmp_path: Path
) -> None:
    """drivelog.runs owns the run folder: a finished run reads as a RunRecord with what drive
    and view need, and a missing, foreign, damaged or other-version record is one line."""
    run = tmp_path / "run"
    cfg = TrainConfig(steps=2, batch_size=4, channel_scale=0.125, val_every=2, checkpoint_every=2)
    run_train(training_shards, run, cfg, echo=lambda _: None)
    record = read_run(run)
    assert record.complete and record.steps_done == 2
    assert record.cameras == ("front",) and record.image_size == (64, 36)
    assert record.shards == training_shards.resolve() and record.model["kind"] == "sv"
    assert final_model(run) == run / "model.safetensors"
    assert latest_checkpoint(run) == run / "checkpoints" / "step-00000002.safetensors"

    saved = json.loads((run / "run.json").read_text())
    cases = {
        "no run.json; is it a drivelog train run": None,
        r"damaged \(not a drivelog run record\)": {"format": "someone-elses"},
        "run format version 9, this drivelog reads 2; train it again with drivelog train": {
            **saved,
            "format_version": 9,
        },
        # Version 1 named the model's channel multiplier `width`.
        "run format version 1, this drivelog reads 2; train it again with drivelog train": {
            **saved,
            "format_version": 1,
        },
        r"damaged \(a drivelog run record without 'shards'\)": {
            k: v for k, v in saved.items() if k != "shards"
        },
    }
    for message, content in cases.items():
        (run / "run.json").unlink(missing_ok=True)
        if content is not None:
            (run / "run.json").write_text(json.dumps(content))
        with pytest.raises(DrivelogError, match=message):
            read_run(run)


def test_a_model_recorded_with_width_is_refused_naming_the_command_that_remakes_it(
    tmp_path: Path,
) -> None:
    """Before channel_scale had its name, checkpoints and perception weights recorded the
    model's channel multiplier as `width`: each such file is one line naming its command."""
    checkpoint = tmp_path / "old.safetensors"
    policy = DrivingPolicy(ModelConfig(channel_scale=0.125))
    old = {**policy.cfg.to_dict(), "width": 0.125}
    del old["channel_scale"]
    tensors = {f"model.{k}": v.contiguous() for k, v in policy.state_dict().items()}
    write_safetensors(
        checkpoint, tensors, {"format": CHECKPOINT_FORMAT, "model_config": json.dumps(old)}
    )
    with pytest.raises(
        DrivelogError,
        match=r"old.safetensors: a checkpoint from before .*train it again with drivelog train",
    ):
        model_from_checkpoint(checkpoint)
    weights = tmp_path / "perception.safetensors"
    write_safetensors(weights, {"encoder.x": torch.zeros(1)}, {"model_config": json.dumps(old)})
    with pytest.raises(
        DrivelogError, match=r"perception weights from before .*run drivelog pretrain again"
    ):
        perception_scale(weights, None)


def test_mvf_needs_shards_with_previous_frames(tmp_path: Path, training_shards: Path) -> None:
    manifest = json.loads((training_shards / "manifest.json").read_text())
    manifest["columns"].remove("front_previous")
    copy = tmp_path / "shards"
    copy.mkdir()
    (copy / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DrivelogError, match="export with --flow"):
        ShardDataset(copy, "train", flow=True)


def test_two_processes_under_torchrun_match_one_process(
    training_shards: Path, tmp_path: Path
) -> None:
    """Gloo DDP: each rank takes half of a global batch; the first-step loss (averaged over
    ranks) and the weights after the step equal one process's on the whole batch."""
    script = REPO / "tests" / "ddp_step.py"
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    single = subprocess.run(
        [sys.executable, str(script), str(training_shards), str(tmp_path / "one.json")],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert single.returncode == 0, single.stderr
    launch = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2"]
    launch += ["--master-port", "29517", str(script)]
    double = subprocess.run(
        [*launch, str(training_shards), str(tmp_path / "two.json")],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert double.returncode == 0, double.stderr
    one = json.loads((tmp_path / "one.json").read_text())
    two = json.loads((tmp_path / "two.json").read_text())
    assert two["world"] == 2 and one["world"] == 1
    assert two["loss"] == pytest.approx(one["loss"], abs=1e-5)
    assert np.allclose(two["weights"], one["weights"], atol=1e-6)


@pytest.mark.slow  # the fast suite runs a command line under torchrun in test_pretrain
def test_two_nodes_under_torchrun_train_one_run_from_shards_at_a_url(
    training_shards: Path, tmp_path: Path
) -> None:
    """The multi-node command line of docs/scale.md, with both "nodes" on this machine: one
    torchrun per node, static rendezvous at node 0; the shards are read through fsspec."""
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    run = tmp_path / "run"
    nodes = []
    for node in (0, 1):
        command = [sys.executable, "-m", "torch.distributed.run", "--nnodes", "2"]
        command += ["--nproc-per-node", "1", "--node-rank", str(node)]
        command += ["--master-addr", "127.0.0.1", "--master-port", "29519"]
        command += ["-m", "cli.main", "train", f"file://{training_shards}", "--out", str(run)]
        command += [
            "--channel-scale",
            "0.125",
            "--batch-size",
            "8",
            "--steps",
            "3",
            "--log-every",
            "1",
        ]
        command += ["--workers", "1"]
        nodes.append(subprocess.Popen(command, env=env, stderr=subprocess.PIPE, text=True))
    for node in nodes:
        _, stderr = node.communicate(timeout=300)
        assert node.returncode == 0, stderr
    record = json.loads((run / "run.json").read_text())
    assert record["status"] == "complete" and record["world_size"] == 2
    assert sorted(losses(run)) == [1, 2, 3]  # rank 0 alone wrote the metrics


@pytest.mark.slow
def test_drivelog_train_under_torchrun_writes_one_run(
    training_shards: Path, tmp_path: Path
) -> None:
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    run = tmp_path / "run"
    command = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2"]
    command += ["--master-port", "29518", "-m", "cli.main", "train", str(training_shards)]
    command += ["--channel-scale", "0.125", "--batch-size", "8", "--steps", "4", "--log-every", "1"]
    command += ["--workers", "1", "--out", str(run)]
    done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    record = json.loads((run / "run.json").read_text())
    assert record["status"] == "complete" and record["steps_done"] == 4
    assert sorted(losses(run)) == [1, 2, 3, 4]  # one metrics file, one line per step
    assert model_from_checkpoint(run / "model.safetensors").cfg.kind == "sv"


def test_perception_weights_that_hold_no_state_dict_are_one_line(tmp_path: Path) -> None:
    """A torch file of a list (or of a dict of strings) raised AttributeError."""
    policy = DrivingPolicy(ModelConfig("sv", 0.125))
    for name, content in (("list.pt", [torch.zeros(3)]), ("strings.pt", {"encoder.x": "y"})):
        torch.save(content, tmp_path / name)
        kind = type(content).__name__
        with pytest.raises(DrivelogError, match=rf"{name}: holds a {kind}, not a state dict"):
            load_perception(policy, tmp_path / name)


def test_resume_drops_a_torn_metrics_line_and_refuses_a_damaged_record(
    training_shards: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """A kill in mid-append leaves half a line in metrics.jsonl: resume drops it with a
    warning (json.loads raised). A run.json that is not a record is one line, not TypeError."""
    cfg = TrainConfig(steps=6, batch_size=4, log_every=1, **TINY)
    quiet = {"echo": lambda _: None}
    run = tmp_path / "run"
    run_train(training_shards, run, cfg, stop_after=3, **quiet)
    with (run / METRICS).open("a") as f:
        f.write('{"step": 4, "loss": 0.2')  # torn
    record = run_train(training_shards, run, cfg, resume=True, **quiet)
    assert record["status"] == "complete"
    assert sorted(losses(run)) == list(range(1, 7))
    assert any("1 unreadable lines dropped (torn by a kill)" in r.message for r in caplog.records)

    (run / "run.json").write_text('{"format": "drivelog-run", "con')
    with pytest.raises(DrivelogError, match=r"run\.json: damaged \(not a drivelog run record\)"):
        run_train(training_shards, run, cfg, resume=True, **quiet)


def test_a_disk_that_fills_up_during_training_is_one_line_and_no_torn_checkpoint(
    training_shards: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    small_disk: Callable[[str, bool], Path],
) -> None:
    run = small_disk("100k", False) / "run"
    argv = [
        "train",
        str(training_shards),
        "--out",
        str(run),
        "--steps",
        "3",
        "--channel-scale",
        "0.125",
    ]
    assert main([*argv, "--batch-size", "4", "--workers", "0"]) == 1
    (line,) = [x for x in capsys.readouterr().err.splitlines() if x.startswith("drivelog ")]
    assert line == (
        f"drivelog train: error: cannot write {run}/checkpoints/step-00000003.safetensors: "
        "No space left on device"
    )
    assert list((run / "checkpoints").iterdir()) == []  # nothing half-written
