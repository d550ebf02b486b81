"""Vehicle profiles: one TOML file that maps a log's layout to the roles drivelog needs.

Every table is a frozen dataclass; its fields are the keys the table accepts, with their types and
defaults. Unknown keys, missing required keys and wrong types are errors that name the key and the
table, and list what the table accepts.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from drivelog.errors import ProfileError
from drivelog.records import read_toml
from drivelog.settings import IMAGE_SIDE, IMAGE_SIZE, PERCENT, Range, build, number

#: The roles a signal can fill; each becomes a column of the frame table. `engaged` (1 while an
#: autonomy stack drove, 0 while a person did) and `intervention` (a takeover's type code at its
#: first frame, else -1) mark takeovers: what `drivelog drive` logs, and a fleet's logs can.
#: `expert_steering` and `expert_accel`: an expert's plan from the frame's state (steering, and
#: the acceleration it asks), which only `drivelog drive`'s logs carry (`export --relabel`).
SIGNAL_ROLES = (
    *("speed", "steering", "throttle", "brake", "yaw_rate"),
    *("engaged", "intervention", "expert_steering", "expert_accel"),
)
REQUIRED_SIGNALS = ("speed", "steering")
CAMERA_ROLES = ("front", "left", "right")
MILLISECONDS = Range(0, 1000)
SIGNAL_AGE = Range(0, 10_000)  # milliseconds
# A scale or full scale: never 0 (a division), never so large or small that a value overflows.
FACTOR = Range(1e-12, 1e12, either_sign=True)


@dataclass(frozen=True)
class ClockConfig:
    """How frames are timed and which frames are kept."""

    source: Literal["header", "log"] = "header"  # header stamps where present, else log time
    # Side camera vs front frame (the paper's rig: 5 ms).
    camera_tolerance_ms: float = number(5.0, MILLISECONDS)
    # An older signal value drops the frame (5 periods at 100 Hz).
    max_signal_age_ms: float = number(50.0, SIGNAL_AGE)
    # A longer front-camera gap starts a new episode (15 frames at 15 Hz).
    max_gap_s: float = number(1.0, Range(0, 3600, above=True))
    # A profile without cameras: frames at this rate (Hz), on multiples of its period in the
    # log's clock, wherever the speed signal has samples. A front camera is its own clock.
    rate_hz: float | None = number(None, Range(0, 1000, above=True))


@dataclass(frozen=True)
class ImageConfig:
    """The size and quality of the images the dataset stores."""

    width: int = number(IMAGE_SIZE[0], IMAGE_SIDE)
    height: int = number(IMAGE_SIZE[1], IMAGE_SIDE)
    jpeg_quality: int = number(90, PERCENT)


@dataclass(frozen=True)
class CameraConfig:
    """Camera topics by role; the front camera is the clock. A profile without cameras (CAN
    and GNSS only: routes and signal statistics, no images) sets `[clock] rate_hz` instead."""

    front: str | None = None
    left: str | None = None
    right: str | None = None


@dataclass(frozen=True)
class LabelConfig:
    """Per-pixel labels of the front camera, for perception pretraining (all optional).

    Raw `sensor_msgs/Image` topics stamped like the front camera: depth as 16UC1 in millimetres
    (or 32FC1 in metres), segmentation as mono8 class ids below `segmentation_classes`, optical
    flow as 32FC2 pixels (u, v; NaN where unknown) from the front frame before to this one, on
    the frame before's pixels (`drivelog pretrain --flow`).
    """

    depth: str | None = None
    segmentation: str | None = None
    segmentation_classes: int = number(0, Range(0, 256))
    flow: str | None = None


@dataclass(frozen=True)
class CanConfig:
    """A raw CAN topic (`can_msgs/msg/Frame`, one bus) and the DBC that describes it."""

    topic: str
    dbc: str  # relative to the profile file

    def dbc_path(self, profile_path: Path) -> Path:
        return (profile_path.parent / self.dbc).resolve()


@dataclass(frozen=True)
class SignalConfig:
    """Where one signal comes from, and how it becomes its unit.

    Either a decoded topic (`topic` and `field`) or CAN (`can_message` and `can_signals`, which
    `reduce` combines). The value is then `(value * scale + offset) / full_scale`.
    """

    topic: str | None = None
    field: str | None = None
    can_message: str | None = None
    can_signals: tuple[str, ...] = ()
    # The CAN topic (bus) of can_message, where several buses' DBCs have a message of its name;
    # else the one whose DBC has it (drivelog.ingest.profile_and_dbc fills it in).
    can_topic: str | None = None
    reduce: Literal["sum", "mean"] = "sum"
    scale: float = number(1.0, FACTOR)
    offset: float = number(0.0, Range(0, 1e12, either_sign=True))
    # This value maps to 1 (steering: the lock-to-centre angle).
    full_scale: float = number(1.0, FACTOR)
    # Overrides clock.max_signal_age_ms for this signal.
    max_age_ms: float | None = number(None, SIGNAL_AGE)

    @property
    def from_can(self) -> bool:
        return self.can_message is not None

    def convert(self, values: NDArray[np.float64]) -> NDArray[np.float64]:
        """Apply scale, offset and full scale."""
        return (values * self.scale + self.offset) / self.full_scale


@dataclass(frozen=True)
class PositionConfig:
    """The position topic: `sensor_msgs/NavSatFix`, `foxglove.LocationFix` or odometry."""

    topic: str


@dataclass(frozen=True)
class VehicleConfig:
    """Vehicle geometry for dead reckoning (bicycle model)."""

    wheelbase_m: float = number(2.7, Range(0, 30, above=True))
    # Steering-wheel angle / road-wheel angle.
    steering_ratio: float = number(15.0, Range(0, 100, above=True))
    # Steering = 1 at this steering-wheel angle.
    steering_wheel_max_deg: float = number(450.0, Range(0, 3600, above=True))


@dataclass(frozen=True)
class VehicleProfile:
    """A whole profile, as loaded and checked by `load_profile`."""

    path: Path
    cameras: CameraConfig
    signals: Mapping[str, SignalConfig]
    clock: ClockConfig = field(default_factory=ClockConfig)
    images: ImageConfig = field(default_factory=ImageConfig)
    can: tuple[CanConfig, ...] = ()  # one per CAN topic (bus), each with its DBC
    position: PositionConfig | None = None
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    labels: LabelConfig = field(default_factory=LabelConfig)

    def label_topics(self) -> dict[str, str]:
        """The front camera's label topics by kind (depth, segmentation, flow), where given."""
        kinds = {
            "depth": self.labels.depth,
            "segmentation": self.labels.segmentation,
            "flow": self.labels.flow,
        }
        return {kind: topic for kind, topic in kinds.items() if topic}

    @property
    def clock_topic(self) -> str:
        """The topic whose times frame a log: the front camera, or, in a profile without
        cameras, the speed signal's topic (its CAN bus once `resolve_can_topics` has named it;
        the one [can] topic before)."""
        if self.cameras.front:
            return self.cameras.front
        speed = self.signals["speed"]
        return str(speed.topic or speed.can_topic or self.can[0].topic)

    def topics(self) -> dict[str, str]:
        """Every topic the profile reads, mapped to the key that names it."""
        out = {}
        for role in CAMERA_ROLES:
            topic = getattr(self.cameras, role)
            if topic:
                out[topic] = f"cameras.{role}"
        for bus in self.can:
            out[bus.topic] = "can.topic" if len(self.can) == 1 else f'can."{bus.topic}"'
        for name, sig in self.signals.items():
            if sig.topic:
                out[sig.topic] = f"signals.{name}.topic"
        if self.position is not None:
            out[self.position.topic] = "position.topic"
        for kind, topic in self.label_topics().items():
            out[topic] = f"labels.{kind}"
        return out

    def check_topics(self, log_topics: Iterable[str] | Mapping[str, Any], log_name: str) -> None:
        """Raise a ProfileError naming the first profile topic the log lacks, with the log's;
        given the log's topics with their types (`LogReader.topics()`), also one whose type
        cannot fill its role: a camera that is no image, a label that is no raw image."""
        present = set(log_topics)
        for topic, key in self.topics().items():
            if topic not in present:
                raise ProfileError(
                    f"{self.path}: {key} = '{topic}' is not in {log_name}; its topics are: "
                    + (", ".join(sorted(present)) or "(none)")
                )
        if not isinstance(log_topics, Mapping):
            return
        for bus in self.can:
            msgtype = str(getattr(log_topics.get(bus.topic), "msgtype", ""))
            if msgtype not in CAN_TYPES:
                kind = msgtype or "topic of unknown type"
                key = "can.topic" if len(self.can) == 1 else "a [can] topic"
                raise ProfileError(
                    f"{self.path}: {key} = '{bus.topic}' is a {kind} in {log_name}; "
                    f"[can] reads {' or '.join(CAN_TYPES)} messages"
                )
        images = [(f"cameras.{r}", getattr(self.cameras, r), "cameras") for r in CAMERA_ROLES]
        images += [(f"labels.{k}", t, "labels") for k, t in self.label_topics().items()]
        for key, topic, kind in images:
            msgtype = str(getattr(log_topics.get(topic), "msgtype", "")) if topic else ""
            if topic and type_name(msgtype) not in _IMAGE_TYPES[kind]:
                raise ProfileError(
                    f"{self.path}: {key} = '{topic}' is a {msgtype or 'topic of unknown type'} "
                    f"in {log_name}; {kind} read {', '.join(_IMAGE_TYPES[kind])} messages"
                )

    def to_dict(self) -> dict[str, Any]:
        """The profile as plain data, for the record of an output: as a profile of one CAN bus
        was written before several could be (so that its outputs' records stay the same)."""
        out = dataclasses.asdict(self)
        out["path"] = str(self.path)
        out["can"] = out["can"][0] if len(self.can) == 1 else out["can"] or None
        for signal in out["signals"].values():
            if signal["can_topic"] is None:
                del signal["can_topic"]
        return out


