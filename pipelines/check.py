"""`drivelog check LOG --profile PROFILE`: a profile seen to work on a log before a long ingest.

Per role of the profile: its topic, the topic's type on the log against what the role reads,
its count and rate; the frames ingest would keep over the first seconds of the log and why it
would drop the others; each signal's decoded values there (min, median, max, in its unit); for
CAN, whether each message the profile reads was seen on its topic, and which ids were. Nothing
is written. Every problem is one line; the report is whole even so.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from drivelog.errors import DrivelogError
from drivelog.info import spread, summarize_log
from drivelog.ingest import FAR, Unit, UnitAssembler, profile_and_dbc
from drivelog.logs import open_log
from drivelog.profile import CAMERA_ROLES, VehicleProfile

#: Each signal role's unit, as the dataset stores it (docs/profile.md).
UNITS = {
    "speed": "m/s",
    "steering": "of lock, + left",
    "throttle": "0-1",
    "brake": "0-1",
    "yaw_rate": "rad/s",
    "engaged": "0/1",
    "intervention": "code",
    "expert_steering": "of lock, + left",
    "expert_accel": "m/s^2",
}


@dataclass
class Check:
    """What `run_check` found; `problems` empty means the profile fits the log."""

    log: str
    seconds: float
    roles: list[dict[str, Any]] = field(default_factory=list)
    front_frames: int = 0
    kept_frames: int = 0
    #: What frames the log is framed by: its front camera's, or (a profile without cameras)
    #: the [clock]'s ticks.
    frames_are: str = "front frames"
    dropped: dict[str, int] = field(default_factory=dict)
    values: dict[str, dict[str, Any]] = field(default_factory=dict)
    can: list[dict[str, Any]] = field(default_factory=list)
    can_ids_seen: dict[str, list[str]] = field(default_factory=dict)  # per CAN topic
    problems: list[str] = field(default_factory=list)


def role_topics(profile: VehicleProfile) -> list[tuple[str, str]]:
    """(key, topic) for every topic the profile reads, in the profile's order."""
    pairs = [(f"cameras.{r}", getattr(profile.cameras, r)) for r in CAMERA_ROLES]
    pairs += [(key, topic) for topic, key in profile.topics().items() if key.startswith("can")]
    pairs += [(f"signals.{n}.topic", s.topic) for n, s in profile.signals.items()]
    if profile.position is not None:
        pairs.append(("position.topic", profile.position.topic))
    pairs += [(f"labels.{k}", t) for k, t in profile.label_topics().items()]
    return [(key, topic) for key, topic in pairs if topic]


def run_check(log_path: Path, profile_path: Path, seconds: float = 60.0) -> Check:
    """Check `profile_path` against `log_path` over its first `seconds` of front frames.

    Raises:
        DrivelogError: the log cannot be read, or the profile cannot be loaded (its own
            mistakes are one line each, as at ingest).
    """
    profile, dbcs = profile_and_dbc(profile_path)
    summary = summarize_log(log_path, dbcs)
    check = Check(str(log_path), seconds)
    topics = {t.topic: t for t in summary.topics}
    for key, topic in role_topics(profile):
        stats = topics.get(topic)
        check.roles.append(
            {
                "key": key,
                "topic": topic,
                "type": stats.msgtype if stats else None,
                "messages": stats.count if stats else 0,
                "rate_hz": stats.rate_hz if stats else None,
            }
        )
    with open_log(log_path) as log:
        types = log.topics()
        try:
            profile.check_topics(types, str(log_path))
        except DrivelogError as err:
            check.problems.append(str(err))
        _check_can(check, profile, dbcs, summary)
        if not check.problems:
            _assemble(check, log, profile, dbcs, {t: i.msgtype for t, i in types.items()})
    if check.front_frames and not check.kept_frames:
        reasons = ", ".join(f"{n} {why}" for why, n in check.dropped.items())
        check.problems.append(f"{log_path}: ingest would keep no frame ({reasons})")
    return check


def _check_can(check: Check, profile: VehicleProfile, dbcs: dict[str, Any], summary: Any) -> None:
    """Each CAN message the profile reads: seen on its topic, and how often."""
    seen: dict[str, dict[str, Any]] = {}
    for bus in profile.can:
        prefix = f"{bus.topic} 0x"
        seen[bus.topic] = {
            s.topic.split()[1]: s for s in summary.can_ids if s.topic.startswith(prefix)
        }
        check.can_ids_seen[bus.topic] = sorted(seen[bus.topic])
    wanted = {(s.can_message, s.can_topic) for s in profile.signals.values() if s.can_message}
    for name, topic in sorted(wanted, key=str):
        frame_id = f"0x{dbcs[str(topic)].get_message_by_name(name).frame_id:03X}"
        stats = seen[str(topic)].get(frame_id)
        check.can.append(
            {
                "message": name,
                "topic": topic,
                "id": frame_id,
                "count": stats.count if stats else 0,
                "rate_hz": stats.rate_hz if stats else None,
            }
        )
        if stats is None:
            ids = ", ".join(check.can_ids_seen[str(topic)]) or "none"
            check.problems.append(
                f"{check.log}: CAN message {name} ({frame_id}) never appears on "
                f"{topic} (ids there: {ids}); is [can] topic the bus it is sent on?"
            )


def _assemble(
    check: Check, log: Any, profile: VehicleProfile, dbcs: dict[str, Any], types: dict[str, str]
) -> None:
    """Ingest's own assembly over the first seconds of front frames, writing nothing."""
    first = next(iter(log.messages([profile.clock_topic], decode=False)), None)
    if first is None:
        return
    start = first.log_time_ns  # open below: a frame stamped just before it is the first too
    unit = Unit(0, -FAR, start + int(check.seconds * 1e9), read_from_ns=start)
    assembler = UnitAssembler(profile, dbcs, types, [unit], lambda *_: None)
    begin, end = assembler.read_range(unit)
    (result,) = assembler.run(log.messages(assembler.topics(), start_ns=begin, end_ns=end))
    check.front_frames, check.kept_frames = result.front_frames, result.kept
    if profile.cameras.front is None:
        check.frames_are = "clock ticks"
    check.dropped = dict(Counter(result.drops).most_common())
    for name in profile.signals:
        check.values[name] = {"unit": UNITS.get(name, ""), **spread(result.columns.get(name, []))}
