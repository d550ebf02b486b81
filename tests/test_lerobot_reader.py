"""LeRobot's own dataset code opens drivelog's LeRobot export (slow: builds an environment).

The environment is a fresh venv with the CPU torch pin and `lerobot-dataset` (LeRobot's
dataset code, standalone) at the versions in tests/lerobot/requirements.txt. torchvision is
not installed: the registry's wheels are CUDA builds that do not load against the CPU torch,
and lerobot-dataset does not require it. tests/lerobot/torchvision stands in for exactly the
three pieces that dataset loading imports (`transforms.ToTensor`, `set_video_backend`,
`io.VideoReader` on PyAV, as torchvision's pyav backend is); everything else is LeRobot's.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from drivelog import open_dataset
from drivelog.lerobot import read_columns
from tests.test_lerobot import PSNR_DB, datasets, export, psnr, source_frames  # noqa: F401

HERE = Path(__file__).parent / "lerobot"
TORCH_PIN = "torch==2.13.0"  # the Makefile's

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def lerobot_python(tmp_path_factory: pytest.TempPathFactory) -> Path:
    venv = tmp_path_factory.mktemp("lerobot-venv") / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    python = venv / "bin" / "python"
    pip = [str(python), "-m", "pip", "install", "-q", "--disable-pip-version-check"]
    subprocess.run([*pip, "--no-deps", TORCH_PIN], check=True)
    subprocess.run([*pip, "--no-deps", "-r", str(HERE / "requirements.txt")], check=True)
    return python


@pytest.fixture(scope="module")
def read(lerobot_python: Path, export: Path, tmp_path_factory: pytest.TempPathFactory) -> dict:  # noqa: F811
    out = tmp_path_factory.mktemp("lerobot-read")
    env = {**os.environ, "PYTHONPATH": str(HERE), "HF_HUB_OFFLINE": "1"}
    script = HERE / "read_with_lerobot.py"
    subprocess.run([str(lerobot_python), str(script), str(export), str(out)], check=True, env=env)
    result = json.loads((out / "result.json").read_text())
    result["out"] = out
    return result


def test_lerobot_counts_the_frames_episodes_and_tasks(read: dict, export: Path) -> None:  # noqa: F811
    info = json.loads((export / "meta" / "info.json").read_text())
    assert read["len"] == info["total_frames"] and read["episodes"] == 3 and read["fps"] == 15
    tasks = pq.read_table(export / "meta" / "tasks.parquet").to_pandas()
    assert read["tasks"] == list(tasks.index) and {"go straight", "turn left"} <= set(read["tasks"])
    assert read["batch"]["action"] == [8, 15, 2]
    assert (
        read["batch"]["observation.signal_window"][1:]
        == info["features"]["observation.signal_window"]["shape"]
    )


def test_delta_timestamps_give_the_next_frames_actions_padded_at_the_episode_end(
    read: dict,
    export: Path,  # noqa: F811
) -> None:
    data = read_columns(export, ["action", "episode_index"])
    episode = data["episode_index"].ravel()
    for index, item in read["picked"].items():
        i = int(index)
        ahead = i + np.arange(15)
        inside = (ahead < len(episode)) & (
            episode[np.minimum(ahead, len(episode) - 1)] == episode[i]
        )
        assert item["action_is_pad"] == (~inside).tolist()
        last = ahead[inside][-1]
        want = data["action"][np.where(inside, ahead, last)]  # padded with the episode's last
        assert np.allclose(item["action"], want)
        assert item["front_is_pad"] == [item["frame_index"] == 0, False]


def test_decoded_video_frames_are_drivelogs_images_within_the_codecs_error(
    read: dict,
    datasets: tuple,  # noqa: F811
) -> None:
    frames = source_frames(datasets)
    sources = [open_dataset(d) for d in datasets]
    for index in read["picked"]:
        i = int(index)
        pair = np.load(read["out"] / f"front-{index}.npy")  # the frame before, and this one
        for got, row in zip(pair, (max(i - 1, 0), i), strict=True):
            if frames.iloc[row]["episode"] != frames.iloc[i]["episode"]:
                row = i  # padded with the episode's first frame
            r = frames.iloc[row]
            want = sources[int(r["source"])].image(
                "front", int(r["source_episode"]), int(r["frame"])
            )
            assert psnr(got, want) > PSNR_DB


def test_lerobots_own_statistics_of_the_rows_match_stats_json(read: dict) -> None:
    """mean, std, min, max and count of every row feature, as LeRobot computes them per
    episode and aggregates. Not the quantiles: LeRobot's are per-episode histogram estimates,
    averaged; ours are exact over all frames (tests/test_lerobot.py checks them against
    numpy). Not observation.position: LeRobot's NaN-blind statistics are NaN where a frame
    has no fix; ours leave those frames out. Not the std of timestamp_ns: LeRobot takes it as
    sqrt(E[x^2] - E[x]^2), which loses every digit for nanoseconds since 1970 (x^2 ~ 3e36);
    ours is computed about the mean."""
    theirs, ours = read["their_stats"], read["our_stats"]
    for key, stats in theirs.items():
        if key == "observation.position":
            continue
        for name in ("mean", "std", "min", "max", "count"):
            if (key, name) == ("timestamp_ns", "std"):
                continue
            assert np.allclose(ours[key][name], stats[name], rtol=1e-5, atol=1e-6), (key, name)


def test_a_dataset_written_by_lerobot_imports_annotates_balances_and_trains(
    lerobot_python: Path, tmp_path: Path
) -> None:
    """LeRobot's own writer, with names that are not drivelog's, and a known left turn (90
    degrees of yaw between 8 s and 12 s of the first of two 20 s episodes)."""
    from drivelog.config import ImportConfig, TrainConfig
    from pipelines.balance import run_balance
    from pipelines.export import run_export
    from pipelines.lerobot_import import run_import
    from pipelines.routes import run_routes
    from pipelines.train import run_train

    env = {**os.environ, "PYTHONPATH": str(HERE), "HF_HUB_OFFLINE": "1"}
    script, foreign = HERE / "write_with_lerobot.py", tmp_path / "foreign"
    given = tmp_path / "given.npy"
    subprocess.run(
        [str(lerobot_python), str(script), str(foreign), str(given)], check=True, env=env
    )
    cfg = ImportConfig(
        cameras={"front": "observation.images.cam_high"},
        signals={"speed": "observation.state:vel", "steering": "observation.state:steer"},
    )
    record = run_import(foreign, tmp_path / "ds", cfg)
    assert record["counts"]["kept_frames"] == 600 and record["counts"]["episodes"] == 2
    dataset = open_dataset(tmp_path / "ds")
    frames = dataset.frames()
    assert "command" not in frames  # its task is no route command: annotate-routes makes them
    pictures = np.load(given)
    for i in (0, 299, 300, 599):
        row = frames.iloc[i]
        assert (
            psnr(dataset.image("front", int(row["episode"]), int(row["frame"])), pictures[i]) > 25
        )
    routes = run_routes(tmp_path / "ds")
    assert routes["turns"] == {"left": 1, "right": 0}
    left = open_dataset(tmp_path / "ds").frames().query("command == 1")
    assert set(left["episode"]) == {0}
    run_balance(tmp_path / "ds")
    run_export([tmp_path / "ds"], tmp_path / "shards")
    tiny = {"channel_scale": 0.125, "workers": 0, "checkpoint_every": 10**6, "val_every": 10**6}
    summary = run_train(
        tmp_path / "shards",
        tmp_path / "run",
        TrainConfig(steps=3, batch_size=8, e2e=True, **tiny),
        echo=lambda _: None,
    )
    assert summary["status"] == "complete"
