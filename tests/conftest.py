"""Shared fixtures: the real data beside the repo, and small synthetic logs."""

from __future__ import annotations

import fcntl
import logging
import os
import re
import shutil
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import cv2
import fsspec
import numpy as np
import pytest

from drivelog.config import SynthConfig
from drivelog.logs.write import RosLogWriter
from drivelog.storage import StoragePath
from pipelines.synth import SynthOutputs, run_synth

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"
ROSBAG2 = SHARED_DATA / "rosbag2-test-resources"
ROS1 = SHARED_DATA / "ros1-bags"
RAV4 = SHARED_DATA / "comma2k19-rav4-seg40"
DBC = SHARED_DATA / "dbc"

RERUN = Path(sys.executable).parent / "rerun"


def verify_recording(recording: Path) -> None:
    """`rerun rrd verify`: Rerun's own check of a recording we wrote."""
    verify = subprocess.run([str(RERUN), "rrd", "verify", str(recording)], capture_output=True)
    assert verify.returncode == 0, verify.stderr


def entities(recording: Path) -> set[str]:
    """The entity paths of a recording that verifies, as `rerun rrd stats` lists them."""
    verify_recording(recording)
    stats = subprocess.run(
        [str(RERUN), "rrd", "stats", str(recording)], capture_output=True, text=True, check=True
    )
    return set(re.findall(r"^(/[\w/]+): \d+", stats.stdout, re.M))


def files(root: StoragePath) -> dict[str, bytes]:
    """Every file under a folder on any filesystem, hidden ones included, by relative path."""
    fs, base = fsspec.url_to_fs(str(root))
    return {
        name[len(base.rstrip("/")) + 1 :]: fs.cat_file(name)
        for name in fs.find(base)
        if not fs.isdir(name)
    }


#: A short, small synthetic drive: enough for every topic and a few turns.
SMALL = SynthConfig(minutes=0.5, seed=7, camera_size=(64, 36))


@pytest.fixture(autouse=True)
def _cli_logging_undone() -> Iterator[None]:
    """Undo what `cli.main` does to the library's loggers, so that a later test's caplog sees
    their records."""
    yield
    for name in ("drivelog", "pipelines"):
        logger = logging.getLogger(name)
        for handler in [h for h in logger.handlers if getattr(h, "drivelog_cli", False)]:
            logger.removeHandler(handler)
        logger.setLevel(logging.NOTSET)
        logger.propagate = True


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    if not SHARED_DATA.is_dir():
        skip = pytest.mark.skip(reason=f"the shared data is not at {SHARED_DATA}")
        for item in items:
            if "shared_data" in item.keywords:
                item.add_marker(skip)


def stamp(msg: object) -> int:
    """The header stamp of a decoded ROS message, in ns."""
    s = msg.header.stamp  # type: ignore[attr-defined]
    return int(s.sec) * 1_000_000_000 + int(s.nanosec)


