"""A whole synthetic drive written as a log, with its vehicle profile and ground truth.

The log holds what a real car's recorder would: three cameras (JPEG, 15 Hz, jittered by a few
ms, side cameras offset from the front by up to 3 ms, a few frames dropped), raw CAN frames of
five messages at 100 Hz each encoded with the shipped DBC (not aligned with the frames), and GNSS
fixes at 10 Hz with a wandering bias and white noise. Header stamps are capture times; log times
add the transport delay, so images arrive after CAN frames stamped at the same moment.
"""

from __future__ import annotations

import datetime as dt
import heapq
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from drivelog.can import encode_signals, load_dbc
from drivelog.config import LogFormat, SynthConfig
from drivelog.logs.write import RosLogWriter
from drivelog.routes import COMMANDS, STRAIGHT
from drivelog.sim.car import CAN_HZ, STEERING_FULL_SCALE_DEG, STEERING_RATIO, WHEELBASE_M
from drivelog.sim.driver import DriveTrace, simulate_drive
from drivelog.sim.parked import ParkedCar, near, park_cars, passing_line
from drivelog.sim.parked import poses as parked_poses
from drivelog.sim.render import (
    PALETTE,
    RIG,
    CameraRenderer,
    Frame,
    daylight,
    flow_to_size,
    render_size,
    to_size,
)
from drivelog.sim.route import RoutePath, build_route
from drivelog.sim.traffic import line_pose
from drivelog.sim.world import StreetGrid

DBC_NAME = "drivelog-synth.dbc"
CAMERA_TOPICS = {c.name: f"/camera/{c.name}/image/compressed" for c in RIG}
#: The front camera's per-pixel labels (written with `labels`): sensor_msgs/Image topics.
LABEL_TOPICS = {
    "depth": "/camera/front/depth",
    "segmentation": "/camera/front/segmentation",
    "flow": "/camera/front/flow",
}
#: sensor_msgs/Image encodings of the labels: millimetres, class ids, pixels (u, v; NaN: none).
LABEL_ENCODINGS = {"depth": "16UC1", "segmentation": "mono8", "flow": "32FC2"}
CAN_TOPIC = "/can/rx"
GNSS_TOPIC = "/gnss/fix"
CAMERA_HZ = 15.0
GNSS_HZ = 10.0
ORIGIN_LAT_LON = (51.5200, -0.1000)
EARTH_RADIUS_M = 6_378_137.0


def dbc_path() -> Path:
    """The DBC file the synthetic CAN frames are encoded with (shipped with drivelog)."""
    return Path(str(resources.files("drivelog") / "data" / DBC_NAME))


def start_time_ns(seed: int) -> int:
    """Log start: 1 June 2026, at an hour between 07:00 and 18:00 that the seed picks."""
    start = dt.datetime(2026, 6, 1, 7 + seed % 12, tzinfo=dt.timezone.utc)
    return int(start.timestamp()) * 1_000_000_000


def to_lat_lon(x: NDArray[np.float64], y: NDArray[np.float64]) -> tuple[Any, Any]:
    """Local east/north metres to latitude/longitude (equirectangular, about the origin)."""
    lat0, lon0 = ORIGIN_LAT_LON
    lat = lat0 + np.degrees(y / EARTH_RADIUS_M)
    lon = lon0 + np.degrees(x / (EARTH_RADIUS_M * np.cos(np.radians(lat0))))
    return lat, lon


class _Timeline:
    """Interpolates the 100 Hz drive at any time (seconds from the start)."""

    def __init__(self, trace: DriveTrace) -> None:
        self.trace = trace

    def at(self, t: NDArray[np.float64] | float, name: str) -> Any:
        return np.interp(t, self.trace.t, getattr(self.trace, name))


