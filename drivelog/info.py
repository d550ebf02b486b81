"""What a log holds: per topic its type, count, rate, time span and largest gap."""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from drivelog.logs import LogReader, log_size_bytes, open_log
from drivelog.profile import CAN_TYPES

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class TopicStats:
    """One topic's message timing, from log times."""

    topic: str
    msgtype: str
    count: int
    rate_hz: float | None  # (count - 1) / span; None for fewer than two messages
    first_ns: int | None
    last_ns: int | None
    max_gap_s: float | None


@dataclass(frozen=True)
class LogSummary:
    """A whole log: its size, span and topics."""

    path: str
    size_bytes: int
    message_count: int
    start_ns: int | None
    end_ns: int | None
    duration_s: float
    topics: list[TopicStats]
    can_ids: list[TopicStats]  # raw CAN topics broken down per arbitration id
    damage: str | None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class _Running:
    __slots__ = ("count", "first", "last", "max_gap")

    def __init__(self) -> None:
        self.count = 0
        self.first: int | None = None
        self.last: int | None = None
        self.max_gap = 0

    def add(self, time_ns: int) -> None:
        if self.last is None:
            self.first = time_ns
        else:
            self.max_gap = max(self.max_gap, time_ns - self.last)
        self.last = time_ns
        self.count += 1


def _stats(topic: str, msgtype: str, r: _Running) -> TopicStats:
    span = (r.last - r.first) if r.first is not None and r.last is not None else 0
    return TopicStats(
        topic=topic,
        msgtype=msgtype,
        count=r.count,
        rate_hz=(r.count - 1) / (span / 1e9) if r.count > 1 and span > 0 else None,
        first_ns=r.first,
        last_ns=r.last,
        max_gap_s=r.max_gap / 1e9 if r.count > 1 else None,
    )


def is_can_type(msgtype: str) -> bool:
    """Whether a message type is a raw CAN frame (`can_msgs/msg/Frame`, ROS 1 or 2 spelling)."""
    return msgtype in CAN_TYPES


def _can_ids(log: LogReader, topics: list[str], dbc: Any) -> dict[str, _Running]:
    """Per CAN topic and arbitration id, the timing of its frames (named from the DBC if given:
    one for every topic, or a mapping of topic to its DBC)."""
    per_topic = dbc if isinstance(dbc, Mapping) else dict.fromkeys(topics, dbc)
    names = {
        topic: {m.frame_id: m.name for m in db.messages} if db is not None else {}
        for topic, db in per_topic.items()
    }
    running: dict[str, _Running] = {}
    for message in log.messages(topics):
        can_id = int(message.message.id)
        name = names.get(message.topic, {}).get(can_id)
        label = f"{message.topic} 0x{can_id:03X}" + (f" {name}" if name else "")
        running.setdefault(label, _Running()).add(message.log_time_ns)
    return running


def summarize_log(path: str | Path, dbc: Any = None) -> LogSummary:
    """Read every message's log time (without decoding) and summarise the log.

    Raw CAN topics are also broken down per arbitration id (decoding their frames), with the
    message names of `dbc` when one is given (a cantools database for every CAN topic, or a
    mapping of topic to database).

    Raises:
        LogError: the log cannot be opened, or a CAN topic cannot be decoded.
    """
    path = Path(path)
    with open_log(path) as log:
        declared = log.topics()
        running = {topic: _Running() for topic in declared}
        for message in log.messages(decode=False):
            running.setdefault(message.topic, _Running()).add(message.log_time_ns)
        can_topics = [t for t, info in declared.items() if is_can_type(info.msgtype)]
        per_id = _can_ids(log, can_topics, dbc) if can_topics else {}
        damage = log.damage
    if damage:
        logger.warning("%s", damage)
    stats = [
        _stats(topic, declared[topic].msgtype if topic in declared else "", running[topic])
        for topic in sorted(running)
    ]
    can_stats = [_stats(label, "(CAN id)", per_id[label]) for label in sorted(per_id)]
    firsts = [s.first_ns for s in stats if s.first_ns is not None]
    lasts = [s.last_ns for s in stats if s.last_ns is not None]
    start, end = (min(firsts), max(lasts)) if firsts else (None, None)
    return LogSummary(
        path=str(path),
        size_bytes=log_size_bytes(path),
        message_count=sum(s.count for s in stats),
        start_ns=start,
        end_ns=end,
        duration_s=(end - start) / 1e9 if start is not None and end is not None else 0.0,
        topics=stats,
        can_ids=can_stats,
        damage=damage,
    )


def spread(values: Any) -> dict[str, float | None]:
    """A signal's min, median and max over its finite values (None for all three where it has
    none): what `drivelog check` and `drivelog stats` show of each signal."""
    finite = np.asarray(values, dtype=np.float64)
    finite = finite[np.isfinite(finite)]
    if not len(finite):
        return {"min": None, "median": None, "max": None}
    return {
        "min": float(finite.min()),
        "median": float(np.median(finite)),
        "max": float(finite.max()),
    }
