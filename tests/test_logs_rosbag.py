"""The ROS 1 and ROS 2 reading layer against bags written by the real tools."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from drivelog import LogError, open_log
from tests.conftest import ROS1, ROSBAG2

pytestmark = pytest.mark.shared_data


def count(path: Path) -> int:
    with open_log(path) as log:
        return sum(1 for _ in log.messages(decode=False))


@pytest.mark.parametrize(
    ("bag", "messages"),
    [
        ("rosbag2_tests/resources/sqlite3/cdr_test", 7),
        ("rosbag2_tests/resources/mcap/cdr_test", 7),
        ("rosbag2_tests/resources/sqlite3/cdr_test/cdr_test_0.db3", 7),
        ("rosbag2_py/test/resources/mcap/wbag", 6074),
        ("rosbag2_py/test/resources/mcap/reindex_test_bags/multiple_files", 3177),
        ("ros2bag/test/resources/empty_bag", 0),
    ],
)
def test_ros2_bag_reads_every_message(bag: str, messages: int) -> None:
    assert count(ROSBAG2 / bag) == messages


def test_split_bag_without_metadata_is_merged_in_time_order() -> None:
    folder = ROSBAG2 / "rosbag2_py/test/resources/mcap/reindex_test_bags/multiple_files"
    assert not (folder / "metadata.yaml").exists()
    assert len(list(folder.glob("*.mcap"))) == 3
    with open_log(folder) as log:
        times = [m.log_time_ns for m in log.messages(decode=False)]
    assert times == sorted(times)


def test_split_bag_with_metadata_reads_all_five_files_in_order() -> None:
    with open_log(ROSBAG2 / "rosbag2_py/test/resources/mcap/wbag") as log:
        topics = log.topics()
        times = [m.log_time_ns for m in log.messages(decode=False)]
    assert len(topics) == 8 and times == sorted(times)


def test_ros2_messages_decode_with_the_bags_own_definitions() -> None:
    with open_log(ROSBAG2 / "rosbag2_tests/resources/sqlite3/cdr_test") as log:
        first = next(iter(log.messages(["/test_topic"])))
    assert first.msgtype == "test_msgs/msg/BasicTypes"
    assert hasattr(first.message, "int32_value")


@pytest.mark.parametrize("name", ["example.bag", "example-bz2.bag", "example-lz4.bag"])
def test_ros1_bag_reads_every_message_of_each_compression(name: str) -> None:
    assert count(ROS1 / name) == 8647


def test_ros1_unsorted_chunks_come_out_in_time_order() -> None:
    with open_log(ROS1 / "example-unsorted-chunks.bag") as log:
        times = [m.log_time_ns for m in log.messages()]
    assert len(times) == 3 and times == sorted(times)


def test_ros1_messages_decode_and_carry_header_stamps() -> None:
    with open_log(ROS1 / "example.bag") as log:
        stamped = [m for m in log.messages(["/tf"])][:5]
    assert stamped and all(isinstance(m.message.transforms, list) for m in stamped)


def test_ros1_bag_without_messages_reads_as_empty() -> None:
    assert count(ROS1 / "no-messages.bag") == 0


def test_empty_file_fails_with_one_line() -> None:
    with pytest.raises(LogError, match="the file is empty"):
        open_log(ROS1 / "empty-file.bag")


def test_truncated_ros1_bag_fails_with_one_line(tmp_path: Path) -> None:
    data = (ROS1 / "example.bag").read_bytes()
    cut = tmp_path / "cut.bag"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(LogError, match=r"cut\.bag: cannot open the bag: ") as info:
        open_log(cut)
    assert "\n" not in str(info.value)


def test_service_event_bag_lists_topics_but_names_the_undecodable_type() -> None:
    bag = ROSBAG2 / "rosbag2_tests/resources/mcap/bag_with_topics_and_service_events"
    with open_log(bag) as log:
        assert "/test_service1/_service_event" in log.topics()
        assert count(bag) == 10
        with pytest.raises(LogError) as info:
            list(log.messages(["/test_service1/_service_event"]))
    message = str(info.value)
    assert "topic /test_service1/_service_event" in message
    assert "test_msgs/srv/BasicTypes_Event" in message
    assert "\n" not in message


def test_the_healthy_topics_of_the_service_event_bag_still_decode() -> None:
    bag = ROSBAG2 / "rosbag2_tests/resources/mcap/bag_with_topics_and_service_events"
    with open_log(bag) as log:
        decoded = list(log.messages(["/test_topic1", "/test_topic2"]))
    assert len(decoded) == 2


def test_bag_folder_without_storage_files_fails_with_one_line(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("not a bag")
    with pytest.raises(LogError, match=r"neither metadata\.yaml nor \.db3/\.mcap files"):
        open_log(tmp_path)


def test_unknown_file_kind_lists_what_is_read(tmp_path: Path) -> None:
    odd = tmp_path / "drive.csv"
    odd.write_text("t,x\n")
    with pytest.raises(LogError, match=r"unknown log kind '\.csv'; drivelog reads \.mcap, \.bag"):
        open_log(odd)


def test_missing_path_fails_with_one_line(tmp_path: Path) -> None:
    with pytest.raises(LogError, match="no such file or folder"):
        open_log(tmp_path / "nope.mcap")


def test_truncated_db3_fails_with_one_line_naming_the_database(tmp_path: Path) -> None:
    src = ROSBAG2 / "rosbag2_transport/test/resources/sqlite3/test_bag_for_seek"
    dst = tmp_path / "bag"
    shutil.copytree(src, dst)
    db = next(dst.glob("*.db3"))
    db.chmod(0o644)
    db.write_bytes(db.read_bytes()[:2048])
    with pytest.raises(LogError, match=r"cannot open the bag: .*db3.*malformed") as info:
        open_log(dst)
    assert "\n" not in str(info.value)


def test_a_metadata_yaml_cannot_lead_out_of_its_bag(tmp_path: Path) -> None:
    """A ROS 2 bag's metadata.yaml names its storage files: a hostile one naming a file
    outside the bag folder reads that name inside the folder only (issue 34, item 5)."""
    source = ROSBAG2 / "rosbag2_tests/resources/sqlite3/cdr_test"
    bag = tmp_path / "bags" / "cdr_test"
    shutil.copytree(source, bag)
    (storage,) = bag.glob("*.db3")
    outside = tmp_path / "outside.db3"
    storage.rename(outside)  # the only copy of the data now lies outside the bag
    metadata = bag / "metadata.yaml"
    text = metadata.read_text().replace(storage.name, f"../../{outside.name}")
    assert f"../../{outside.name}" in text
    metadata.write_text(text)
    with pytest.raises(LogError, match=r"cdr_test: cannot open the bag"):
        count(bag)
    (bag / outside.name).write_bytes(outside.read_bytes())  # the same name, inside: read
    assert count(bag) == 7
