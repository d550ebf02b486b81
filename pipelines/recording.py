"""Rerun recordings' shared parts: time series and JPEG images sent as columns (`drivelog
view`), and a closed-loop attempt's recording (`drivelog drive`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from drivelog import atomic
from drivelog.drive.referee import AttemptResult
from drivelog.logs import open_log
from drivelog.model import SIGNALS
from drivelog.sim.car import STEERING_FULL_SCALE_DEG
from drivelog.sim.safety import INTERVENTIONS
from drivelog.sim.town import Attempt
from drivelog.synth.log import CAMERA_TOPICS, start_time_ns, to_lat_lon


def send_series(rr: Any, rec: Any, path: str, times: list[Any], values: np.ndarray) -> None:
    """A time series at `path`, one value per time."""
    rec.send_columns(path, indexes=times, columns=rr.Scalars.columns(scalars=values))


def send_images(rr: Any, rec: Any, path: str, times: list[Any], jpegs: list[bytes]) -> None:
    """JPEG images at `path` as they are stored (no re-encoding), one per time."""
    rec.send_columns(
        path,
        indexes=times,
        columns=rr.EncodedImage.columns(blob=jpegs, media_type=["image/jpeg"] * len(jpegs)),
    )


def record_attempt(
    result: AttemptResult, attempt: Attempt, town: int, out: Path, log: Path | None = None
) -> None:
    """A closed-loop attempt's recording (`drivelog drive`): the route and the car's path on the
    map, coloured by who drove, the interventions marked on the map and in a text log, the car's
    speed and steering, the policy's plan against the expert's at every frame it was asked, and
    the front camera from the attempt's log where there is one."""
    import rerun as rr

    rec = rr.RecordingStream("drivelog", recording_id=f"attempt:{out.resolve()}")
    with atomic.atomic_path(out) as tmp:
        rec.save(str(tmp))
        _log_map(rr, rec, result, attempt)
        for intervention in result.interventions:
            rec.set_time("time", duration=intervention.t)
            rec.log(
                "interventions",
                rr.TextLog(f"{INTERVENTIONS[intervention.kind]} at {intervention.s_m:.0f} m"),
            )
        trace = {name: np.asarray(values) for name, values in result.trace.items()}
        ticks = [rr.TimeColumn("time", duration=trace["t"])]
        send_series(rr, rec, "car/speed", ticks, trace["speed"])
        send_series(
            rr, rec, "car/steering", ticks, trace["steering_wheel_deg"] / STEERING_FULL_SCALE_DEG
        )
        for who, series in (("policy", result.plans), ("expert", result.expert)):
            values = {name: np.asarray(v) for name, v in series.items()}
            if len(values["t"]):
                frames = [rr.TimeColumn("time", duration=values["t"])]
                for signal in SIGNALS:
                    send_series(rr, rec, f"plan/{signal}/{who}", frames, values[signal])
        if log is not None:
            _log_front_camera(rr, rec, log, town)
        rec.flush()
        rec.disconnect()


def _log_map(rr: Any, rec: Any, result: AttemptResult, attempt: Attempt) -> None:
    """The route, the car's path coloured by who drove, and the interventions, on the map."""
    route = np.stack(to_lat_lon(attempt.path.x, attempt.path.y), axis=1)
    rec.log("map/route", rr.GeoLineStrings(lat_lon=[route], colors=[(150, 150, 150)]), static=True)
    trace = {name: np.asarray(values) for name, values in result.trace.items()}
    where = np.stack(to_lat_lon(trace["x"], trace["y"]), axis=1)
    engaged = trace["engaged"] > 0.5
    for who, mask, colour in (
        ("policy", engaged, (40, 200, 80)),
        ("safety_driver", ~engaged, (230, 60, 40)),
    ):
        runs = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
        strips = [where[a:b:10] for a, b in zip(runs[::2], runs[1::2], strict=True) if b - a > 10]
        if strips:
            rec.log(f"map/{who}", rr.GeoLineStrings(lat_lon=strips, colors=[colour]), static=True)
    if result.interventions:
        points = np.stack(
            to_lat_lon(
                np.array([i.x for i in result.interventions]),
                np.array([i.y for i in result.interventions]),
            ),
            axis=1,
        )
        rec.log(
            "map/interventions", rr.GeoPoints(lat_lon=points, colors=[(255, 0, 0)]), static=True
        )


def _log_front_camera(rr: Any, rec: Any, log: Path, town: int) -> None:
    """The front camera's images from the attempt's log, at their times in the attempt."""
    t0 = start_time_ns(town)
    with open_log(log) as opened:
        front = list(opened.messages([CAMERA_TOPICS["front"]]))
    stamps = np.array([(int(m.header_stamp_ns or 0) - t0) / 1e9 for m in front])
    send_images(
        rr,
        rec,
        "cameras/front",
        [rr.TimeColumn("time", duration=stamps)],
        [bytes(m.message.data) for m in front],
    )
