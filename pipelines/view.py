"""`drivelog view LOG|DATASET|RUN`: a Rerun recording laid out for driving.

Timelines: `log_time` (the front camera's time) and `frame` (the row of the frame table, or of the
evaluated split, in order). Entities:

- `cameras/{front,left,right}`: the JPEGs as they are stored (no re-encoding);
- `signals/{speed,steering,throttle,brake,yaw_rate}`: time series (those the data has);
- `route/command` (0 straight, 1 left, 2 right), `route/manoeuvre` (-1 lane following), and a
  text entry `route/events` where a command starts;
- `balance/weight`;
- `map/track`: the GNSS track as a line, and `map/position` per frame;
- for a run: `plan/{speed,steering}/{expert,predicted}` (the current value) and
  `plan/{speed,steering}/horizon`: the predicted line y + m Δ against the expert's a_{t+n} over
  the horizon, per frame, as 2D strips (x: seconds ahead);
- optical flow from the front frame before, as pictures (hue: direction, saturation: length,
  docs/flow.md): `flow/dis` (OpenCV's DIS) beside `flow/true` for a dataset that holds true
  flow, or `flow/learned` (the run's own flow model) for an MVF run on shards with `--flow`.

The blueprint puts the cameras side by side above the time series and the map.
"""

from __future__ import annotations

import logging
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import simplejpeg
import torch
from numpy.typing import NDArray

from drivelog import atomic, open_dataset
from drivelog.dataset import FLOW_LABEL, IMAGE_LOCATION, UnitImages, read_parquet
from drivelog.dataset import RECORD as DATASET_RECORD
from drivelog.errors import DrivelogError
from drivelog.flow import FlowNet, dis_flow, flow_colours
from drivelog.images import decode_flow, decode_jpeg
from drivelog.logs import open_log
from drivelog.model import SIGNALS
from drivelog.profile import CAMERA_ROLES
from drivelog.routes import COMMANDS
from drivelog.runs import evaluation_files, final_model, has_record, read_run
from drivelog.shards import FLOW_SOURCE, read_manifest
from drivelog.storage import StoragePath
from drivelog.train import model_from_checkpoint
from pipelines.config import RECORDING
from pipelines.recording import send_images, send_series

logger = logging.getLogger(__name__)

SIGNAL_COLUMNS = ("speed", "steering", "throttle", "brake", "yaw_rate")
IMAGE_TYPES = ("sensor_msgs/msg/CompressedImage", "sensor_msgs/CompressedImage")
GNSS_TYPES = ("sensor_msgs/msg/NavSatFix", "sensor_msgs/NavSatFix")


def is_recording(path: StoragePath) -> bool:
    """Whether a file is a Rerun recording (an .rrd starts with the magic `RRF` and a digit)."""
    if not path.is_file():
        return False
    with path.open("rb") as f:
        head = f.read(4)
    return head[:3] == b"RRF" and head[3:4].isdigit()


def default_output(target: StoragePath) -> StoragePath:
    """A folder's recording goes inside it (view.rrd); a file's beside it (NAME.rrd)."""
    return target / RECORDING if target.is_dir() else target.with_suffix(".rrd")


def _blueprint(
    cameras: list[str], series: list[str], has_map: bool, run: bool, flows: tuple[str, ...] = ()
) -> Any:
    import rerun.blueprint as rrb

    views = [rrb.Spatial2DView(origin=f"cameras/{c}", name=c) for c in cameras]
    views += [rrb.Spatial2DView(origin=f"flow/{f}", name=f"{f} flow") for f in flows]
    lower: list[Any] = [rrb.TimeSeriesView(origin=f"signals/{s}", name=s) for s in series]
    lower.append(rrb.TimeSeriesView(origin="route", name="route command"))
    lower.append(rrb.TimeSeriesView(origin="balance", name="balance weight"))
    if run:
        for signal in SIGNALS:
            lower.append(rrb.Spatial2DView(origin=f"plan/{signal}/horizon", name=f"{signal} plan"))
    if has_map:
        lower.append(rrb.MapView(origin="map", name="GNSS track"))
    return rrb.Blueprint(
        rrb.Vertical(rrb.Horizontal(*views), rrb.Grid(*lower), row_shares=[2, 3]),
        collapse_panels=True,
    )


def _times(rr: Any, frames: np.ndarray, stamps: np.ndarray) -> list[Any]:
    return [
        rr.TimeColumn("frame", sequence=frames),
        rr.TimeColumn("log_time", timestamp=stamps.astype("datetime64[ns]")),
    ]