def type_name(msgtype: str) -> str:
    """A message type's own name, whatever its package and schema spelling:
    `sensor_msgs/msg/Image`, `sensor_msgs/Image` and `foxglove.RawImage` give Image, RawImage."""
    return msgtype.rsplit("/", 1)[-1].rsplit(".", 1)[-1]


#: The raw CAN frame type, in its ROS 2 and ROS 1 spellings.
CAN_TYPES = ("can_msgs/msg/Frame", "can_msgs/Frame")
#: The message types (by their last name) that a camera and a label topic can be.
_IMAGE_TYPES = {
    "cameras": ("CompressedImage", "Image", "RawImage"),
    "labels": ("Image", "RawImage"),
}


def _table(cls: type[Any], table: Any, where: str, source: Path) -> Any:
    """Make `cls` from a TOML table, naming the file and key in every error."""
    return build(cls, table, where, source, ProfileError)


def _check_signal(name: str, sig: SignalConfig, buses: tuple[str, ...], source: Path) -> None:
    where = f"{source}: [signals.{name}]"
    if sig.from_can == (sig.topic is not None):
        raise ProfileError(f"{where} needs either topic and field, or can_message and can_signals")
    if sig.from_can:
        if not sig.can_signals:
            raise ProfileError(f"{where} can_message needs can_signals (a list of DBC signals)")
        twice = sorted({s for s in sig.can_signals if sig.can_signals.count(s) > 1})
        if twice:  # summed twice, a wheel-speed pair would double the speed
            raise ProfileError(f"{where} can_signals names {twice[0]} twice")
        if not buses:
            raise ProfileError(f"{where} reads CAN but the profile has no [can] table")
        if sig.can_topic is not None and sig.can_topic not in buses:
            raise ProfileError(
                f"{where} can_topic = '{sig.can_topic}' is not a [can] topic; they are: "
                + ", ".join(buses)
            )
    elif sig.can_topic is not None:
        raise ProfileError(f"{where} can_topic needs can_message")
    elif sig.field is None:
        raise ProfileError(f"{where} topic needs field (a dotted path, e.g. 'data')")


