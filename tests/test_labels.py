"""Per-pixel labels: `drivelog synth --labels`, the profile's [labels], ingest, pretraining."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from drivelog import open_dataset
from drivelog.dataset import read_parquet
from drivelog.errors import ProfileError
from drivelog.images import ImageError, decode_flow, decode_label, label_png
from drivelog.profile import load_profile
from drivelog.sim.render import PALETTE
from drivelog.synth.log import LABEL_TOPICS
from pipelines.config import PretrainConfig
from pipelines.ingest import IngestConfig, run_ingest
from pipelines.pretrain import run_pretrain
from pipelines.synth import SynthOutputs, run_synth
from tests.conftest import SMALL, read_with_mcap, stamp


def image(encoding: str, values: np.ndarray) -> SimpleNamespace:
    """The fields of a sensor_msgs/Image that label_png reads."""
    h, w = values.shape[:2]
    data = np.ascontiguousarray(values).tobytes()
    return SimpleNamespace(encoding=encoding, width=w, height=h, step=len(data) // h, data=data)


@pytest.fixture(scope="module")
def labelled(tmp_path_factory: pytest.TempPathFactory) -> tuple[SynthOutputs, Path]:
    root = tmp_path_factory.mktemp("labels")
    outputs = run_synth(root / "drive.mcap", "mcap", replace(SMALL, minutes=0.3, labels=True))
    run_ingest([outputs.log], outputs.profile, root / "ds", IngestConfig(workers=2))
    return outputs, root / "ds"


def test_synth_writes_depth_classes_and_flow_beside_the_front_camera(
    labelled: tuple[SynthOutputs, Path],
) -> None:
    outputs, _ = labelled
    stamps: dict[str, list[int]] = {"front": [], "depth": [], "segmentation": [], "flow": []}
    topics = {"/camera/front/image/compressed": "front"} | {t: k for k, t in LABEL_TOPICS.items()}
    for topic, msg in read_with_mcap(outputs.log):
        if topic not in topics:
            continue
        kind = topics[topic]
        stamps[kind].append(stamp(msg))
        if kind == "depth":
            assert msg.encoding == "16UC1" and msg.width == SMALL.camera_size[0]
        if kind == "segmentation":
            assert msg.encoding == "mono8"
            assert int(np.frombuffer(bytes(msg.data), np.uint8).max()) < len(PALETTE)
        if kind == "flow":
            assert msg.encoding == "32FC2" and msg.step == SMALL.camera_size[0] * 8
    assert stamps["depth"] == stamps["front"] == stamps["segmentation"]
    assert stamps["flow"] == stamps["front"][1:]  # the first frame has none before it
    profile = load_profile(outputs.profile)
    assert profile.label_topics() == LABEL_TOPICS
    assert profile.labels.segmentation_classes == len(PALETTE)


def test_ingest_keeps_the_labels_of_every_kept_frame(
    labelled: tuple[SynthOutputs, Path],
) -> None:
    _, path = labelled
    dataset = open_dataset(path)
    assert dataset.labels == ["depth", "segmentation", "flow"]
    assert dataset.segmentation_classes == len(PALETTE)
    log = next(iter(dataset.record["logs"].values()))
    assert log["missing_labels"] == {"flow": 1}  # the first frame's: no frame before it
    for image_file in sorted((path / "logs").glob("*/images/*.parquet")):
        table = read_parquet(image_file)
        assert {"front_depth", "front_segmentation"} <= set(table.columns)
        depth = decode_label(table["front_depth"].iloc[0])
        classes = decode_label(table["front_segmentation"].iloc[0])
        assert depth.dtype == np.uint16 and classes.dtype == np.uint8
        assert depth.shape == classes.shape == (SMALL.camera_size[1], SMALL.camera_size[0])
        assert depth.min() > 0 and classes.max() < len(PALETTE)
        flow, valid = decode_flow(table["front_flow"].iloc[-1])
        assert flow.shape == (2, SMALL.camera_size[1], SMALL.camera_size[0]) and valid.mean() > 0.5


def test_label_images_are_resized_by_nearest_neighbour_and_converted_to_mm() -> None:
    metres = np.array([[1.0, 2.0], [3.0, np.inf]], dtype=np.float32)
    png = label_png(image("32FC1", metres), "depth", 4, 4)
    out = decode_label(png)
    assert out.shape == (4, 4) and set(np.unique(out)) == {0, 1000, 2000, 3000}
    classes = np.array([[1, 7]], dtype=np.uint8)
    out = decode_label(label_png(image("mono8", classes), "segmentation", 4, 2))
    assert set(np.unique(out)) == {1, 7}  # never a blend of two classes
    with pytest.raises(ImageError, match="encoding 'rgb8' is not supported"):
        label_png(image("rgb8", np.zeros((2, 2, 3), np.uint8)), "depth", 2, 2)
    with pytest.raises(ImageError, match="segmentation image encoding '16UC1'"):
        label_png(image("16UC1", np.zeros((2, 2), np.uint16)), "segmentation", 2, 2)


def test_flow_labels_are_stored_as_kitti_flow_pngs_scaled_with_the_image() -> None:
    flow = np.array([[[1.5, -2.0], [np.nan, np.nan]], [[0.25, 3.0], [-100.0, 0.0]]], np.float32)
    png = label_png(image("32FC2", flow), "flow", 2, 2)
    values = decode_label(png)
    # KITTI's layout, as OpenCV returns it (BGR): valid, v * 64 + 2^15, u * 64 + 2^15.
    assert values.dtype == np.uint16 and values.shape == (2, 2, 3)
    assert values[0, 0].tolist() == [1, 32768 - 128, 32768 + 96]
    out, valid = decode_flow(png)
    assert valid.tolist() == [[True, False], [True, True]]
    assert np.allclose(out[:, valid], flow.transpose(2, 0, 1)[:, valid], atol=1 / 64)
    # Twice the size: every vector twice as long, each pixel's taken from its nearest.
    doubled, valid = decode_flow(label_png(image("32FC2", flow), "flow", 4, 4))
    assert np.allclose(doubled[:, 0, 0], [3.0, -4.0]) and not valid[0, 3]
    with pytest.raises(ImageError, match="flow image encoding '32FC1'"):
        label_png(image("32FC1", np.zeros((2, 2), np.float32)), "flow", 2, 2)


def test_a_segmentation_topic_needs_its_class_count(tmp_path: Path) -> None:
    text = '[cameras]\nfront = "/f"\n[signals.speed]\ntopic = "/s"\nfield = "data"\n'
    text += '[signals.steering]\ntopic = "/w"\nfield = "data"\n[labels]\nsegmentation = "/seg"\n'
    (tmp_path / "p.toml").write_text(text)
    with pytest.raises(ProfileError, match="segmentation_classes"):
        load_profile(tmp_path / "p.toml")


def test_pretraining_learns_depth_and_segmentation_where_the_data_has_them(
    labelled: tuple[SynthOutputs, Path], tmp_path: Path
) -> None:
    _, path = labelled
    summary = run_pretrain(
        [path],
        tmp_path / "w.safetensors",
        PretrainConfig(steps=40, batch_size=8, channel_scale=0.125, lr=3e-3),
        lambda _: None,
    )
    assert set(summary["heads"]) == {"rgb", "depth", "segmentation"}
    for head in summary["heads"].values():
        assert head["final"] < head["first"]
