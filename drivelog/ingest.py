"""Ingest: a log's messages to synchronised frames on the front camera clock, unit by unit.

A log is cut into units of front-camera time (about 20 s each). A unit collects the messages it
needs, then synchronises its front frames (`drivelog.sync`), drops those with a missing or too-old
source (counting each by its first reason), transcodes the kept frames' images, and hands them to
a writer. Peak memory is one unit's messages, whatever the log's length.

Units of a log with a time index are read independently (in parallel, each over its own log-time
range); a log without one is read once, units finishing as log time passes them.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import math
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from drivelog.can import CanFrames, decode_signals, find_message, find_signals, load_dbc
from drivelog.config import INGEST_UNIT_S
from drivelog.dataset import label_column
from drivelog.errors import CanError, DrivelogError, ProfileError
from drivelog.images import ImageError, Transcoder, label_png
from drivelog.logs import LogMessage, get_field
from drivelog.logs.base import number_fields
from drivelog.profile import CAMERA_ROLES, SignalConfig, VehicleProfile, load_profile, type_name
from drivelog.records import files_hash
from drivelog.sync import latest_at_or_before, nearest_within

log = logging.getLogger(__name__)

#: How long after a unit's end (in log time) its messages may still arrive; later ones are
#: counted as arrived_late.
LOOKAHEAD_NS = 500_000_000
#: How far a message's clock time may lie after its log time (clocks of sensor and recorder).
SKEW_NS = 250_000_000
#: A GNSS fix or pose older than this leaves the frame's position empty (it never drops a frame).
POSITION_MAX_AGE_NS = 500_000_000
UNIT_NS = round(INGEST_UNIT_S * 1e9)
FAR = 2**62


class IngestError(DrivelogError):
    """A log cannot be ingested with this profile."""


@dataclass(frozen=True)
class Unit:
    """Front frames whose clock time lies in [start_ns, end_ns). An open-ended first or last
    unit reads from the log's start or to its end, unless `read_from_ns` or `read_to_ns` (log
    times) bound it: a long log's far-off times (`front_clusters`) are never read."""

    index: int
    start_ns: int
    end_ns: int
    read_from_ns: int | None = None
    read_to_ns: int | None = None