def read_with_mcap(path: Path) -> list[tuple[str, object]]:
    """Every message of an MCAP file, decoded by mcap itself (not by drivelog)."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        return [(c.topic, m) for _, c, _, m in reader.iter_decoded_messages()]


@pytest.fixture(scope="session")
def synth_logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, SynthOutputs]:
    """The same small drive written in each of the three formats."""
    root = tmp_path_factory.mktemp("synth")
    names = {"mcap": "drive.mcap", "ros1": "drive.bag", "ros2": "drive_ros2"}
    return {fmt: run_synth(root / fmt / name, fmt, SMALL) for fmt, name in names.items()}


def pack_rav4(log: Path, buses: dict[int, str]) -> None:
    """The real RAV4 segment packed into an MCAP log: each CAN bus of `buses` (comma's `src`)
    on its topic, GNSS, a 20 Hz front camera."""
    raw = RAV4 / "processed_log" / "CAN" / "raw_can"
    t, address, src, data = (np.load(raw / n) for n in ("t", "address", "src", "data"))
    gnss = RAV4 / "processed_log" / "GNSS" / "live_gnss_ublox"
    gnss_t, fixes = np.load(gnss / "t"), np.load(gnss / "value")
    frame_t = np.load(RAV4 / "global_pose" / "frame_times")
    # preview.png, reduced to 160x120 so that 1200 copies stay small; still a real PNG.
    preview = cv2.imread(str(RAV4 / "preview.png"))
    png = cv2.imencode(".png", cv2.resize(preview, (160, 120), interpolation=cv2.INTER_AREA))[
        1
    ].tobytes()
    ns = lambda seconds: np.round(np.asarray(seconds) * 1e9).astype(np.int64)  # noqa: E731
    events = [(int(s), buses[src[k]], k) for k, s in enumerate(ns(t)) if src[k] in buses]
    events += [(int(s), "/gnss", k) for k, s in enumerate(ns(gnss_t))]
    events += [(int(s), "/camera", k) for k, s in enumerate(ns(frame_t))]
    events.sort()
    with RosLogWriter(log, "mcap") as writer:
        for topic in buses.values():
            writer.add_topic(topic, "can_msgs/msg/Frame")
        writer.add_topic("/gnss", "sensor_msgs/msg/NavSatFix")
        writer.add_topic("/camera", "sensor_msgs/msg/CompressedImage")
        make = writer.messages
        for time_ns, topic, k in events:
            if topic in buses.values():
                payload = np.frombuffer(data[k].ljust(8, b"\0"), np.uint8)
                msg = make.can_frame(time_ns, "can0", int(address[k]), payload)
            elif topic == "/gnss":
                msg = make.nav_sat_fix(
                    time_ns, "gps", float(fixes[k, 0]), float(fixes[k, 1]), 0.0, 1.0
                )
            else:
                msg = make.compressed_image(time_ns, "front", "png", png)
            writer.write(topic, time_ns, msg)


#: The RAV4 profile's signals, from the powertrain bus.
RAV4_SIGNALS = (
    '[signals.speed]\ncan_message = "WHEEL_SPEEDS"\n'
    'can_signals = ["WHEEL_SPEED_FL", "WHEEL_SPEED_FR", "WHEEL_SPEED_RL", "WHEEL_SPEED_RR"]\n'
    f'reduce = "mean"\nscale = {1 / 3.6!r}\n'
    "[signals.steering]           # in degrees here, to compare with comma\n"
    'can_message = "STEER_ANGLE_SENSOR"\ncan_signals = ["STEER_ANGLE", "STEER_FRACTION"]\n'
)


@pytest.fixture(scope="session")
def rav4_log(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """The real RAV4 segment packed into an MCAP log: CAN bus 0, GNSS, a 20 Hz front camera."""
    root = tmp_path_factory.mktemp("rav4")
    log = root / "rav4.mcap"
    pack_rav4(log, {0: "/can"})
    profile = root / "rav4.toml"
    profile.write_text(
        '[images]\nwidth = 80\nheight = 60\n[cameras]\nfront = "/camera"\n'
        f'[can]\ntopic = "/can"\ndbc = "{DBC / "toyota_nodsu_pt_generated.dbc"}"\n'
        + RAV4_SIGNALS
        + '[position]\ntopic = "/gnss"\n'
    )
    return log, profile


#: Drives for training: three for train/val, one held out (another town: another seed).
TRAIN_SEEDS, TEST_SEED = (11, 12, 13), 14
TRAINING = SynthConfig(minutes=1.0, camera_size=(64, 36))


def built_once(factory: pytest.TempPathFactory, name: str, build: Callable[[Path], Path]) -> Path:
    """A session's input that the test processes (pytest-xdist) share: the first to ask builds
    it into the run's common temporary folder, under a lock; the others wait and take it. Each
    process building its own cost the suite the build's time once more."""
    if "PYTEST_XDIST_WORKER" not in os.environ:
        return build(factory.mktemp(name))
    root = factory.getbasetemp().parent / name
    built = root.with_name(f"{name}.built")  # holds the built path, written last
    with root.with_name(f"{name}.lock").open("w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        if not built.exists():
            shutil.rmtree(root, ignore_errors=True)
            root.mkdir()
            built.write_text(str(build(root)))
    return Path(built.read_text())


@pytest.fixture(scope="session")
def training_shards(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Shards (with --flow) of three synth drives for train/val and a fourth for test, built
    once for every test process."""
    return built_once(tmp_path_factory, "training", _training_shards)


def _training_shards(root: Path) -> Path:
    from dataclasses import replace

    from drivelog.config import ExportConfig
    from pipelines.balance import run_balance
    from pipelines.export import run_export
    from pipelines.ingest import IngestConfig, run_ingest
    from pipelines.routes import run_routes

    def dataset(name: str, seeds: tuple[int, ...]) -> Path:
        logs, profile = [], None
        for seed in seeds:
            outputs = run_synth(root / f"{seed}.mcap", "mcap", replace(TRAINING, seed=seed))
            logs.append(outputs.log)
            profile = outputs.profile
        assert profile is not None
        run_ingest(logs, profile, root / name, IngestConfig(workers=2))
        run_routes(root / name)
        run_balance(root / name)
        return root / name

    train, test = dataset("train", TRAIN_SEEDS), dataset("test", (TEST_SEED,))
    out = root / "shards"
    run_export(
        [train], out, test=[test], cfg=ExportConfig(shard_mb=0.3, val_fraction=0.34, flow=True)
    )
    return out


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Callable[[str, bool], Path]]:
    """Mount a small tmpfs (full after a few hundred KiB), read-only if asked; skipped where
    this process may not mount."""
    mounted: list[Path] = []

    def mount(size: str, read_only: bool = False) -> Path:
        point = tmp_path / f"disk{len(mounted)}"
        point.mkdir()
        if shutil.which("mount") is None:
            pytest.skip("no mount command here")
        made = subprocess.run(
            ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(point)],
            capture_output=True,
        )
        if made.returncode != 0:
            pytest.skip("cannot mount a tmpfs here")
        mounted.append(point)
        (point / "inside").mkdir()
        if read_only:
            subprocess.run(["mount", "-o", "remount,ro", str(point)], check=True)
        return point

    yield mount
    for point in mounted:  # lazily if a file there is still open: never leave a mount behind
        if subprocess.run(["umount", str(point)], capture_output=True).returncode != 0:
            subprocess.run(["umount", "-l", str(point)], check=False)
