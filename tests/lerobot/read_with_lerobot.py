"""Run by tests/test_lerobot_reader.py inside an environment with LeRobot's dataset code (and
the torchvision stand-in beside this file): open a drivelog export with LeRobot's own
`LeRobotDataset`, and write what it reads to OUT (JSON and an npz of video frames)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import torch
from ledataset.datasets.compute_stats import aggregate_stats, compute_episode_stats
from ledataset.datasets.lerobot_dataset import LeRobotDataset

root, out = sys.argv[1], sys.argv[2]
N = 15  # the motion plan: the action now and at the next 14 frames
delta = {"action": [k / 15 for k in range(N)], "observation.images.front": [-1 / 15, 0.0]}
dataset = LeRobotDataset("drivelog/export", root=root, video_backend="pyav", delta_timestamps=delta)
episodes = dataset.meta.episodes
picked = {}
for e in range(dataset.num_episodes):
    start, end = int(episodes[e]["dataset_from_index"]), int(episodes[e]["dataset_to_index"])
    for index in (start, start + 30, end - 5):
        item = dataset[index]
        picked[str(index)] = {
            "episode_index": int(item["episode_index"]),
            "frame_index": int(item["frame_index"]),
            "task": item["task"],
            "action": item["action"].tolist(),
            "action_is_pad": item["action_is_pad"].tolist(),
            "front_is_pad": item["observation.images.front_is_pad"].tolist(),
            "window": list(item["observation.signal_window"].shape),
        }
        frames = (item["observation.images.front"] * 255).round().to(torch.uint8)
        np.save(f"{out}/front-{index}.npy", frames.permute(0, 2, 3, 1).numpy())
# LeRobot's own statistics of the rows, episode by episode, then aggregated as it does.
table = dataset.hf_dataset.with_format("numpy")
keys = [
    k for k, f in dataset.meta.features.items() if f["dtype"] not in ("video", "image", "string")
]
per_episode = []
for e in range(dataset.num_episodes):
    start, end = int(episodes[e]["dataset_from_index"]), int(episodes[e]["dataset_to_index"])
    rows = {k: np.asarray(table[start:end][k]) for k in keys}
    per_episode.append(compute_episode_stats(rows, {k: dataset.meta.features[k] for k in keys}))
theirs = aggregate_stats(per_episode)
loader = torch.utils.data.DataLoader(dataset, batch_size=8, shuffle=True, num_workers=0)
batch = next(iter(loader))
result = {
    "len": len(dataset),
    "episodes": dataset.num_episodes,
    "fps": dataset.fps,
    "tasks": list(dataset.meta.tasks.index),
    "picked": picked,
    "batch": {k: list(v.shape) for k, v in batch.items() if hasattr(v, "shape")},
    "their_stats": {
        k: {n: np.asarray(v).tolist() for n, v in s.items()} for k, s in theirs.items()
    },
    "our_stats": {
        k: {n: np.asarray(v).tolist() for n, v in s.items()} for k, s in dataset.meta.stats.items()
    },
}
Path(out, "result.json").write_text(json.dumps(result))