def plan_units(
    span_ns: tuple[int, int] | None,
    unit_ns: int = UNIT_NS,
    clusters: list[tuple[int, int]] | None = None,
) -> list[Unit]:
    """Cut a log's time span into units; the first and last are open-ended. With `clusters`
    (`front_clusters`: the stretches of the log that hold its front frames), only those are
    cut, each from its first to its last frame, and nothing outside them is planned or read."""
    if span_ns is None:
        return [Unit(0, -FAR, FAR)]
    bounds: list[list[int]] = []
    for start, end in clusters or [span_ns]:
        # Equal units, none longer than unit_ns (no sliver of a last unit, a task of its own).
        length = end - start + 1
        count = max(1, math.ceil(length / unit_ns))
        edges = [start + k * length // count for k in range(count)] + [end + 1]
        bounds += [[lo, hi] for lo, hi in itertools.pairwise(edges)]
    first, last = bounds[0][0], bounds[-1][1]
    bounds[0][0], bounds[-1][1] = -FAR, FAR
    units = [Unit(k, lo, hi) for k, (lo, hi) in enumerate(bounds)]
    if clusters is not None:
        units[0] = dataclasses.replace(units[0], read_from_ns=first)
        units[-1] = dataclasses.replace(units[-1], read_to_ns=last)
    return units


#: A log whose messages span longer than this is searched for its front frames before it is
#: planned: no drive is one log a day long, and one message with a far-off time (a clock at 0,
#: a stamp a century on) would otherwise stretch the plan, and the work, to it.
FAR_SPAN_NS = 24 * 3600 * 10**9
#: Front frames further apart than this are in different stretches of a log.
STRETCH_GAP_NS = 3600 * 10**9
#: A stretch with fewer front frames than this, beside a longer one, is far-off time: its
#: frames are dropped and counted (10 s at 15 Hz; a real stretch of driving holds more).
MIN_STRETCH_FRAMES = 150


def front_clusters(
    first_in: Callable[[int, int], int | None],
    count_in: Callable[[int, int, int], int],
    span_ns: tuple[int, int],
) -> tuple[list[tuple[int, int]], int]:
    """The stretches of a long log (see FAR_SPAN_NS) that hold its driving, and the number of
    front frames outside them (far-off times, dropped).

    `first_in(start, end)`: the log time of the first front frame in [start, end), or None;
    `count_in(start, end, cap)`: how many front frames lie there, counting at most `cap`.
    Both are cheap on an indexed log. The span is halved around its frames down to stretches
    of STRETCH_GAP_NS, about two probes per halving, so a span of 2^64 ns takes a few hundred.
    """
    occupied: list[tuple[int, int]] = []
    pending = [(span_ns[0], span_ns[1] + 1)]
    while pending:
        lo, hi = pending.pop()
        first = first_in(lo, hi)
        if first is None:
            continue
        if hi - first <= STRETCH_GAP_NS:
            occupied.append((first, hi))
            continue
        middle = first + (hi - first) // 2
        pending += [(middle, hi), (first, middle)]
    occupied.sort()
    stretches: list[list[int]] = []
    for lo, hi in occupied:
        if stretches and lo - stretches[-1][1] <= STRETCH_GAP_NS:
            stretches[-1][1] = hi
        else:
            stretches.append([lo, hi])
    counts = [count_in(lo, hi, MIN_STRETCH_FRAMES) for lo, hi in stretches]
    most = max(counts, default=0)
    kept = [
        (lo, _last(first_in, lo, hi))
        for (lo, hi), n in zip(stretches, counts, strict=True)
        if n >= min(most, MIN_STRETCH_FRAMES)
    ]
    return kept, sum(n for n in counts if n < min(most, MIN_STRETCH_FRAMES))


def _last(first_in: Callable[[int, int], int | None], lo: int, hi: int) -> int:
    """The log time of the last front frame in [lo, hi), which holds one: halving."""
    while hi - lo > 1:
        middle = lo + (hi - lo) // 2
        if first_in(middle, hi) is None:
            hi = middle
        else:
            lo = middle
    return lo


@dataclass
class UnitResult:
    """What one unit produced: its kept frames (columns) and the counts of the rest."""

    unit: int
    columns: dict[str, NDArray[Any]]
    front_frames: int
    drops: Counter[str] = field(default_factory=Counter)
    nan_samples: Counter[str] = field(default_factory=Counter)
    missing_labels: Counter[str] = field(default_factory=Counter)  # kept frames without one

    @property
    def kept(self) -> int:
        return len(self.columns["timestamp_ns"])


ImageWriter = Callable[[Unit, NDArray[np.int64], dict[str, list[bytes]]], None]
#: Writes a unit's raw signal samples: the columns signal, timestamp_ns, value.
SignalWriter = Callable[[Unit, dict[str, NDArray[Any]]], None]


def _position_kind(msgtype: str) -> str:
    name = type_name(msgtype)
    if name in ("NavSatFix", "LocationFix"):
        return "gnss"
    if name in ("Odometry", "PoseStamped", "PoseWithCovarianceStamped"):
        return "pose"
    raise IngestError(
        f"position topic has type {msgtype}; drivelog reads NavSatFix, LocationFix, Odometry, "
        "PoseStamped and PoseWithCovarianceStamped"
    )


def _position(kind: str, message: Any) -> tuple[float, float]:
    if kind == "gnss":
        status = getattr(getattr(message, "status", None), "status", 0)
        if isinstance(status, int) and status < 0:  # NavSatStatus.STATUS_NO_FIX
            return math.nan, math.nan
        return float(message.latitude), float(message.longitude)
    pose = message.pose.pose if hasattr(message.pose, "pose") else message.pose
    return float(pose.position.x), float(pose.position.y)


def resolve_can_topics(profile: VehicleProfile, dbcs: Mapping[str, Any]) -> VehicleProfile:
    """The profile with each CAN signal's bus filled in: its `can_topic`, else the one CAN
    topic whose DBC has its message. Fails before any log is read if a CAN signal names what
    its DBC lacks, or a message that several buses' DBCs have without saying which.

    Raises:
        ProfileError: naming the profile, the key and what the DBCs have.
    """
    signals = dict(profile.signals)
    for name, sig in profile.signals.items():
        if not sig.from_can:
            continue
        where = f"{profile.path}: [signals.{name}]"
        message = str(sig.can_message)
        topics = [sig.can_topic] if sig.can_topic else list(dbcs)
        having = [t for t in topics if message in {m.name for m in dbcs[t].messages}]
        if len(having) > 1:
            raise ProfileError(
                f"{where} message {message} is in the DBCs of {', '.join(having)}; "
                "say which with can_topic"
            )
        topic = having[0] if having else topics[0]
        try:
            find_signals(dbcs[topic], message, sig.can_signals)
        except CanError as err:
            on = f" (on {topic})" if len(dbcs) > 1 else ""
            raise ProfileError(f"{where} {err}{on}") from None
        signals[name] = replace(sig, can_topic=topic)
    return replace(profile, signals=signals)


_DBCS: dict[str, Any] = {}  # parsed DBC files by their content's hash: parsing is the cost


def profile_and_dbc(path: str | Path) -> tuple[VehicleProfile, dict[str, Any]]:
    """Load a profile and the DBC of each of its CAN topics (parsed once per process for the
    same content), and check its CAN names against them: the profile comes back with each CAN
    signal's topic filled in (`resolve_can_topics`)."""
    profile = load_profile(path)
    dbcs = {}
    for bus in profile.can:
        dbc_file = bus.dbc_path(profile.path)
        key = files_hash([dbc_file]) if dbc_file.is_file() else str(dbc_file)
        if key not in _DBCS:
            _DBCS[key] = load_dbc(dbc_file)
        dbcs[bus.topic] = _DBCS[key]
    return resolve_can_topics(profile, dbcs), dbcs


def _unit_samples(
    series: dict[str, tuple[NDArray[np.int64], NDArray[np.float64]]], unit: Unit
) -> dict[str, NDArray[Any]]:
    """The signals' valid samples timed inside the unit: every sample of a log lies in exactly
    one unit (the buffers also hold the lookback before it, which the unit before stores)."""
    names, times, values = [], [], []
    for name, (t, v) in series.items():
        inside = (t >= unit.start_ns) & (t < unit.end_ns)
        names += [name] * int(inside.sum())
        times.append(t[inside])
        values.append(v[inside])
    return {
        "signal": np.asarray(names, dtype=object),
        "timestamp_ns": np.concatenate(times) if times else np.zeros(0, np.int64),
        "value": np.concatenate(values) if values else np.zeros(0),
    }


class UnitAssembler:
    """Collects a log's messages for a sequence of units and finishes each unit in turn."""

    def __init__(
        self,
        profile: VehicleProfile,
        dbcs: Mapping[str, Any],
        topic_types: dict[str, str],
        units: list[Unit],
        write_images: ImageWriter,
        write_signals: SignalWriter | None = None,
    ) -> None:
        self.profile, self.dbcs, self.units = profile, dbcs, list(units)
        self.write_images, self.write_signals = write_images, write_signals
        self.use_header = profile.clock.source == "header"
        self.cameras = {
            role: getattr(profile.cameras, role)
            for role in CAMERA_ROLES
            if getattr(profile.cameras, role)
        }
        self.camera_topic = {topic: role for role, topic in self.cameras.items()}
        # Without cameras, frames lie on multiples of this period within the clock topic's
        # times (`_clock_frames`); multiples, so that units read apart agree on them.
        rate = profile.clock.rate_hz
        self.period_ns = None if self.cameras else max(1, round(1e9 / float(rate or 1)))
        self.clock_topic = profile.clock_topic
        self._clock_span: tuple[int, int] | None = None
        self.label_topic = {topic: kind for kind, topic in profile.label_topics().items()}
        self._labels: dict[str, list[tuple[int, Any]]] = {k: [] for k in self.label_topic.values()}
        self.topic_signals: dict[str, list[str]] = {}
        for name, sig in profile.signals.items():
            if sig.topic:
                self.topic_signals.setdefault(sig.topic, []).append(name)
        self.can_ids: dict[str, set[int]] = {bus.topic: set() for bus in profile.can}
        for sig in profile.signals.values():
            if sig.from_can:
                topic = str(sig.can_topic)
                self.can_ids[topic].add(find_message(dbcs[topic], str(sig.can_message)).frame_id)
        self.position_kind = (
            _position_kind(topic_types[profile.position.topic]) if profile.position else None
        )
        self.position_columns = ("lat", "lon") if self.position_kind == "gnss" else ("x", "y")
        images = profile.images
        self.transcoder = Transcoder(images.width, images.height, images.jpeg_quality)
        self.tolerance_ns = int(profile.clock.camera_tolerance_ms * 1e6)
        self.max_age_ns = {
            name: int(
                (sig.max_age_ms if sig.max_age_ms is not None else profile.clock.max_signal_age_ms)
                * 1e6
            )
            for name, sig in profile.signals.items()
        }
        self.lookback_ns = max([*self.max_age_ns.values(), POSITION_MAX_AGE_NS]) + SKEW_NS
        self._frames: dict[str, list[tuple[int, int, Any]]] = {role: [] for role in self.cameras}
        self._can: list[tuple[int, str, int, bytes]] = []  # time, topic, id, data
        self._signals: dict[str, list[tuple[int, float]]] = {n: [] for n in profile.signals}
        self._position: list[tuple[int, float, float]] = []

    def topics(self) -> list[str]:
        """The topics the assembler reads."""
        return list(self.profile.topics())

    def read_range(self, unit: Unit) -> tuple[int | None, int | None]:
        """The log-time range that holds every message a unit needs."""
        start = unit.read_from_ns if unit.start_ns <= -FAR else unit.start_ns
        end = unit.read_to_ns if unit.end_ns >= FAR else unit.end_ns
        return (
            None if start is None else start - self.lookback_ns,
            None if end is None else end + LOOKAHEAD_NS,
        )

    def _time(self, message: LogMessage) -> int:
        if self.use_header and message.header_stamp_ns is not None:
            return message.header_stamp_ns
        return message.log_time_ns

    def add(self, message: LogMessage) -> None:
        """Route one message to the buffers that need it."""
        t = self._time(message)
        topic = message.topic
        role = self.camera_topic.get(topic)
        if role is not None:
            self._frames[role].append((t, message.log_time_ns, message.message))
        if self.period_ns is not None and topic == self.clock_topic:
            span = self._clock_span or (t, t)
            self._clock_span = min(span[0], t), max(span[1], t)
        kind = self.label_topic.get(topic)
        if kind is not None:
            self._labels[kind].append((t, message.message))
        if topic in self.can_ids:
            can_id = int(message.message.id)
            if can_id in self.can_ids[topic]:
                self._can.append((t, topic, can_id, bytes(message.message.data)))
        for name in self.topic_signals.get(topic, ()):
            self._signals[name].append((t, self._signal_value(name, message)))
        if self.profile.position is not None and topic == self.profile.position.topic:
            self._position.append((t, *_position(str(self.position_kind), message.message)))

    def _signal_value(self, name: str, message: LogMessage) -> float:
        field_path = str(self.profile.signals[name].field)
        try:
            value = get_field(message.message, field_path)
        except (AttributeError, KeyError, TypeError):
            there = number_fields(message.message)
            found = f"has no field '{field_path}'; its number fields: " + (
                ", ".join(there[:20]) + (", ..." if len(there) > 20 else "") if there else "none"
            )
        else:
            try:
                return float(value)
            except (TypeError, ValueError):
                found = f"holds a {type(value).__name__} at '{field_path}', not a number"
        raise ProfileError(
            f"{self.profile.path}: signals.{name}.field: the {message.msgtype} messages of "
            f"{message.topic} {found}"
        )

    def run(self, messages: Iterable[LogMessage]) -> Iterator[UnitResult]:
        """Feed messages in log-time order; yield each unit's result as soon as it is complete."""
        pending = list(self.units)
        start, _ = self.read_range(pending[0])
        _, end = self.read_range(pending[-1])
        for message in messages:
            if (start is not None and message.log_time_ns < start) or (
                end is not None and message.log_time_ns > end
            ):  # far-off times, outside every unit (front_clusters)
                continue
            self.add(message)
            while pending and message.log_time_ns >= pending[0].end_ns + LOOKAHEAD_NS:
                yield self.finish(pending.pop(0))
        while pending:
            yield self.finish(pending.pop(0))

    def _signal_series(self) -> dict[str, tuple[NDArray[np.int64], NDArray[np.float64]]]:
        """Each signal's samples, sorted by time, in its unit."""
        out: dict[str, tuple[NDArray[np.int64], NDArray[np.float64]]] = {}
        frames = {}
        for bus in self.can_ids:
            on_bus = [(t, i, d) for t, topic, i, d in self._can if topic == bus]
            if on_bus:
                t, ids, data = zip(*on_bus, strict=True)
                frames[bus] = CanFrames.from_arrays(t, ids, list(data))
        for name, sig in self.profile.signals.items():
            if sig.from_can:
                times, values = self._can_signal(sig, frames.get(str(sig.can_topic)))
            elif self._signals[name]:
                times_l, values_l = zip(*self._signals[name], strict=True)
                times = np.asarray(times_l, np.int64)
                values = sig.convert(np.asarray(values_l, np.float64))
            else:
                times, values = np.zeros(0, np.int64), np.zeros(0)
            order = np.argsort(times, kind="stable")
            out[name] = (times[order], values[order])
        return out

    def _can_signal(
        self, sig: SignalConfig, frames: CanFrames | None
    ) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
        if frames is None:
            return np.zeros(0, np.int64), np.zeros(0)
        dbc = self.dbcs[str(sig.can_topic)]
        times, parts = decode_signals(dbc, frames, str(sig.can_message), sig.can_signals)
        stacked = np.stack([parts[s] for s in sig.can_signals])
        combined = stacked.sum(axis=0) if sig.reduce == "sum" else stacked.mean(axis=0)
        return times, sig.convert(combined)

    def finish(self, unit: Unit) -> UnitResult:
        """Synchronise, filter and transcode one unit's front frames; trim the buffers."""
        front, late, disordered = self._front_frames(unit)
        frame_t = np.asarray([f[0] for f in front], dtype=np.int64)
        result = UnitResult(unit.index, {}, len(front) + late + disordered)
        if late:
            result.drops["arrived_late"] += late
        if disordered:
            result.drops["out_of_order"] += disordered
        reason = np.full(len(front), "", dtype=object)
        columns: dict[str, NDArray[Any]] = {"timestamp_ns": frame_t}
        series = self._signal_series()
        for name, (times, values) in series.items():
            bad = np.isnan(values)
            if bad.any():
                result.nan_samples[name] += int(bad.sum())
                times, values = times[~bad], values[~bad]
                series[name] = times, values
            idx = latest_at_or_before(times, frame_t)
            missing = idx < 0
            age = (
                frame_t - times[np.maximum(idx, 0)]
                if len(times)
                else np.zeros(len(frame_t), np.int64)
            )
            stale = ~missing & (age > self.max_age_ns[name])
            reason[(reason == "") & missing] = f"no_{name}"
            reason[(reason == "") & stale] = f"stale_{name}"
            columns[name] = np.where(
                missing, np.nan, values[np.maximum(idx, 0)] if len(values) else np.nan
            )
        side_index: dict[str, NDArray[np.int64]] = {}
        side_frames: dict[str, list[tuple[int, int, Any]]] = {}
        for role in self.cameras:
            if role == "front":
                continue
            side_frames[role] = sorted(self._frames[role], key=lambda f: f[0])
            side_t = np.asarray([f[0] for f in side_frames[role]], dtype=np.int64)
            side_index[role] = nearest_within(side_t, frame_t, self.tolerance_ns)
            reason[(reason == "") & (side_index[role] < 0)] = f"no_{role}_within_tolerance"
        images: dict[str, list[bytes]] = {role: [] for role in self.cameras}
        for k in np.flatnonzero(reason == "") if self.cameras else ():
            try:
                encoded = {"front": self.transcoder.message(front[k][2])}
                for role, index in side_index.items():
                    encoded[role] = self.transcoder.message(side_frames[role][int(index[k])][2])
            except ImageError:
                reason[k] = "bad_image"
                continue
            for role, jpeg in encoded.items():
                images[role].append(jpeg)
        keep = reason == ""
        for r in reason[~keep]:
            result.drops[str(r)] += 1
        images.update(self._label_images(frame_t[keep], result))
        columns = {name: col[keep] for name, col in columns.items()}
        columns.update(self._positions(columns["timestamp_ns"]))
        result.columns = columns
        if keep.any() and self.cameras:
            self.write_images(unit, columns["timestamp_ns"], images)
        if self.write_signals is not None:
            self.write_signals(unit, _unit_samples(series, unit))
        self._trim(unit.end_ns)
        return result

    def _front_frames(self, unit: Unit) -> tuple[list[tuple[int, int, Any]], int, int]:
        """The unit's frames in time order, and the front frames dropped as late and as out of
        order: the front camera's, or, without cameras, the clock's ticks (never dropped)."""
        if self.period_ns is not None:
            return self._clock_frames(unit, self.period_ns), 0, 0
        disordered = self._drop_disordered(unit)
        front_all = sorted(self._frames["front"], key=lambda f: f[0])
        front = [f for f in front_all if unit.start_ns <= f[0] < unit.end_ns]
        # A front frame of an earlier unit that arrived after that unit was finished.
        late = sum(
            1 for t, lt, _ in front_all if t < unit.start_ns and lt >= unit.start_ns + LOOKAHEAD_NS
        )
        self._check_clock(front)
        return front, late, disordered

    def _clock_frames(self, unit: Unit, period_ns: int) -> list[tuple[int, int, Any]]:
        """A profile without cameras: the unit's frames, at the multiples of the period that lie
        between the clock topic's first and last time read (as front frames without images)."""
        if self._clock_span is None:
            return []
        first = max(unit.start_ns, self._clock_span[0])
        last = min(unit.end_ns - 1, self._clock_span[1])
        ticks = range(-(-first // period_ns), last // period_ns + 1)
        return [(k * period_ns, k * period_ns, None) for k in ticks]

    def _label_images(
        self, frame_t: NDArray[np.int64], result: UnitResult
    ) -> dict[str, list[bytes]]:
        """Per kept frame, each label kind's PNG (nearest within the camera tolerance).

        A frame without a label keeps its place with empty bytes, counted as missing: labels
        serve pretraining only, so they never cost a frame.
        """
        out: dict[str, list[bytes]] = {}
        width, height = self.transcoder.target
        for kind, found in self._labels.items():
            labels = sorted(found, key=lambda f: f[0])
            times = np.asarray([f[0] for f in labels], dtype=np.int64)
            index = nearest_within(times, frame_t, self.tolerance_ns)
            column = []
            for i in index.tolist():
                try:
                    column.append(label_png(labels[i][1], kind, width, height) if i >= 0 else b"")
                except ImageError:
                    column.append(b"")
                if not column[-1]:
                    result.missing_labels[kind] += 1
            out[label_column(kind)] = column
        return out

    def _positions(self, frame_t: NDArray[np.int64]) -> dict[str, NDArray[np.float64]]:
        if self.position_kind is None:
            return {}
        fixes = sorted(self._position)
        times = np.asarray([f[0] for f in fixes], dtype=np.int64)
        values = np.asarray([f[1:] for f in fixes], dtype=np.float64).reshape(-1, 2)
        idx = latest_at_or_before(times, frame_t)
        ok = idx >= 0
        if len(times):
            ok &= frame_t - times[np.maximum(idx, 0)] <= POSITION_MAX_AGE_NS
        out = {}
        for col, name in enumerate(self.position_columns):
            picked = (
                values[np.maximum(idx, 0), col] if len(values) else np.full(len(frame_t), np.nan)
            )
            out[name] = np.where(ok, picked, np.nan)
        return out

    def _drop_disordered(self, unit: Unit) -> int:
        """Drop the front frames whose time contradicts the log's order, and count those of
        `unit`: a frame stamped earlier than one logged before it, or stamped later than it was
        logged (beyond the camera's usual skew, by SKEW_NS). Which clock is wrong cannot be
        told, and a frame synchronised at a wrong time would carry another moment's signals."""
        frames = self._frames["front"]  # in the order the log gave them
        if not frames:
            return 0
        skew = float(np.median([t - lt for t, lt, _ in frames])) if self.use_header else 0.0
        kept, dropped, latest = [], 0, -FAR
        for t, lt, message in frames:
            if t < latest or t - lt - skew > SKEW_NS:
                dropped += unit.start_ns <= t < unit.end_ns
                continue
            latest = t
            kept.append((t, lt, message))
        self._frames["front"] = kept
        return dropped

    def _check_clock(self, front: list[tuple[int, int, Any]]) -> None:
        if not self.use_header or not front:
            return
        skew = float(np.median([t - lt for t, lt, _ in front]))
        if abs(skew) > LOOKAHEAD_NS:
            raise IngestError(
                f"the front camera's header stamps differ from its log times by "
                f"{skew / 1e9:.1f} s; "
                'the sensors use another clock: set [clock] source = "log" in the profile'
            )

    def _trim(self, boundary_ns: int) -> None:
        """Forget what no later unit needs: frames before it, samples older than its lookback."""
        keep_from = boundary_ns - self.lookback_ns
        for role, frames in self._frames.items():
            self._frames[role] = [f for f in frames if f[0] >= boundary_ns - self.tolerance_ns]
        for kind, labels in self._labels.items():
            self._labels[kind] = [f for f in labels if f[0] >= boundary_ns - self.tolerance_ns]
        self._can = [f for f in self._can if f[0] >= keep_from]
        for name, samples in self._signals.items():
            self._signals[name] = [s for s in samples if s[0] >= keep_from]
        self._position = [p for p in self._position if p[0] >= keep_from]