_SECTIONS = ("clock", "images", "cameras", "can", "signals", "position", "vehicle", "labels")


def load_profile(path: str | Path) -> VehicleProfile:
    """Load and check a vehicle profile.

    Raises:
        ProfileError: the file is missing, not TOML, or a key is unknown, missing or mistyped;
            the message names the file and the key.
    """
    path = Path(path)
    return profile_from_dict(read_toml(path, "profile", ProfileError), path)


def profile_from_dict(data: Mapping[str, Any], path: Path) -> VehicleProfile:
    """Check a profile given as parsed TOML; `path` anchors relative paths and error messages."""
    unknown = sorted(set(data) - set(_SECTIONS))
    if unknown:
        raise ProfileError(f"{path}: unknown table [{unknown[0]}]; allowed: {', '.join(_SECTIONS)}")
    can = _can_buses(data["can"], path) if "can" in data else ()
    signal_tables = data.get("signals", {})
    if not isinstance(signal_tables, dict):
        raise ProfileError(f"{path}: [signals] must hold tables such as [signals.speed]")
    signals: dict[str, SignalConfig] = {}
    for name, table in signal_tables.items():
        if name not in SIGNAL_ROLES:
            raise ProfileError(
                f"{path}: unknown signal [signals.{name}]; allowed: {', '.join(SIGNAL_ROLES)}"
            )
        signals[name] = _table(SignalConfig, table, f"signals.{name}", path)
        _check_signal(name, signals[name], tuple(bus.topic for bus in can), path)
    for name in REQUIRED_SIGNALS:
        if name not in signals:
            raise ProfileError(f"{path}: missing required signal [signals.{name}]")
    profile = VehicleProfile(
        path=path,
        cameras=_table(CameraConfig, data.get("cameras", {}), "cameras", path),
        signals=signals,
        clock=_table(ClockConfig, data.get("clock", {}), "clock", path),
        images=_table(ImageConfig, data.get("images", {}), "images", path),
        can=can,
        position=_table(PositionConfig, data["position"], "position", path)
        if "position" in data
        else None,
        vehicle=_table(VehicleConfig, data.get("vehicle", {}), "vehicle", path),
        labels=_table(LabelConfig, data.get("labels", {}), "labels", path),
    )
    labels = profile.labels
    if labels.segmentation and not 2 <= labels.segmentation_classes <= 256:
        raise ProfileError(
            f"{path}: [labels] segmentation needs segmentation_classes, from 2 to 256"
        )
    _check_cameras(profile, "cameras" in data)
    return profile


