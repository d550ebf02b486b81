"""`drivelog features`: the frozen encoder's output cached once; training and evaluation read it
in place of the images, and give what the images give."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from safetensors.torch import load_file, save_file

from cli.main import main
from drivelog.config import ExportConfig, TrainConfig
from drivelog.errors import DrivelogError
from drivelog.features import (
    MOTION,
    RECORD,
    FeatureSet,
    cached_features,
    encoder_fingerprint,
    folder_name,
)
from drivelog.flow import WEIGHTS_VERSION
from drivelog.images import decode_jpeg
from drivelog.model import DrivingPolicy, ModelConfig
from drivelog.runs import METRICS
from drivelog.shards import FLOW_SOURCE, read_manifest
from drivelog.weights import FLOW, FLOW_FORMAT, load_flow, load_perception, write_weights
from pipelines.evaluate import run_evaluate
from pipelines.export import run_export
from pipelines.features import run_features
from pipelines.train import run_train

CHANNEL_SCALE = 0.125
QUIET = {"echo": lambda _: None}


def encoder_weights(path: Path, seed: int) -> Path:
    """A frozen encoder as a user's own weights file (what pretrain's would be, untrained)."""
    torch.manual_seed(seed)
    encoder = DrivingPolicy(ModelConfig(channel_scale=CHANNEL_SCALE)).encoder.state_dict()
    save_file({f"encoder.{k}": v.contiguous() for k, v in encoder.items()}, str(path))
    return path


@pytest.fixture(scope="module")
def weights(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return encoder_weights(tmp_path_factory.mktemp("encoder") / "perception.safetensors", 7)


@pytest.fixture
def shards(training_shards: Path, tmp_path: Path) -> Path:
    """A copy of the session's shards, so that features may be written inside it."""
    return Path(shutil.copytree(training_shards, tmp_path / "shards"))


@pytest.fixture(scope="module")
def made_once(
    training_shards: Path, weights: Path, tmp_path_factory: pytest.TempPathFactory
) -> Path:
    """The session's shards with their features made (every camera, float16), once."""
    shards = Path(shutil.copytree(training_shards, tmp_path_factory.mktemp("made") / "shards"))
    run_features(shards, weights, channel_scale=CHANNEL_SCALE, **QUIET)
    return shards


@pytest.fixture
def featured(made_once: Path, tmp_path: Path) -> Path:
    """A copy of the shards with their features made, for the tests that begin there (making
    them took each of those tests 11 s)."""
    return Path(shutil.copytree(made_once, tmp_path / "shards"))


def train(shards: Path, out: Path, weights: Path, **options: object) -> dict[str, object]:
    model = str(options.pop("model", "mv"))
    cfg = TrainConfig(
        model=model,
        steps=int(options.pop("steps", 50)),  # type: ignore[call-overload]
        batch_size=8,
        log_every=1,
        channel_scale=CHANNEL_SCALE,
        workers=int(options.pop("workers", 0)),  # type: ignore[call-overload]
        e2e=bool(options.pop("e2e", False)),
        checkpoint_every=10**6,
        val_every=25,
    )
    return run_train(shards, out, cfg, perception_weights=weights, **options, **QUIET)


def losses(run: Path) -> np.ndarray:
    rows = [json.loads(line) for line in (run / METRICS).read_text().splitlines()]
    return np.array([r["loss"] for r in rows if "loss" in r])


def model_tensors(run: Path) -> dict[str, torch.Tensor]:
    tensors = load_file(str(run / "model.safetensors"))
    return {k: v for k, v in tensors.items() if k.startswith("model.")}


@pytest.fixture(scope="module")
def image_run(
    training_shards: Path, weights: Path, tmp_path_factory: pytest.TempPathFactory
) -> tuple[Path, dict[str, object]]:
    """Fifty steps of MV from the images, which the cached runs are held against."""
    run = tmp_path_factory.mktemp("images") / "run"
    return run, train(training_shards, run, weights, features=False, workers=2)