def _can_columns(trace: DriveTrace, rng: np.random.Generator) -> dict[str, dict[str, Any]]:
    """Physical signal values per DBC message for every 100 Hz sample."""
    n = len(trace.t)
    angle = trace.steering_wheel_deg + rng.normal(0, 0.05, n)
    coarse = np.round(angle / 1.5)
    fraction = np.clip(np.round((angle - 1.5 * coarse) / 0.1), -8, 7)
    half_track = 0.8
    kph = trace.speed * 3.6
    turn = trace.yaw_rate * half_track * 3.6
    wheel = {
        name: np.maximum(kph + side * turn + rng.normal(0, 0.02, n), 0.0)
        for name, side in (("FL", -1), ("FR", 1), ("RL", -1), ("RR", 1))
    }
    return {
        "STEER_ANGLE_SENSOR": {
            "STEER_ANGLE": 1.5 * coarse,
            "STEER_FRACTION": 0.1 * fraction,
            "STEER_RATE": np.gradient(angle) * CAN_HZ,
        },
        "WHEEL_SPEEDS": {f"WHEEL_SPEED_{k}": v for k, v in wheel.items()},
        "GAS_PEDAL": {
            "GAS_PEDAL": trace.throttle,
            "GAS_RELEASED": (trace.throttle < 0.01).astype(float),
            "COUNTER": np.arange(n) % 256,
        },
        "BRAKE_MODULE": {"BRAKE_PEDAL": trace.brake, "BRAKE_PRESSED": (trace.brake > 0.01) * 1.0},
        "KINEMATICS": {
            "YAW_RATE": np.degrees(trace.yaw_rate) + rng.normal(0, 0.05, n),
            "ACCEL_X": trace.accel,
        },
    }


@dataclass(frozen=True)
class _Event:
    log_time_ns: int
    order: int
    topic: str
    payload: Any