def _can_buses(table: Any, source: Path) -> tuple[CanConfig, ...]:
    """`[can]`: one bus (`topic`, `dbc`), or a table per CAN topic with its `dbc`
    (`[can."/can/powertrain"]`), for a car whose buses each have their own DBC."""
    if not isinstance(table, dict):
        raise ProfileError(f"{source}: [can] must be a table")
    if "topic" in table or not table:
        return (_table(CanConfig, table, "can", source),)
    buses = []
    for topic, bus in table.items():
        if not isinstance(bus, dict):
            raise ProfileError(
                f"{source}: [can] holds either topic and dbc, or a table per CAN topic such as "
                f'[can."/can/rx"] with its dbc; {topic} is neither'
            )
        if "topic" in bus:
            raise ProfileError(f'{source}: [can."{topic}"] is the topic; it takes only dbc')
        buses.append(_table(CanConfig, {"topic": topic, **bus}, f'can."{topic}"', source))
    return tuple(buses)


def _check_cameras(profile: VehicleProfile, has_table: bool) -> None:
    """The front camera is the clock, or `[clock] rate_hz` is where there is none; each camera
    role needs a topic of its own: one topic in two roles keeps no frame."""
    cameras, source, rate = profile.cameras, profile.path, profile.clock.rate_hz
    if cameras.front and rate is not None:
        raise ProfileError(
            f"{source}: [clock] rate_hz is the clock of a profile without cameras; "
            "this one's front camera is its clock: remove rate_hz"
        )
    if not cameras.front:
        if has_table or profile.label_topics():
            raise ProfileError(f"{source}: cameras.front is required: it is the frames' clock")
        if rate is None:
            raise ProfileError(
                f"{source}: missing table [cameras] (front is required), or, for a log without "
                "cameras (CAN and GNSS: routes and statistics, no images), [clock] rate_hz"
            )
    seen: dict[str, str] = {}
    for role in CAMERA_ROLES:
        topic = getattr(cameras, role)
        if topic in seen:
            raise ProfileError(
                f"{source}: cameras.{role} = '{topic}' is also cameras.{seen[topic]}; "
                "each camera needs a topic of its own"
            )
        if topic:
            seen[topic] = role