@pytest.mark.parametrize(
    ("dtype", "loss_rtol", "weight_atol"),
    [
        ("float32", 1e-5, 1e-6),  # the very numbers the images give
        # The rounding of half precision, grown over 50 SGD steps: one bias of 16 drifted
        # 0.021 once the shards' weights came from 3 steering bins (0.02 held at 10).
        ("float16", 0.05, 0.03),
    ],
)
def test_fifty_steps_on_cached_features_match_fifty_on_images(
    shards: Path,
    weights: Path,
    image_run: tuple[Path, dict[str, object]],
    tmp_path: Path,
    dtype: str,
    loss_rtol: float,
    weight_atol: float,
) -> None:
    """MV: three cameras, self-attention and noise-dropout on the side views, so every part
    that follows perception sees the cached features as it saw the encoder's."""
    run, images = image_run
    made = run_features(
        shards, weights, tmp_path / "features", channel_scale=CHANNEL_SCALE, dtype=dtype, **QUIET
    )
    cached = train(shards, tmp_path / "cached", weights, features=tmp_path / "features", workers=2)
    assert images["inputs"] == "images: as asked (--no-features)"
    assert cached["inputs"] == f"cached features {made['folder']}"
    a, b = losses(run), losses(tmp_path / "cached")
    assert len(a) == len(b) == 50
    np.testing.assert_allclose(b, a, rtol=loss_rtol)
    wa, wb = model_tensors(run), model_tensors(tmp_path / "cached")
    assert wa.keys() == wb.keys()
    for key in wa:
        torch.testing.assert_close(wb[key], wa[key], atol=weight_atol, rtol=0)
    va, vb = images["validation"], cached["validation"]  # type: ignore[index]
    for signal in ("speed", "steering"):
        assert vb[signal]["mae"] == pytest.approx(va[signal]["mae"], rel=10 * loss_rtol)


def test_the_cache_holds_the_encoders_output_row_for_row(featured: Path, weights: Path) -> None:
    """Read back with pyarrow: per shard, the shard's rows in the shard's row groups, and each
    camera's bytes are the encoder's output for the decoded image, in float16."""
    shards = featured
    made = run_features(shards, weights, channel_scale=CHANNEL_SCALE, **QUIET)  # made already
    policy = DrivingPolicy(ModelConfig(channel_scale=CHANNEL_SCALE))
    policy.encoder.load_state_dict(
        {k.removeprefix("encoder."): v for k, v in load_file(str(weights)).items()}
    )
    fingerprint = encoder_fingerprint(policy.encoder)
    folder = shards / "features" / folder_name(fingerprint)
    assert made["folder"] == str(folder)
    record = json.loads((folder / RECORD).read_text())
    manifest = read_manifest(shards)
    assert record["encoder"]["fingerprint"] == fingerprint
    assert record["cameras"] == list(manifest.cameras) == ["front", "left", "right"]
    assert record["dtype"] == "float16" and len(record["shape"]) == 3
    assert record["splits"].keys() == manifest.splits.keys()
    for split, info in manifest.splits.items():
        assert record["splits"][split]["shards"] == list(info.shards)
        for shard in info.shards:
            ours, theirs = pq.ParquetFile(folder / shard), pq.ParquetFile(shards / shard)
            sizes = [ours.metadata.row_group(i).num_rows for i in range(ours.num_row_groups)]
            assert sizes == [
                theirs.metadata.row_group(i).num_rows for i in range(theirs.num_row_groups)
            ]
            cached, source = ours.read().to_pandas(), theirs.read().to_pandas()
            assert (cached["frame"] == source["frame"]).all()
            assert (cached["episode"] == source["episode"]).all()
    cached = pq.read_table(folder / manifest.splits["test"].shards[0]).to_pandas()
    source = pq.read_table(shards / manifest.splits["test"].shards[0]).to_pandas()
    for camera in record["cameras"]:
        images = torch.from_numpy(np.stack([decode_jpeg(j) for j in source[camera][:16]]))
        with torch.no_grad():
            expected = policy.perceive(images[:, None])[:, 0].numpy()
        stored = np.stack(
            [np.frombuffer(b, np.float16).reshape(record["shape"]) for b in cached[camera][:16]]
        )
        np.testing.assert_allclose(stored, expected, rtol=1e-3, atol=1e-3)