class SyntheticDrive:
    """One seeded drive: the route, the simulated car, and the message streams of its log."""

    def __init__(
        self,
        cfg: SynthConfig,
        driven: tuple[RoutePath, DriveTrace] | None = None,
        parked: Sequence[ParkedCar] = (),
    ) -> None:
        """The drive of `cfg`, or, with `driven`, a drive that another driver made of a route
        in the town of `cfg.seed` (a closed-loop attempt, past the `parked` cars it had): the
        log of what it did."""
        self.cfg = cfg
        rng = np.random.default_rng(cfg.seed)
        self.grid = StreetGrid(cfg.seed)
        self._renderers: dict[str, CameraRenderer] | None = None
        if driven is None:
            duration_s = cfg.minutes * 60.0
            self.route: RoutePath = build_route(
                self.grid, 13.0 * duration_s + 400.0, rng, turn_share=cfg.turn_share
            )
            # Their own generator: a drive without parked cars draws what it always drew.
            parked_rng = np.random.default_rng([cfg.seed, 0x9A4C])
            self.parked = park_cars(self.route, cfg.parked_cars_per_km, parked_rng)
            self.line = passing_line(self.route, self.parked)
            self.trace = simulate_drive(self.route, duration_s, rng, line=self.line)
        else:
            self.route, self.trace = driven
            self.parked = list(parked)
            self.line = passing_line(self.route, self.parked)
        self.parked_poses = parked_poses(self.route, self.parked)
        self.timeline = _Timeline(self.trace)
        self.t0_ns = start_time_ns(cfg.seed)
        self.rng = rng
        self.db = load_dbc(dbc_path())
        self._plan_cameras()
        self._plan_gnss()

    def _plan_cameras(self) -> None:
        cfg, rng = self.cfg, self.rng
        end = self.trace.t[-1]
        nominal = np.arange(0.033, end - 0.01, 1.0 / CAMERA_HZ)
        jitter = np.clip(rng.normal(0, cfg.camera_jitter_ms, nominal.size), -4, 4) / 1e3
        self.front_t = nominal + jitter
        self.side_t = {
            name: self.front_t
            + rng.uniform(-cfg.side_offset_ms, cfg.side_offset_ms, nominal.size) / 1e3
            for name in ("left", "right")
        }
        self.camera_kept = {
            name: rng.random(nominal.size) >= cfg.frame_drop_share for name in CAMERA_TOPICS
        }
        self.camera_delay_s = 0.012 + np.abs(rng.normal(0, 0.003, (3, nominal.size)))

    def _plan_gnss(self) -> None:
        cfg, rng = self.cfg, self.rng
        self.gnss_t = np.arange(0.05, self.trace.t[-1], 1.0 / GNSS_HZ)
        n = self.gnss_t.size
        keep = np.exp(-1.0 / (GNSS_HZ * 20.0))
        bias = np.zeros((n, 2))
        for k in range(1, n):
            bias[k] = keep * bias[k - 1] + np.sqrt(1 - keep**2) * cfg.gnss_bias_m * rng.normal(
                size=2
            )
        noise = bias + rng.normal(0, cfg.gnss_noise_m, (n, 2))
        self.gnss_xy = (
            np.stack([self.timeline.at(self.gnss_t, "x"), self.timeline.at(self.gnss_t, "y")], 1)
            + noise
        )

    def stamp_ns(self, t: float) -> int:
        return self.t0_ns + round(t * 1e9)

    def _can_events(self) -> Iterator[_Event]:
        columns = _can_columns(self.trace, self.rng)
        n = len(self.trace.t)
        streams = []
        for order, (name, cols) in enumerate(columns.items()):
            message = self.db.get_message_by_name(name)
            payload = encode_signals(self.db, name, cols)
            phase = (order * 1.9 + 0.4) / 1e3  # each ECU sends at its own phase in the 10 ms cycle
            t = self.trace.t + phase + self.rng.uniform(0, 0.3e-3, n)
            streams.append((message.frame_id, payload, t))
        times = np.concatenate([s[2] for s in streams])
        ids = np.concatenate([np.full(n, s[0]) for s in streams])
        payloads = np.concatenate([s[1] for s in streams])
        for k in np.argsort(times, kind="stable").tolist():
            stamp = self.stamp_ns(float(times[k]))
            yield _Event(stamp + 300_000, 0, CAN_TOPIC, (stamp, int(ids[k]), payloads[k]))

    def _gnss_events(self) -> Iterator[_Event]:
        lat, lon = to_lat_lon(self.gnss_xy[:, 0], self.gnss_xy[:, 1])
        for k, t in enumerate(self.gnss_t):
            stamp = self.stamp_ns(float(t))
            yield _Event(stamp + 30_000_000, 1, GNSS_TOPIC, (stamp, float(lat[k]), float(lon[k])))

    def lead_pose(self, t: float) -> tuple[float, float, float] | None:
        lead_s = float(np.interp(t, self.trace.t, self.trace.lead_s))
        if not np.isfinite(lead_s):
            return None
        return line_pose(self.route, self.line, lead_s)

    @property
    def front_frame_count(self) -> int:
        return int(self.camera_kept["front"].sum())

    def brightness(self) -> float:
        return daylight(self.cfg.seed)

    def pose(self, t: float) -> tuple[float, float, float]:
        at = self.timeline.at
        return float(at(t, "x")), float(at(t, "y")), float(at(t, "yaw"))

    def render(self, renderers: dict[str, CameraRenderer], name: str, t: float) -> Frame:
        """A camera's view at time t, at the render size (render_size)."""
        seen = near(self.parked, self.parked_poses, float(self.timeline.at(t, "s")))
        return renderers[name].render(*self.pose(t), self.lead_pose(t), self.brightness(), seen)

    def front_flow(
        self, renderer: CameraRenderer, previous: tuple[float, Frame], t: float
    ) -> NDArray[np.float32]:
        """The front camera's true flow from its previous frame (time, render-size frame) to
        its frame at t, at the output size."""
        before, frame = previous
        flow = renderer.true_flow(
            frame, self.pose(before), self.pose(t), self.lead_pose(before), self.lead_pose(t)
        )
        return flow_to_size(flow, *self.cfg.camera_size)

    def renderers(self) -> dict[str, CameraRenderer]:
        """The rig's renderers at the render size, made once in a process: a worker of
        `drivelog synth --workers` renders chunk after chunk, and made again for each, they
        took a twentieth of its time (6 ms of a 60-frame chunk's 133 at 160x90)."""
        if self._renderers is None:
            width, height = render_size(*self.cfg.camera_size)
            self._renderers = {c.name: CameraRenderer(self.grid, c, width, height) for c in RIG}
        return self._renderers

    def __getstate__(self) -> dict[str, Any]:
        """What a worker receives: all but the renderers made here (it makes its own)."""
        return {**self.__dict__, "_renderers": None}

    def camera_events(self, frames: range | None = None) -> Iterator[_Event]:
        """The camera (and label) messages of the front frames `frames` (all by default), frame
        after frame. Each frame is a pure function of its time, so any range gives the bytes
        the whole drive gives there: ranges can be rendered apart (`drivelog synth --workers`)."""
        cfg = self.cfg
        frames = range(self.front_t.size) if frames is None else frames
        renderers = self.renderers()
        params = [int(cv2.IMWRITE_JPEG_QUALITY), cfg.jpeg_quality]
        previous: tuple[float, Frame] | None = None  # the last front frame written
        written = np.flatnonzero(self.camera_kept["front"][: frames.start])
        if cfg.labels and len(written):  # the flow label of the range's first frame needs it
            t = float(self.front_t[written[-1]])
            previous = (t, self.render(renderers, "front", t))
        for k in frames:
            batch = []
            for row, name in enumerate(CAMERA_TOPICS):
                if not self.camera_kept[name][k]:
                    continue
                t = float(self.front_t[k] if name == "front" else self.side_t[name][k])
                rendered = self.render(renderers, name, t)
                frame = to_size(rendered, *cfg.camera_size)
                ok, jpeg = cv2.imencode(".jpg", frame.bgr, params)
                assert ok, "OpenCV failed to encode a JPEG"
                stamp = self.stamp_ns(t)
                log_time = stamp + int(self.camera_delay_s[row, k] * 1e9)
                batch.append(
                    _Event(log_time, 2 + row, CAMERA_TOPICS[name], (stamp, name, jpeg.tobytes()))
                )
                if name == "front" and cfg.labels:
                    depth_mm = np.clip(frame.depth_m * 1000, 0, 65535).astype(np.uint16)
                    labels = {"depth": depth_mm, "segmentation": frame.segmentation}
                    if previous is not None:  # the flow from the front frame before
                        flow = self.front_flow(renderers[name], previous, t)
                        labels["flow"] = np.ascontiguousarray(flow.transpose(1, 2, 0))
                    for kind, values in labels.items():
                        batch.append(_Event(log_time, 5, LABEL_TOPICS[kind], (stamp, kind, values)))
                if name == "front":
                    previous = (t, rendered)
            yield from sorted(batch, key=lambda e: (e.log_time_ns, e.order))

    def events(self, cameras: Iterable[_Event] | None = None) -> Iterator[_Event]:
        """Every message of the log, in log-time order; `cameras`: `camera_events()` as made
        elsewhere (in worker processes), else made here."""
        return heapq.merge(
            self._can_events(),
            self._gnss_events(),
            self.camera_events() if cameras is None else cameras,
            key=lambda e: (e.log_time_ns, e.order),
        )

    def ground_truth(self) -> dict[str, Any]:
        """Per front frame the true route command and manoeuvre; the turn and crossing events."""
        cfg, trace, route = self.cfg, self.trace, self.route
        kept = self.camera_kept["front"]
        frame_t = self.front_t[kept]
        frame_s = self.timeline.at(frame_t, "s")
        command = np.zeros(frame_t.size, dtype=np.int64)
        manoeuvre = np.full(frame_t.size, -1, dtype=np.int64)

        def time_at(s: float) -> float | None:
            i = int(np.searchsorted(trace.s, s, side="left"))
            return float(trace.t[i]) if i < len(trace.t) else None

        turns: list[dict[str, Any]] = []
        crossings: list[dict[str, Any]] = []
        for junction in route.junctions:
            if time_at(junction.s_start) is None:
                break
            lat, lon = to_lat_lon(np.array(junction.x), np.array(junction.y))
            where = {"x": junction.x, "y": junction.y, "lat": float(lat), "lon": float(lon)}
            if junction.action == STRAIGHT:
                t = time_at(junction.s_start)
                crossings.append({"time_ns": self.stamp_ns(t or 0.0), **where})
                continue
            start_s = junction.s_start - cfg.command_lookahead_m
            window = (frame_s >= start_s) & (frame_s <= junction.s_end)
            turn_id = len(turns)
            command[window] = junction.action
            manoeuvre[window] = turn_id
            end_t = time_at(junction.s_end)
            turns.append(
                {
                    "id": turn_id,
                    "direction": COMMANDS[junction.action],
                    "command": junction.action,
                    "command_start_ns": self.stamp_ns(time_at(start_s) or 0.0),
                    "start_ns": self.stamp_ns(time_at(junction.s_start) or 0.0),
                    "end_ns": self.stamp_ns(end_t) if end_t is not None else None,
                    "complete": end_t is not None,
                    "angle_deg": junction.angle_deg,
                    **where,
                }
            )
        return {
            "format_version": 1,
            "seed": cfg.seed,
            "minutes": cfg.minutes,
            "origin_lat_lon": list(ORIGIN_LAT_LON),
            "command_lookahead_m": cfg.command_lookahead_m,
            "commands": {str(i): name for i, name in enumerate(COMMANDS)},
            "frames": {
                "timestamp_ns": [self.stamp_ns(float(t)) for t in frame_t],
                "command": command.tolist(),
                "manoeuvre": manoeuvre.tolist(),
            },
            "turns": turns,
            "crossings": crossings,
            # The parked cars' rears (route metres and world x, y), for a user's checks.
            "parked_cars": [
                {"s_m": car.s_m, "x": pose[0], "y": pose[1]}
                for car, pose in zip(self.parked, self.parked_poses, strict=True)
            ],
        }


