"""Run by tests/test_lerobot_reader.py inside LeRobot's environment: write a driving dataset
with LeRobot's own writer (`LeRobotDataset.create`, `add_frame`, `save_episode`), under names
that are not drivelog's, for `drivelog import` to read. Also saves the frames it gave."""

from __future__ import annotations

import sys

import numpy as np
from ledataset.datasets.lerobot_dataset import LeRobotDataset

root, frames_out = sys.argv[1], sys.argv[2]
FPS, SPEED = 15, 8.0  # m/s
features = {
    "observation.images.cam_high": {
        "dtype": "video",
        "shape": (48, 64, 3),
        "names": ["height", "width", "channels"],
    },
    "observation.state": {"dtype": "float32", "shape": (3,), "names": ["vel", "steer", "yaw_rate"]},
    "action": {"dtype": "float32", "shape": (2,), "names": ["throttle", "steer"]},
}
dataset = LeRobotDataset.create("someone/drives", FPS, features, root=root, use_videos=True)
given = []
for episode in range(2):
    for k in range(20 * FPS):
        t = k / FPS
        # Episode 0 turns left by 90 degrees between 8 s and 12 s; episode 1 goes straight.
        yaw_rate = np.pi / 2 / 4 if episode == 0 and 8 <= t < 12 else 0.0
        picture = np.zeros((48, 64, 3), np.uint8)
        picture[:, :, 0] = (np.arange(64)[None, :] * 4 + k * 3) % 256  # moving stripes
        picture[:, :, 1] = np.arange(48)[:, None] * 5
        picture[:, :, 2] = 40 + 100 * episode
        given.append(picture)
        dataset.add_frame(
            {
                "observation.images.cam_high": picture,
                "observation.state": np.array([SPEED, yaw_rate / 2, yaw_rate], np.float32),
                "action": np.array([0.2, yaw_rate / 2], np.float32),
                "task": "drive to the depot",
            }
        )
    dataset.save_episode()
dataset.finalize()
np.save(frames_out, np.stack(given))