def test_training_says_what_it_reads_and_reads_images_where_the_cache_cannot_serve(
    featured: Path, weights: Path, tmp_path: Path
) -> None:
    shards = featured
    folder = next((shards / "features").iterdir())

    def inputs(name: str, weights: Path = weights, **options: object) -> object:
        return train(shards, tmp_path / name, weights, steps=2, **options)["inputs"]

    assert inputs("sv", model="sv") == f"cached features {folder}"
    assert inputs("mv") == f"cached features {folder}"
    assert inputs("e2e", e2e=True) == "images: perception trains end to end"
    said = inputs("mvf", model="mvf", flow_weights="random")
    assert said == f"images: {folder}: no motion features of this flow model (make them with " + (
        "drivelog features --flow)"
    )
    other = encoder_weights(tmp_path / "other.safetensors", 8)
    said = inputs("other", other)
    assert isinstance(said, str) and said.startswith("images: no features of this encoder")
    # Evaluation too: the run's encoder is the cache's, so its features serve.
    from_cache = run_evaluate([tmp_path / "mv"], shards, "test")[str(tmp_path / "mv")]
    shutil.rmtree(shards / "features")
    from_images = run_evaluate([tmp_path / "mv"], shards, "test")[str(tmp_path / "mv")]
    for signal in ("speed", "steering"):
        assert from_cache[signal]["mae"] == pytest.approx(from_images[signal]["mae"], rel=1e-3)


def flow_weights(path: Path, seed: int) -> Path:
    """An untrained flow model as drivelog pretrain --flow would write its weights."""
    torch.manual_seed(seed)
    policy = DrivingPolicy(ModelConfig(kind="mvf", channel_scale=CHANNEL_SCALE))
    summary = {"format": FLOW_FORMAT, "format_version": WEIGHTS_VERSION}
    write_weights(path, FLOW, policy.flow_net, summary)  # type: ignore[arg-type]
    return path


