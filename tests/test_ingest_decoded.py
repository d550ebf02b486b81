"""Ingest from decoded topics: raw images, Float32 signals, odometry; then routes from odometry."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from drivelog import open_dataset
from drivelog.logs.write import RosLogWriter
from pipelines.ingest import IngestConfig, run_ingest
from pipelines.routes import run_routes


def odometry(writer: RosLogWriter, stamp_ns: int, x: float, y: float) -> object:
    t = writer.store.types
    header = writer.messages.header(stamp_ns, "odom")
    point = t["geometry_msgs/msg/Point"](x=x, y=y, z=0.0)
    quat = t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)
    pose = t["geometry_msgs/msg/PoseWithCovariance"](
        pose=t["geometry_msgs/msg/Pose"](position=point, orientation=quat),
        covariance=np.zeros(36),
    )
    zero = t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
    twist = t["geometry_msgs/msg/TwistWithCovariance"](
        twist=t["geometry_msgs/msg/Twist"](linear=zero, angular=zero), covariance=np.zeros(36)
    )
    return t["nav_msgs/msg/Odometry"](header=header, child_frame_id="base", pose=pose, twist=twist)


def drive_path(t: np.ndarray, speed: float) -> tuple[np.ndarray, np.ndarray]:
    """80 m east, a left quarter circle of 10 m radius, then north."""
    s = t * speed
    arc = 10 * np.pi / 2
    x = np.where(s < 80, s, np.where(s < 80 + arc, 80 + 10 * np.sin((s - 80) / 10), 90))
    y = np.where(
        s < 80, 0, np.where(s < 80 + arc, 10 - 10 * np.cos((s - 80) / 10), 10 + s - 80 - arc)
    )
    return x, y


@pytest.fixture(scope="module")
def log(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("decoded")
    path = root / "decoded.bag"
    speed = 5.0
    events = []
    for k in range(40 * 15):  # 40 s of raw rgb8 frames at 15 Hz
        events.append((10**9 + k * 66_666_667 + 5_000_000, "/front", k))
    for k in range(40 * 50):  # speed, steering and odometry at 50 Hz
        t = 10**9 + k * 20_000_000
        events += [(t, "/speed", k), (t + 1, "/steer", k), (t + 2, "/odom", k)]
    events.sort()
    image = np.zeros((24, 32, 3), np.uint8)
    image[:, :16] = (255, 0, 0)  # left half red in rgb8
    with RosLogWriter(path, "ros1") as writer:
        writer.add_topic("/front", "sensor_msgs/msg/Image")
        writer.add_topic("/speed", "std_msgs/msg/Float32")
        writer.add_topic("/steer", "std_msgs/msg/Float32")
        writer.add_topic("/odom", "nav_msgs/msg/Odometry")
        for time_ns, topic, k in events:
            seconds = (time_ns - 10**9) / 1e9
            if topic == "/front":
                msg = writer.messages.image(time_ns, "front", "rgb8", image)
            elif topic == "/speed":
                msg = writer.messages.float32(speed)
            elif topic == "/steer":
                msg = writer.messages.float32(0.01 * k)
            else:
                x, y = drive_path(np.array([seconds]), speed)
                msg = odometry(writer, time_ns, float(x[0]), float(y[0]))
            writer.write(topic, time_ns, msg)
    profile = root / "p.toml"
    profile.write_text(
        '[clock]\nsource = "log"\n[images]\nwidth = 16\nheight = 12\n[cameras]\nfront = "/front"\n'
        '[signals.speed]\ntopic = "/speed"\nfield = "data"\n'
        '[signals.steering]\ntopic = "/steer"\nfield = "data"\nscale = 2.0\n'
        '[position]\ntopic = "/odom"\n'
    )
    return path, profile


def test_raw_images_and_decoded_signals_ingest(log: tuple[Path, Path], tmp_path: Path) -> None:
    path, profile = log
    record = run_ingest([path], profile, tmp_path / "ds", IngestConfig(workers=1))
    dataset = open_dataset(tmp_path / "ds")
    frames = dataset.frames()
    assert record["counts"]["front_frames"] == 600
    assert len(frames) >= 598  # the first frame may come before the first signal
    assert {"x", "y"} <= set(frames.columns) and "lat" not in frames.columns
    np.testing.assert_allclose(frames["speed"], 5.0)
    # Steering: the Float32 published at or before each frame (every 20 ms), scaled by 2.
    t = frames["timestamp_ns"].to_numpy()
    latest = (t - 10**9) // 20_000_000
    np.testing.assert_allclose(frames["steering"], 2 * np.float32(0.01) * latest, rtol=1e-5)
    rgb = dataset.image("front", 0, 10)
    assert rgb.shape == (12, 16, 3)
    assert rgb[6, 2, 0] > 200 and rgb[6, 13, 0] < 60  # red stays on the left


def test_routes_from_odometry_find_the_left_turn(log: tuple[Path, Path], tmp_path: Path) -> None:
    path, profile = log
    run_ingest([path], profile, tmp_path / "ds", IngestConfig(workers=1))
    record = run_routes(tmp_path / "ds")
    assert record["config"]["source"] == "odometry"
    assert [e["direction"] for e in record["events"]] == ["left"]
    assert record["events"][0]["angle_deg"] == pytest.approx(90, abs=5)


def test_a_misspelt_field_lists_the_fields_there_are(
    log: tuple[Path, Path], tmp_path: Path
) -> None:
    """A misspelt `field` said only that the field was missing (issue 36)."""
    from drivelog.errors import DrivelogError

    path, profile = log
    odometry_speed = tmp_path / "p.toml"
    odometry_speed.write_text(
        profile.read_text().replace(
            'topic = "/speed"\nfield = "data"', 'topic = "/odom"\nfield = "twist.twist.linaer.x"'
        )
    )
    with pytest.raises(DrivelogError) as err:
        run_ingest([path], odometry_speed, tmp_path / "ds", IngestConfig(workers=1))
    message = str(err.value)
    assert "has no field 'twist.twist.linaer.x'; its number fields: " in message
    assert "twist.twist.linear.x" in message and "pose.pose.position.x" in message