def write_log(
    drive: SyntheticDrive,
    path: Path,
    fmt: LogFormat,
    on_frame: Callable[[int], None] | None = None,
    floats: dict[str, tuple[NDArray[np.float64], NDArray[np.float64]]] | None = None,
    cameras: Iterable[_Event] | None = None,
) -> int:
    """Write the drive's log to `path` in `fmt`; returns the number of messages.

    `on_frame` is called with the number of front frames written so far, after each one.
    `floats` adds topics of std_msgs/Float32: per topic, (seconds from the start, value).
    `cameras`: the drive's `camera_events()`, made elsewhere (in worker processes).
    """
    count = frames = 0
    floats = floats or {}
    extra = [
        _Event(drive.stamp_ns(float(t)), 6, topic, float(v))
        for topic, (times, series) in floats.items()
        for t, v in zip(times, series, strict=True)
    ]
    extra.sort(key=lambda e: (e.log_time_ns, e.order))
    events = heapq.merge(drive.events(cameras), extra, key=lambda e: (e.log_time_ns, e.order))
    with RosLogWriter(path, fmt) as writer:
        for topic in floats:
            writer.add_topic(topic, "std_msgs/msg/Float32")
        for topic in CAMERA_TOPICS.values():
            writer.add_topic(topic, "sensor_msgs/msg/CompressedImage")
        if drive.cfg.labels:
            for topic in LABEL_TOPICS.values():
                writer.add_topic(topic, "sensor_msgs/msg/Image")
        writer.add_topic(CAN_TOPIC, "can_msgs/msg/Frame")
        writer.add_topic(GNSS_TOPIC, "sensor_msgs/msg/NavSatFix")
        make = writer.messages
        sigma = float(np.hypot(drive.cfg.gnss_noise_m, drive.cfg.gnss_bias_m))
        for event in events:
            count += 1
            if event.topic == CAN_TOPIC:
                stamp, can_id, payload = event.payload
                writer.write_can_frame(CAN_TOPIC, event.log_time_ns, stamp, "can0", can_id, payload)
                continue
            if event.topic in floats:
                message = make.float32(event.payload)
            elif event.topic == GNSS_TOPIC:
                stamp, lat, lon = event.payload
                message = make.nav_sat_fix(stamp, "gnss", lat, lon, 35.0, sigma)
            elif event.topic in LABEL_TOPICS.values():
                stamp, kind, values = event.payload
                message = make.image(stamp, "camera_front", LABEL_ENCODINGS[kind], values)
            else:
                stamp, name, jpeg = event.payload
                message = make.compressed_image(stamp, f"camera_{name}", "jpeg", jpeg)
                if name == "front":
                    frames += 1
                    if on_frame is not None:
                        on_frame(frames)
            writer.write(event.topic, event.log_time_ns, message)
    return count


