"""Shared fixtures: the real data beside the repo, and small synthetic logs."""

from __future__ import annotations

from pathlib import Path

import pytest

from drivelog.synth.log import SynthConfig
from pipelines.synth import SynthOutputs, run_synth

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"
ROSBAG2 = SHARED_DATA / "rosbag2-test-resources"
ROS1 = SHARED_DATA / "ros1-bags"
RAV4 = SHARED_DATA / "comma2k19-rav4-seg40"
DBC = SHARED_DATA / "dbc"

#: A short, small synthetic drive: enough for every topic and a few turns.
SMALL = SynthConfig(minutes=0.5, seed=7, camera_width=64, camera_height=36)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    if not SHARED_DATA.is_dir():
        skip = pytest.mark.skip(reason=f"the shared data is not at {SHARED_DATA}")
        for item in items:
            if "shared_data" in item.keywords:
                item.add_marker(skip)


@pytest.fixture(scope="session")
def synth_logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, SynthOutputs]:
    """The same small drive written in each of the three formats."""
    root = tmp_path_factory.mktemp("synth")
    names = {"mcap": "drive.mcap", "ros1": "drive.bag", "ros2": "drive_ros2"}
    return {fmt: run_synth(root / fmt / name, fmt, SMALL) for fmt, name in names.items()}
