"""`drivelog pretrain` and `pretrain --flow` on the one trainer (drivelog.trainer): stopped and
resumed, a pretraining writes the straight one's bytes; a finished one is left as it
is; a resume of another configuration, or a user's file where the checkpoint goes, is refused;
under torchrun two ranks write one file."""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from cli.main import main
from drivelog.errors import DrivelogError
from drivelog.records import as_recorded
from drivelog.trainer import is_pretrain_checkpoint, pretrain_checkpoint
from pipelines.config import PretrainConfig
from pipelines.ingest import IngestConfig, run_ingest
from pipelines.pretrain import run_pretrain
from pipelines.pretrain_flow import run_pretrain_flow
from pipelines.synth import run_synth
from tests.conftest import SMALL

REPO = Path(__file__).resolve().parents[1]
QUIET = {"echo": lambda _: None}
#: Two readers, batches of 16 and 20 steps: each epoch of the small drive is a few steps, so a
#: run crosses epochs and a stop falls in the middle of one.
CFG = PretrainConfig(steps=20, batch_size=16, channel_scale=0.125, workers=2)


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Six seconds of driving: 90 front frames, 270 camera images, in three ingest units (an
    image file each, for the ranks to share)."""
    root = tmp_path_factory.mktemp("pretrain")
    made = run_synth(root / "d.mcap", "mcap", replace(SMALL, minutes=0.1))
    run_ingest([made.log], made.profile, root / "d", IngestConfig(workers=1, unit_s=2.0))
    return root / "d"


def pretrain(kind: str, drive: Path, out: Path, cfg: PretrainConfig, **options: object) -> dict:
    if kind == "flow":
        return run_pretrain_flow([drive], out, cfg, **QUIET, **options)  # type: ignore[arg-type]
    return run_pretrain([drive], out, cfg, **QUIET, **options)  # type: ignore[arg-type]


@pytest.mark.parametrize("kind", ["perception", "flow"])
def test_a_pretraining_stopped_and_resumed_writes_the_straight_runs_bytes(
    drive: Path, tmp_path: Path, kind: str
) -> None:
    # The flow's epoch (89 pairs) is longer than its run: perception's crosses epochs.
    cfg = CFG if kind == "perception" else replace(CFG, steps=8, batch_size=8)
    straight = tmp_path / "straight.safetensors"
    pretrain(kind, drive, straight, cfg)
    assert not pretrain_checkpoint(straight).exists()  # gone once the weights are written
    halves = tmp_path / "halves.safetensors"
    for first_part in (3, 4):  # 3: a reader's batch is next, not the first reader's
        stopped = pretrain(kind, drive, halves, cfg, stop_after=first_part, resume=True)
        assert "stopped_at" in stopped and not halves.exists()
        assert is_pretrain_checkpoint(pretrain_checkpoint(halves))
    assert stopped == {"stopped_at": 7}
    pretrain(kind, drive, halves, cfg, resume=True)
    assert halves.read_bytes() == straight.read_bytes()
    assert not pretrain_checkpoint(halves).exists()


def test_a_finished_pretraining_is_left_alone_and_another_configuration_is_refused(
    drive: Path, tmp_path: Path
) -> None:
    weights = tmp_path / "p.safetensors"
    cfg = replace(CFG, steps=3)
    summary = pretrain("perception", drive, weights, cfg)
    before = weights.stat().st_mtime_ns
    assert pretrain("perception", drive, weights, cfg, resume=True) == as_recorded(summary)
    assert weights.stat().st_mtime_ns == before
    with pytest.raises(DrivelogError, match="weights of another configuration or other data"):
        pretrain("perception", drive, weights, replace(cfg, lr=1e-4), resume=True)
    # A checkpoint of another configuration is refused too, and kept.
    pretrain("perception", drive, tmp_path / "q.safetensors", cfg, stop_after=1)
    with pytest.raises(DrivelogError, match="--resume with another configuration"):
        pretrain("perception", drive, tmp_path / "q.safetensors", replace(cfg, seed=1), resume=True)
    assert is_pretrain_checkpoint(pretrain_checkpoint(tmp_path / "q.safetensors"))


@pytest.mark.parametrize("kind", ["perception", "flow"])
def test_a_users_file_where_the_checkpoint_goes_is_refused_and_kept(
    drive: Path, tmp_path: Path, kind: str
) -> None:
    weights = tmp_path / "w.safetensors"
    users = pretrain_checkpoint(weights)
    users.write_text("my notes")
    with pytest.raises(DrivelogError, match="not a drivelog pretraining checkpoint"):
        pretrain(kind, drive, weights, replace(CFG, steps=2))
    assert users.read_text() == "my notes" and not weights.exists()


def test_the_command_line_stops_and_resumes(
    drive: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    weights = tmp_path / "p.safetensors"
    command = ["pretrain", str(drive), "--out", str(weights), "--steps", "4"]
    command += ["--batch-size", "8", "--channel-scale", "0.125", "--workers", "0"]
    assert main([*command, "--stop-after", "2"]) == 0
    assert "stopped at step 2 of 4; continue with --resume" in capsys.readouterr().out
    # The checkpoint is no WEIGHTS to refuse: --resume goes on from it.
    assert main([*command, "--resume"]) == 0
    said = capsys.readouterr()
    assert f"resuming {pretrain_checkpoint(weights)} at step 2" in said.err
    assert f"weights: {weights}" in said.out
    assert set(load_file(str(weights))) and not pretrain_checkpoint(weights).exists()
    assert main([*command, "--resume"]) == 0  # finished: nothing to do
    assert "already trained (4 steps)" in capsys.readouterr().err


def test_more_ranks_than_pieces_of_data_is_one_line(tmp_path: Path, drive: Path) -> None:
    import drivelog.trainer

    four_ranks = (0, 4, torch.device("cpu"))  # what torchrun would give, without starting it
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(drivelog.trainer, "distributed", lambda: four_ranks)
        with pytest.raises(DrivelogError, match=r"3 image files \(ingest units\) for 4 ranks"):
            pretrain("perception", drive, tmp_path / "w.safetensors", CFG)


@pytest.mark.parametrize(
    "flow",
    # Perception under torchrun is slow-marked: the flow model's is the case of the two that
    # needs it (several forward passes of the model for one step under DDP).
    [pytest.param(False, marks=pytest.mark.slow), True],
)
def test_two_ranks_under_torchrun_write_one_weights_file(
    drive: Path, tmp_path: Path, flow: bool
) -> None:
    """Gloo DDP on two processes: each rank reads its own share of the images (or frame pairs)
    and half of each batch; rank 0 alone writes."""
    weights = tmp_path / "w.safetensors"
    command = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2"]
    command += ["--master-port", str(29521 + flow), "-m", "cli.main", "pretrain", str(drive)]
    command += [
        "--out",
        str(weights),
        "--steps",
        "3",
        "--batch-size",
        "8",
        "--channel-scale",
        "0.125",
    ]
    command += ["--workers", "1", *(["--flow"] if flow else [])]
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert done.stdout.count("weights: ") == 1  # one rank reports, one file
    assert set(load_file(str(weights))) and not pretrain_checkpoint(weights).exists()