def profile_toml(cfg: SynthConfig, dbc_file: str) -> str:
    """The vehicle profile that reads a synthetic log."""
    width, height = (
        min(side, most) for side, most in zip(cfg.camera_size, (320, 180), strict=True)
    )
    return f'''# Vehicle profile for logs written by `drivelog synth`.
[clock]
source = "header"
camera_tolerance_ms = 5
max_signal_age_ms = 50
max_gap_s = 1.0

[images]
width = {width}
height = {height}
jpeg_quality = 90

[cameras]
front = "{CAMERA_TOPICS["front"]}"
left = "{CAMERA_TOPICS["left"]}"
right = "{CAMERA_TOPICS["right"]}"

[can]
topic = "{CAN_TOPIC}"
dbc = "{dbc_file}"

[signals.speed]              # m/s: the mean of the four wheel speeds, in km/h on the bus
can_message = "WHEEL_SPEEDS"
can_signals = ["WHEEL_SPEED_FL", "WHEEL_SPEED_FR", "WHEEL_SPEED_RL", "WHEEL_SPEED_RR"]
reduce = "mean"
scale = {1 / 3.6!r}

[signals.steering]           # + left; 1 at {STEERING_FULL_SCALE_DEG:g} deg of steering wheel
can_message = "STEER_ANGLE_SENSOR"
can_signals = ["STEER_ANGLE", "STEER_FRACTION"]
reduce = "sum"
full_scale = {STEERING_FULL_SCALE_DEG}

[signals.throttle]           # 0..1
can_message = "GAS_PEDAL"
can_signals = ["GAS_PEDAL"]

[signals.brake]              # 0..1
can_message = "BRAKE_MODULE"
can_signals = ["BRAKE_PEDAL"]

[signals.yaw_rate]           # rad/s, + left
can_message = "KINEMATICS"
can_signals = ["YAW_RATE"]
scale = {np.pi / 180!r}

[position]
topic = "{GNSS_TOPIC}"

[vehicle]
wheelbase_m = {WHEELBASE_M}
steering_ratio = {STEERING_RATIO}
steering_wheel_max_deg = {STEERING_FULL_SCALE_DEG}
''' + (_LABELS_TOML if cfg.labels else "")


_LABELS_TOML = f'''
[labels]                     # the front camera's depth (mm), surface classes and optical flow
depth = "{LABEL_TOPICS["depth"]}"
segmentation = "{LABEL_TOPICS["segmentation"]}"
flow = "{LABEL_TOPICS["flow"]}"
segmentation_classes = {len(PALETTE)}
'''
