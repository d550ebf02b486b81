"""Vehicle profiles: the documented example loads; every mistake names its key."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from drivelog.errors import ProfileError
from drivelog.profile import load_profile

EXAMPLE = """
[clock]
source = "header"
camera_tolerance_ms = 5
max_signal_age_ms = 50
max_gap_s = 1.0

[images]
width = 320
height = 180
jpeg_quality = 90

[cameras]
front = "/camera/front/image/compressed"
left = "/camera/left/image/compressed"
right = "/camera/right/image/compressed"

[can]
topic = "/can/rx"
dbc = "car.dbc"

[signals.speed]
can_message = "WHEEL_SPEEDS"
can_signals = ["WHEEL_SPEED_FL", "WHEEL_SPEED_FR", "WHEEL_SPEED_RL", "WHEEL_SPEED_RR"]
reduce = "mean"
scale = 0.2777778

[signals.steering]
can_message = "STEER_ANGLE_SENSOR"
can_signals = ["STEER_ANGLE", "STEER_FRACTION"]
reduce = "sum"
full_scale = 450.0

[signals.throttle]
topic = "/vehicle/throttle"
field = "data"

[position]
topic = "/gnss/fix"
"""


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "car.toml"
    path.write_text(text)
    return path


def test_the_documented_example_loads(tmp_path: Path) -> None:
    profile = load_profile(write(tmp_path, EXAMPLE))
    assert profile.cameras.front == "/camera/front/image/compressed"
    assert profile.signals["speed"].can_signals[3] == "WHEEL_SPEED_RR"
    assert profile.signals["steering"].full_scale == 450.0
    assert profile.signals["throttle"].field == "data"
    (bus,) = profile.can
    assert bus.dbc_path(profile.path) == tmp_path / "car.dbc"
    assert profile.clock.camera_tolerance_ms == 5.0
    assert profile.images.width == 320


def test_defaults_fill_what_is_left_out(tmp_path: Path) -> None:
    minimal = (
        '[cameras]\nfront = "/f"\n[signals.speed]\ntopic = "/v"\nfield = "data"\n'
        '[signals.steering]\ntopic = "/s"\nfield = "data"\n'
    )
    profile = load_profile(write(tmp_path, minimal))
    assert profile.clock.max_gap_s == 1.0 and profile.images.jpeg_quality == 90


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (
            ("camera_tolerance_ms = 5", "camera_tolerence_ms = 5"),
            r"\[clock\] unknown key 'camera_tolerence_ms'; allowed: source, camera_tolerance_ms",
        ),
        (("width = 320", 'width = "320"'), r"images\.width must be a whole number, got '320'"),
        (('source = "header"', 'source = "gps"'), r"clock\.source must be one of 'header', 'log'"),
        (('reduce = "mean"', 'reduce = "max"'), r"signals\.speed\.reduce must be one of"),
        (
            ("[signals.throttle]", "[signals.thrust]"),
            r"unknown signal \[signals\.thrust\]; allowed",
        ),
        (("[position]", "[positions]"), r"unknown table \[positions\]; allowed"),
        (
            ('front = "/camera/front/image/compressed"\n', ""),
            r"cameras.front is required: it is the frames' clock",
        ),
        (('field = "data"', ""), r"\[signals\.throttle\] topic needs field"),
        (
            ("full_scale = 450.0", "full_scale = 0"),
            r"signals\.steering\.full_scale must be from 1e-12 to 1e\+12 in size, of either "
            r"sign, got 0\.0",
        ),
        # Out of range: each of these loaded and silently spoilt the dataset.
        (("full_scale = 450.0", "full_scale = inf"), r"steering\.full_scale must be a finite"),
        (
            ("max_gap_s = 1.0", "max_gap_s = -1"),
            r"clock\.max_gap_s must be above 0 and at most 3,600, got -1\.0",
        ),
        (("max_gap_s = 1.0", "max_gap_s = nan"), r"clock\.max_gap_s must be a finite number"),
        (
            ("camera_tolerance_ms = 5", "camera_tolerance_ms = -5"),
            r"clock\.camera_tolerance_ms must be from 0 to 1,000, got -5\.0",
        ),
        (
            ("max_signal_age_ms = 50", "max_signal_age_ms = -1"),
            r"clock\.max_signal_age_ms must be from 0 to 10,000",
        ),
        (("scale = 0.2777778", "scale = 0"), r"signals\.speed\.scale must be from 1e-12"),
        (("width = 320", "width = 0"), r"images\.width must be from 8 to 4,096, got 0"),
        (("jpeg_quality = 90", "jpeg_quality = 101"), r"jpeg_quality must be from 1 to 100"),
        (
            ("[position]", "[vehicle]\nwheelbase_m = -2.7\n[position]"),
            r"vehicle\.wheelbase_m must be above 0",
        ),
        (
            (
                "[position]",
                "[signals.brake]\ntopic = '/b'\nfield = 'data'\nmax_age_ms = -3\n[position]",
            ),
            r"signals\.brake\.max_age_ms must be from 0 to 10,000",
        ),
        # A long value is cut short, never printed whole.
        (('topic = "/gnss/fix"', f"topic = {list(range(500))}"), r"got \[0, 1, 2, .{30,50}\.\.\.$"),
        (
            ('left = "/camera/left/image/compressed"', 'left = "/camera/front/image/compressed"'),
            r"cameras\.left = '/camera/front/image/compressed' is also cameras\.front; each "
            "camera needs a topic of its own",
        ),
        (
            ('["STEER_ANGLE", "STEER_FRACTION"]', '["STEER_ANGLE", "STEER_ANGLE"]'),
            r"\[signals\.steering\] can_signals names STEER_ANGLE twice",
        ),
    ],
)
def test_mistakes_name_the_key(tmp_path: Path, edit: tuple[str, str], message: str) -> None:
    with pytest.raises(ProfileError, match=message) as info:
        load_profile(write(tmp_path, EXAMPLE.replace(*edit)))
    assert str(tmp_path / "car.toml") in str(info.value)


def test_can_signals_without_a_can_table_are_an_error(tmp_path: Path) -> None:
    text = EXAMPLE.replace('[can]\ntopic = "/can/rx"\ndbc = "car.dbc"\n', "")
    with pytest.raises(
        ProfileError, match=r"\[signals\.speed\] reads CAN but the profile has no \[can\]"
    ):
        load_profile(write(tmp_path, text))


def test_speed_and_steering_are_required(tmp_path: Path) -> None:
    text = EXAMPLE.replace("[signals.steering]", "[signals.brake]")
    with pytest.raises(ProfileError, match=r"missing required signal \[signals\.steering\]"):
        load_profile(write(tmp_path, text))


def test_bad_toml_is_one_line(tmp_path: Path) -> None:
    with pytest.raises(ProfileError, match="not valid TOML"):
        load_profile(write(tmp_path, "[clock\nsource="))


def test_a_profile_that_is_a_folder_or_binary_is_one_line(tmp_path: Path) -> None:
    (tmp_path / "folder.toml").mkdir()
    with pytest.raises(ProfileError, match=r"folder\.toml: a folder, not a profile"):
        load_profile(tmp_path / "folder.toml")
    (tmp_path / "photo.toml").write_bytes(b"\xff\xd8\xff\xe0 JFIF")
    with pytest.raises(ProfileError, match=r"photo\.toml: not a text file"):
        load_profile(tmp_path / "photo.toml")


def test_a_missing_profile_is_one_line(tmp_path: Path) -> None:
    with pytest.raises(ProfileError, match="no such profile"):
        load_profile(tmp_path / "nope.toml")


def test_a_topic_the_log_lacks_is_named_with_the_logs_topics(tmp_path: Path) -> None:
    profile = load_profile(write(tmp_path, EXAMPLE))
    with pytest.raises(
        ProfileError,
        match=r"cameras\.left = '/camera/left/image/compressed' is not in drive\.mcap; "
        r"its topics are: /camera/front/image/compressed, /can/rx",
    ):
        profile.check_topics(["/camera/front/image/compressed", "/can/rx"], "drive.mcap")


def test_a_topic_whose_type_cannot_fill_its_role_is_one_line(
    synth_logs: dict, tmp_path: Path
) -> None:
    """A label topic that is a JPEG stream, or a camera that is GNSS, crashed ingest as
    `AttributeError ... (a bug in drivelog)` (issues 34, 36)."""
    from drivelog.logs import open_log

    synth = synth_logs["mcap"]
    with open_log(synth.log) as log:
        topics = log.topics()
    text = synth.profile.read_text()
    cases = [
        (
            text + '\n[labels]\nflow = "/camera/front/image/compressed"\n',
            r"labels\.flow = '/camera/front/image/compressed' is a sensor_msgs/msg/"
            r"CompressedImage in drive\.mcap; labels read Image, RawImage messages",
        ),
        (
            text.replace('front = "/camera/front/image/compressed"', 'front = "/gnss/fix"'),
            r"cameras\.front = '/gnss/fix' is a sensor_msgs/msg/NavSatFix in drive\.mcap; "
            r"cameras read CompressedImage, Image, RawImage messages",
        ),
    ]
    for changed, message in cases:
        assert changed != text
        path = tmp_path / "hostile.toml"
        path.write_text(changed)
        shutil.copyfile(synth.dbc, tmp_path / synth.dbc.name)
        with pytest.raises(ProfileError, match=message):
            load_profile(path).check_topics(topics, "drive.mcap")
    load_profile(synth.profile).check_topics(topics, "drive.mcap")