@pytest.fixture(scope="module")
def flow(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return flow_weights(tmp_path_factory.mktemp("flow") / "flow.safetensors", 3)


def test_mvf_on_cached_motion_features_matches_mvf_on_images(
    shards: Path, weights: Path, flow: Path, tmp_path: Path
) -> None:
    """MVF: the flow model's features of the front frame before and this one, cached beside
    the cameras' (float32), give the losses and weights that the images give, step for step;
    the cache holds them row for row as the model computes them."""
    mvf = {"model": "mvf", "flow_weights": flow, "steps": 20}
    images = train(shards, tmp_path / "images", weights, features=False, **mvf)
    made = run_features(
        shards, weights, channel_scale=CHANNEL_SCALE, dtype="float32", flow=flow, **QUIET
    )
    cached = train(shards, tmp_path / "cached", weights, **mvf)
    assert cached["inputs"] == f"cached features {made['folder']}"
    a, b = losses(tmp_path / "images"), losses(tmp_path / "cached")
    assert len(a) == len(b) == 20
    np.testing.assert_allclose(b, a, rtol=1e-5)
    wa, wb = model_tensors(tmp_path / "images"), model_tensors(tmp_path / "cached")
    for key in wa:
        torch.testing.assert_close(wb[key], wa[key], atol=1e-6, rtol=0)
    va, vb = images["validation"], cached["validation"]  # type: ignore[index]
    for signal in ("speed", "steering"):
        assert vb[signal]["mae"] == pytest.approx(va[signal]["mae"], rel=1e-4)
    # Row for row: the stored motion features are the model's for the decoded pair.
    folder = Path(str(made["folder"]))
    record = json.loads((folder / RECORD).read_text())
    policy = DrivingPolicy(ModelConfig(kind="mvf", channel_scale=CHANNEL_SCALE))
    load_flow(policy, flow)
    assert record["motion"]["fingerprint"] == encoder_fingerprint(policy.flow_net)
    assert record["motion"]["shape"][1:] == record["shape"][1:]  # on the encoder's grid
    shard = read_manifest(shards).splits["test"].shards[0]
    stored, source = (pq.read_table(f / shard).to_pandas() for f in (folder, shards))
    pair = [
        torch.from_numpy(np.stack([decode_jpeg(j) for j in source[c][:8]]))
        for c in (FLOW_SOURCE, "front")
    ]
    with torch.no_grad():
        expected = policy.motion(*pair, tuple(record["shape"][1:])).numpy()
    motion = np.stack(
        [
            np.frombuffer(b, np.float32).reshape(record["motion"]["shape"])
            for b in stored[MOTION][:8]
        ]
    )
    np.testing.assert_allclose(motion, expected, rtol=1e-5, atol=1e-6)


def test_motion_features_of_another_flow_model_are_stale_and_bad_flow_asks_are_one_line(
    featured: Path, weights: Path, flow: Path, tmp_path: Path
) -> None:
    """A cache of the cameras alone serves SV and MV and not MVF, whose training would read
    images and say why (cached_features: what training and evaluation ask); made with --flow
    it serves all three; MVF on other flow weights finds it stale, and drivelog features
    --flow with those makes it again. Asks that cannot be met are refused before anything is
    written."""
    shards = featured
    folder = Path(
        str(run_features(shards, weights, channel_scale=CHANNEL_SCALE, **QUIET)["folder"])
    )

    def inputs(flow: Path | None, model: str = "mvf") -> str:
        policy = DrivingPolicy(ModelConfig(kind=model, channel_scale=CHANNEL_SCALE))
        load_perception(policy, weights)
        if flow is not None:
            load_flow(policy, flow)
        return cached_features(shards, policy, True)[1]

    stale = f"images: {folder}: no motion features of this flow model (make them with drivelog "
    assert inputs(flow) == stale + "features --flow)"
    assert inputs(None, "mv") == f"cached features {folder}"
    lines: list[str] = []
    run_features(shards, weights, channel_scale=CHANNEL_SCALE, flow=flow, echo=lines.append)
    assert any("without these motion features); making it again" in line for line in lines)
    assert inputs(flow) == inputs(None, "sv") == f"cached features {folder}"
    other = flow_weights(tmp_path / "other.safetensors", 4)
    assert inputs(other) == stale + "features --flow)"  # made again as with `flow` above
    lines.clear()  # a cache with motion features serves an ask without them
    run_features(shards, weights, channel_scale=CHANNEL_SCALE, echo=lines.append)
    assert lines == [f"{folder}: already made for this encoder, these shards and cameras"]
    before = sorted(p.name for p in tmp_path.iterdir())
    for options, why in (
        ({"cameras": ["left"]}, "--flow: MVF's motion features come with the front camera's"),
        ({"flow": tmp_path / "nothing.safetensors"}, "no such optical-flow weights file"),
        ({"flow": weights}, r"not optical-flow weights \(drivelog pretrain --flow's\)"),
    ):
        options = {"flow": flow, **options}
        with pytest.raises(DrivelogError, match=why):
            run_features(shards, weights, tmp_path / "f", channel_scale=CHANNEL_SCALE, **options)
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_motion_features_need_the_shards_previous_frames(
    training_shards: Path, weights: Path, flow: Path, tmp_path: Path
) -> None:
    datasets = read_manifest(training_shards).data["datasets"]
    shards = tmp_path / "shards"
    run_export([Path(d["path"]) for d in datasets["train"]], shards, cfg=ExportConfig(shard_mb=1))
    with pytest.raises(DrivelogError, match="no previous front frames for optical flow; export"):
        run_features(shards, weights, channel_scale=CHANNEL_SCALE, flow=flow, **QUIET)
    assert not (shards / "features").exists()


def test_features_of_other_shards_are_stale_refused_and_made_again(
    training_shards: Path, weights: Path, tmp_path: Path
) -> None:
    """The shards exported again (another validation share): the cache made before no longer
    matches them, so training reads images and says why; drivelog features makes it anew."""
    shards, features = tmp_path / "shards", tmp_path / "features"
    manifest = read_manifest(training_shards)
    made = manifest.data["datasets"]
    datasets = {s: [Path(d["path"]) for d in made[s]] for s in ("train", "test")}

    def export(val_fraction: float) -> None:
        cfg = ExportConfig(shard_mb=0.3, val_fraction=val_fraction)
        run_export(datasets["train"], shards, test=datasets["test"], cfg=cfg)

    export(0.34)
    made = run_features(shards, weights, features, channel_scale=CHANNEL_SCALE, **QUIET)
    export(0.5)
    said = train(shards, tmp_path / "run", weights, steps=2, model="sv", features=features)
    assert said["inputs"] == f"images: {made['folder']}: stale, made from other shards (run " + (
        "drivelog features again)"
    )
    # A stale cache is replaced whole: never with a file of the user's inside it.
    mine = Path(made["folder"]) / "notes.txt"
    mine.write_text("mine")
    with pytest.raises(DrivelogError, match=r"also holds notes\.txt, which drivelog features"):
        run_features(shards, weights, features, channel_scale=CHANNEL_SCALE, **QUIET)
    assert mine.read_text() == "mine"
    mine.unlink()
    lines: list[str] = []
    run_features(shards, weights, features, channel_scale=CHANNEL_SCALE, echo=lines.append)
    assert any("stale" in line for line in lines)
    again = train(shards, tmp_path / "run2", weights, steps=2, model="sv", features=features)
    assert again["inputs"] == f"cached features {made['folder']}"


def test_the_cameras_asked_for_alone_and_a_cache_of_more_cameras_serves_fewer(
    shards: Path, weights: Path, tmp_path: Path
) -> None:
    """SV reads the front camera alone, so its plans cache that one (a third of the work); MV
    then finds it short of its side cameras, reads images and says so, and drivelog features
    makes the cache again with all three, which serves SV as well."""
    made = run_features(shards, weights, channel_scale=CHANNEL_SCALE, cameras=["front"], **QUIET)
    folder = Path(str(made["folder"]))
    assert made["cameras"] == ["front"]
    shard = read_manifest(shards).splits["train"].shards[0]
    assert pq.ParquetFile(folder / shard).schema_arrow.names == [
        "episode",
        "frame",
        "front",
    ]
    assert train(shards, tmp_path / "sv", weights, steps=2, model="sv")["inputs"] == (
        f"cached features {folder}"
    )
    assert train(shards, tmp_path / "mv", weights, steps=2)["inputs"] == (
        f"images: {folder}: no features of camera left"
    )
    lines: list[str] = []
    again = run_features(shards, weights, channel_scale=CHANNEL_SCALE, echo=lines.append)
    assert again["cameras"] == ["front", "left", "right"]
    assert any("for fewer cameras or without these motion" in line for line in lines)
    lines.clear()  # the three cameras' cache is current for the front one alone, in any order
    run_features(
        shards, weights, channel_scale=CHANNEL_SCALE, cameras=["right", "front"], echo=lines.append
    )
    assert lines == [f"{folder}: already made for this encoder, these shards and cameras"]
    for cameras, why in (([], "no camera asked for"), (["rear"], "no camera rear")):
        with pytest.raises(
            DrivelogError, match=f"the shards have cameras front, left, right; {why}"
        ):
            run_features(shards, weights, channel_scale=CHANNEL_SCALE, cameras=cameras, **QUIET)


def test_a_second_run_makes_nothing_and_only_its_own_files_are_touched(
    shards: Path, weights: Path, tmp_path: Path
) -> None:
    root = tmp_path / "features"
    root.mkdir()
    (root / "notes.txt").write_text("mine")
    made = run_features(shards, weights, root, channel_scale=CHANNEL_SCALE, **QUIET)
    folder = Path(str(made["folder"]))
    stamps = {p: p.stat().st_mtime_ns for p in folder.rglob("*")}
    leftover = root / f".{folder.name}.partial-99999"  # what a killed run left
    leftover.mkdir()
    lines: list[str] = []
    run_features(shards, weights, root, channel_scale=CHANNEL_SCALE, echo=lines.append)
    assert lines == [f"{folder}: already made for this encoder, these shards and cameras"]
    assert {p: p.stat().st_mtime_ns for p in folder.rglob("*")} == stamps
    assert (root / "notes.txt").read_text() == "mine"
    # A folder of the user's where the cache would go is never replaced.
    shutil.rmtree(folder)
    folder.mkdir()
    (folder / "keep.txt").write_text("mine")
    with pytest.raises(DrivelogError, match="drivelog replaces only what it wrote"):
        run_features(shards, weights, root, channel_scale=CHANNEL_SCALE, **QUIET)
    assert (folder / "keep.txt").read_text() == "mine"
    shutil.rmtree(folder)
    run_features(shards, weights, root, channel_scale=CHANNEL_SCALE, **QUIET)
    assert not leftover.exists() and (root / "notes.txt").is_file()


def test_damaged_or_foreign_features_are_one_line(
    featured: Path, weights: Path, tmp_path: Path
) -> None:
    shards = featured
    made = run_features(shards, weights, channel_scale=CHANNEL_SCALE, **QUIET)  # made already
    folder = Path(str(made["folder"]))
    for shard in read_manifest(shards).splits["train"].shards:
        table = pq.read_table(folder / shard)
        pq.write_table(table.slice(0, len(table) - 1), folder / shard)  # a row short
    with pytest.raises(DrivelogError, match="the features are damaged"):
        train(shards, tmp_path / "run", weights, steps=2, model="sv")
    for shard in read_manifest(shards).splits["train"].shards:
        (folder / shard).unlink()
    with pytest.raises(DrivelogError, match="missing; make the features again"):
        train(shards, tmp_path / "run1", weights, steps=2, model="sv")
    record = json.loads((folder / RECORD).read_text())
    (folder / RECORD).write_text(json.dumps({**record, "format_version": 99}))
    with pytest.raises(DrivelogError, match="features of format version 99"):
        train(shards, tmp_path / "run2", weights, steps=2, model="sv")
    with pytest.raises(DrivelogError, match="--dtype bfloat16"):
        run_features(
            shards, weights, tmp_path / "f", channel_scale=CHANNEL_SCALE, dtype="bfloat16", **QUIET
        )


def test_the_command_line(
    shards: Path, weights: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    features = tmp_path / "features"
    args = [
        "features",
        str(shards),
        "--perception",
        str(weights),
        "--channel-scale",
        str(CHANNEL_SCALE),
    ]
    assert main([*args, "--out", str(features), "--dtype", "float32"]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"features: {features}/") and "x 3 cameras, float32" in out
    run = tmp_path / "run"
    common = [
        "--out",
        str(run),
        "--steps",
        "2",
        "--batch-size",
        "8",
        "--channel-scale",
        str(CHANNEL_SCALE),
    ]
    common += ["--workers", "0"]
    train_args = ["train", str(shards), *common, "--perception-weights", str(weights)]
    assert main([*train_args, "--features", str(features)]) == 0
    assert json.loads((run / "run.json").read_text())["inputs"].startswith("cached features")
    assert main([*train_args, "--force", "--no-features"]) == 0
    assert json.loads((run / "run.json").read_text())["inputs"] == (
        "images: as asked (--no-features)"
    )
    assert main(["features", str(shards), "--perception", str(weights)]) == 1  # width 1: no fit
    assert "another --channel-scale?" in capsys.readouterr().err
    front = ["--out", str(tmp_path / "front"), "--cameras", "front"]
    assert main([*args, *front]) == 0
    assert "x 1 camera, float16" in capsys.readouterr().out
    assert main([*args, "--out", str(tmp_path / "rear"), "--cameras", "rear"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.endswith(f"{shards}: the shards have cameras front, left, right; no camera rear")
    assert len(err.splitlines()) == 1 and not (tmp_path / "rear").exists()
    flow = ["--out", str(tmp_path / "motion"), "--flow", str(tmp_path / "none.safetensors")]
    assert main([*args, *flow]) == 1
    err = capsys.readouterr().err.strip()
    assert err.endswith("none.safetensors: no such optical-flow weights file")
    assert len(err.splitlines()) == 1 and not (tmp_path / "motion").exists()


def test_a_run_reads_cached_features_in_its_own_process_by_default(
    featured: Path, weights: Path, tmp_path: Path
) -> None:
    """Loader workers by default: none reading cached features (on few cores a worker takes
    the trainer's CPU), 2 reading images; a count that is set is kept; a resumed run keeps its
    own count whatever it reads now (the count keys the batches already delivered)."""
    shards = featured
    cfg = TrainConfig(
        model="sv", steps=4, batch_size=8, channel_scale=CHANNEL_SCALE, val_every=10**6
    )

    def loader_workers(run: str, cfg: TrainConfig = cfg, **options: object) -> object:
        made = run_train(
            shards, tmp_path / run, cfg, perception_weights=weights, **options, **QUIET
        )
        assert (
            json.loads((tmp_path / run / "run.json").read_text())["loader_workers"]
            == made["loader_workers"]
        )
        return made["loader_workers"]

    assert loader_workers("features") == 0
    assert loader_workers("images", features=False) == 2
    assert loader_workers("set", replace(cfg, workers=1)) == 1
    assert loader_workers("resumed", features=False, stop_after=2) == 2
    assert loader_workers("resumed", resume=True) == 2
    resumed = json.loads((tmp_path / "resumed" / "run.json").read_text())
    assert resumed["inputs"].startswith("cached features") and resumed["steps_done"] == 4


def test_rows_of_features_read_in_one_piece_are_the_rows_read_one_by_one() -> None:
    cache = FeatureSet(Path("f"), "0" * 64, ("front",), "float16", (2, 3, 4), "")
    rows = [np.arange(24, dtype=np.float16).tobytes(), np.ones(24, np.float16).tobytes()]
    together = cache.arrays(rows)
    assert together.shape == (2, 1, 2, 3, 4) and together.flags.writeable
    assert all(np.array_equal(together[i, 0], cache.array(r)) for i, r in enumerate(rows))
    cameras = cache.arrays([*rows, *rows[::-1]], cameras=2)  # row after row, camera after camera
    assert cameras.shape == (2, 2, 2, 3, 4)
    assert np.array_equal(cameras[0, 1], cache.array(rows[1]))
    assert np.array_equal(cameras[1, 0], cache.array(rows[1]))
    with pytest.raises(ValueError, match="not 48 bytes"):
        cache.arrays([rows[0], rows[1][:-2]])