def _flows(
    rr: Any,
    rec: Any,
    times: list[Any],
    pairs: list[tuple[bytes, bytes]],
    others: dict[str, Callable[[int, int], list[NDArray[np.float32]]]],
) -> tuple[str, ...]:
    """Log each (previous, current) JPEG pair's DIS flow and the flows that `others` give (of
    the pairs start:stop), as JPEG pictures on one scale per frame (the 99th percentile of the
    first's lengths)."""
    pictures: dict[str, list[bytes]] = {name: [] for name in (*others, "dis")}
    for start in range(0, len(pairs), 32):
        chunk = pairs[start : start + 32]
        decoded = [(decode_jpeg(a), decode_jpeg(b)) for a, b in chunk]
        flows = {name: make(start, start + len(chunk)) for name, make in others.items()}
        flows["dis"] = [dis_flow(a, b) for a, b in decoded]
        for k in range(len(chunk)):
            first = next(iter(flows.values()))[k]
            limit = float(np.percentile(np.hypot(*first), 99)) or 1.0
            for name in pictures:
                rgb = flow_colours(flows[name][k], limit)
                pictures[name].append(simplejpeg.encode_jpeg(rgb, quality=90))
    for name, jpegs in pictures.items():
        send_images(rr, rec, f"flow/{name}", times, jpegs)
    return tuple(pictures)


def _route_and_track(rr: Any, rec: Any, table: pd.DataFrame, times: list[Any]) -> bool:
    """Commands, manoeuvres, weights and the GNSS track; returns whether there is a map."""
    if "command" in table:
        send_series(rr, rec, "route/command", times, table["command"].to_numpy(np.float64))
        starts = table["command"].ne(table["command"].shift()) & table["command"].gt(0)
        for _, row in table[starts].iterrows():
            rec.set_time("frame", sequence=int(row["row"]))
            rec.set_time("log_time", timestamp=np.datetime64(int(row["timestamp_ns"]), "ns"))
            rec.log("route/events", rr.TextLog(f"turn {COMMANDS[int(row['command'])]} ahead"))
    if "manoeuvre" in table:
        send_series(rr, rec, "route/manoeuvre", times, table["manoeuvre"].to_numpy(np.float64))
    if "weight" in table:
        send_series(rr, rec, "balance/weight", times, table["weight"].to_numpy(np.float64))
    if not {"lat", "lon"} <= set(table.columns):
        return False
    fixes = table[["lat", "lon"]].dropna().to_numpy(np.float64)
    if len(fixes) == 0:
        return False
    rec.log("map/track", rr.GeoLineStrings(lat_lon=[fixes]), static=True)
    known = table[["lat", "lon"]].notna().all(axis=1).to_numpy()
    rec.send_columns(
        "map/position",
        indexes=_times(rr, *_index(table[known])),
        columns=rr.GeoPoints.columns(positions=fixes),
    )
    return True


def _index(table: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    return table["row"].to_numpy(np.int64), table["timestamp_ns"].to_numpy(np.int64)


def _dataset(rr: Any, rec: Any, path: StoragePath) -> Any:
    dataset = open_dataset(path)
    table = dataset.frames().reset_index(drop=True)
    if len(table) == 0:
        raise DrivelogError(f"{path}: the dataset has no frames")
    table["row"] = np.arange(len(table))
    times = _times(rr, *_index(table))
    cameras = [c for c in CAMERA_ROLES if c in dataset.cameras]
    jpegs: dict[str, list[bytes]] = {c: [] for c in cameras}
    images_of = UnitImages(cameras, keep=1)
    locations = table[list(IMAGE_LOCATION)].itertuples(index=False) if cameras else ()
    for log, unit, row in locations:  # a dataset without cameras has no image files
        images = images_of(path, str(log), int(unit))
        for camera in cameras:
            jpegs[camera].append(bytes(images[camera].iloc[int(row)]))
    for camera in cameras:
        send_images(rr, rec, f"cameras/{camera}", times, jpegs[camera])
    series = [s for s in SIGNAL_COLUMNS if s in table]
    for signal in series:
        send_series(rr, rec, f"signals/{signal}", times, table[signal].to_numpy(np.float64))
    has_map = _route_and_track(rr, rec, table, times)
    flows = _true_flows(rr, rec, path, table, jpegs["front"]) if "flow" in dataset.labels else ()
    return _blueprint(cameras, series, has_map, run=False, flows=flows)


def _true_flows(
    rr: Any, rec: Any, path: StoragePath, table: pd.DataFrame, fronts: list[bytes]
) -> tuple[str, ...]:
    """The dataset's true flow and DIS's, at every frame that has a frame before it in its
    episode and a true flow."""
    labels: list[bytes] = []
    labels_of = UnitImages([FLOW_LABEL], keep=1)
    for log, unit, row in table[list(IMAGE_LOCATION)].itertuples(index=False):
        labels.append(bytes(labels_of(path, str(log), int(unit))[FLOW_LABEL].iloc[int(row)]))
    after = table["episode"].eq(table["episode"].shift()).to_numpy()
    shown = [k for k in np.flatnonzero(after) if labels[k]]
    if not shown:
        return ()
    times = _times(rr, *_index(table.iloc[shown]))
    pairs = [(fronts[k - 1], fronts[k]) for k in shown]

    def true(start: int, stop: int) -> list[NDArray[np.float32]]:
        return [decode_flow(labels[k])[0] for k in shown[start:stop]]

    return _flows(rr, rec, times, pairs, {"true": true})


def _run(rr: Any, rec: Any, path: Path) -> Any:
    record = read_run(path)
    shards = record.shards
    found = [s for s in ("test", "val") if evaluation_files(path, s)[1].is_file()]
    if not found:
        raise DrivelogError(f"{path}: no predictions; run drivelog evaluate {path} --shards ...")
    split = found[0]
    predictions = read_parquet(evaluation_files(path, split)[1])
    manifest = read_manifest(shards)
    n = manifest.horizon_frames
    columns = ["episode", "frame", "timestamp_ns", "front"]
    columns += [f"{k}_{i}" for k in ("delta", *SIGNALS) for i in range(n)]
    flow_model = None
    if record.model["kind"] == "mvf" and manifest.has_flow:
        columns.append(FLOW_SOURCE)
        flow_model = model_from_checkpoint(final_model(path)).flow_net
    shard_rows = pd.concat(
        [read_parquet(shards / name, columns) for name in manifest.splits[split].shards],
        ignore_index=True,
    )
    table = predictions.merge(shard_rows, on=["episode", "frame"], how="inner")
    table["row"] = np.arange(len(table))
    times = _times(rr, *_index(table))
    send_images(rr, rec, "cameras/front", times, [bytes(b) for b in table["front"]])
    flows: tuple[str, ...] = ()
    if flow_model is not None:
        pairs = [
            (bytes(a), bytes(b)) for a, b in zip(table[FLOW_SOURCE], table["front"], strict=True)
        ]
        flows = _flows(rr, rec, times, pairs, {"learned": _learned(flow_model, pairs)})
    for signal in SIGNALS:
        send_series(rr, rec, f"plan/{signal}/expert", times, table[signal].to_numpy(np.float64))
        predicted = table[f"predicted_{signal}"].to_numpy(np.float64)
        send_series(rr, rec, f"plan/{signal}/predicted", times, predicted)
        send_series(rr, rec, f"signals/{signal}", times, table[signal].to_numpy(np.float64))
        delta = table[[f"delta_{i}" for i in range(n)]].to_numpy(np.float64)
        expert = table[[f"{signal}_{i}" for i in range(n)]].to_numpy(np.float64)
        slope = table[f"predicted_{signal}_slope"].to_numpy(np.float64)
        for k in range(len(table)):
            rec.set_time("frame", sequence=int(k))
            rec.set_time("log_time", timestamp=np.datetime64(int(table["timestamp_ns"][k]), "ns"))
            line = np.stack([delta[k], predicted[k] + slope[k] * delta[k]], axis=1)
            rec.log(
                f"plan/{signal}/horizon",
                rr.LineStrips2D(
                    [np.stack([delta[k], expert[k]], axis=1), line],
                    colors=[(80, 160, 255), (255, 120, 40)],
                    labels=["expert", "predicted"],
                ),
            )
    _route_and_track(rr, rec, table, times)
    return _blueprint(["front"], list(SIGNALS), False, run=True, flows=flows)


def _learned(
    model: FlowNet, pairs: list[tuple[bytes, bytes]]
) -> Callable[[int, int], list[NDArray[np.float32]]]:
    """A flow model's flows of (previous, current) JPEG pairs, start:stop."""

    def flows(start: int, stop: int) -> list[NDArray[np.float32]]:
        chunk = pairs[start:stop]
        images = [torch.from_numpy(np.stack([decode_jpeg(p[i]) for p in chunk])) for i in (0, 1)]
        with torch.no_grad():
            return list(model.eval().predict(*images).numpy())

    return flows


def _log(rr: Any, rec: Any, path: Path) -> Any:
    """A raw log: every compressed image topic, and the GNSS track."""
    cameras: dict[str, str] = {}
    fixes: list[tuple[float, float]] = []
    with open_log(path) as log:
        topics = {name: info.msgtype for name, info in log.topics().items()}
        wanted = [t for t, m in topics.items() if m in IMAGE_TYPES or m in GNSS_TYPES]
        if not wanted:
            raise DrivelogError(f"{path}: no compressed image or NavSatFix topic to show")
        for k, message in enumerate(log.messages(wanted)):
            rec.set_time("frame", sequence=k)
            rec.set_time("log_time", timestamp=np.datetime64(message.log_time_ns, "ns"))
            msg = message.message
            if topics[message.topic] in IMAGE_TYPES:
                entity = cameras.setdefault(
                    message.topic, "cameras/" + message.topic.strip("/").replace("/", "_")
                )
                rec.log(entity, rr.EncodedImage(contents=bytes(msg.data), media_type="image/jpeg"))
            elif np.isfinite(msg.latitude) and np.isfinite(msg.longitude):
                fixes.append((float(msg.latitude), float(msg.longitude)))
                rec.log("map/position", rr.GeoPoints(lat_lon=[fixes[-1]]))
        if log.damage:
            logger.warning("%s", log.damage)
    if fixes:
        rec.log("map/track", rr.GeoLineStrings(lat_lon=[fixes]), static=True)
    import rerun.blueprint as rrb

    views: list[Any] = [rrb.Spatial2DView(origin=e, name=t) for t, e in cameras.items()]
    if fixes:
        views.append(rrb.MapView(origin="map", name="GNSS track"))
    return rrb.Blueprint(rrb.Grid(*views), collapse_panels=True)


def kind_of(target: StoragePath) -> str:
    if has_record(target):
        return "run"
    if (target / DATASET_RECORD).is_file():
        return "dataset"
    if target.exists():
        return "log"
    raise DrivelogError(f"{target}: no such log, dataset or run")


def run_view(
    target: StoragePath, out: StoragePath | None = None, serve: bool = False
) -> StoragePath:
    """Write the recording of a log, dataset or run to `out` (atomically); with `serve`, also
    serve it to a web viewer until interrupted. Returns the file written.

    A dataset may be at an fsspec URL, and so may `out`: the recording is then made in a local
    temporary file and copied there.
    """
    kind = kind_of(target)
    if kind != "dataset" and not isinstance(target, Path):
        raise DrivelogError(f"{target}: logs and runs are viewed from local paths")
    return _view(target, out if out is not None else default_output(target), kind, serve)


@atomic.writes_to("path", "view", folder=False, inputs=("target",), within_inputs=True)
def _view(target: StoragePath, path: StoragePath, kind: str, serve: bool) -> StoragePath:
    import rerun as rr

    atomic.refuse_unless_own(path, "a Rerun recording (it does not start as one)", is_recording)
    with tempfile.TemporaryDirectory() as local:
        recording = path if isinstance(path, Path) else Path(local) / path.name
        _record(rr, kind, target, recording)
        if not isinstance(path, Path):
            with atomic.atomic_path(path) as tmp:
                tmp.fs.put_file(str(recording), tmp.path)
        if serve:
            _serve(rr, recording)
    return path


def _record(rr: Any, kind: str, target: StoragePath, path: Path) -> None:
    rec = rr.RecordingStream("drivelog", recording_id=f"{kind}:{target.resolve()}")
    with atomic.atomic_path(path) as tmp:
        rec.save(str(tmp))
        makers: dict[str, Callable[..., Any]] = {"run": _run, "dataset": _dataset, "log": _log}
        blueprint = makers[kind](rr, rec, target)
        rec.send_blueprint(blueprint)
        rec.flush()
        rec.disconnect()


def _serve(rr: Any, recording: Path) -> None:
    """Serve a saved recording over gRPC to a web viewer, until Ctrl-C."""
    import time

    rec = rr.RecordingStream("drivelog")
    uri = rec.serve_grpc()
    rec.log_file_from_path(recording)
    rr.serve_web_viewer(connect_to=uri, open_browser=False)
    print(f"serving {recording}: open the web viewer printed above (Ctrl-C stops)", flush=True)
    while True:
        time.sleep(1)
