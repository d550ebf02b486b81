"""MVF's optical-flow model (PWC-Net): its pieces by hand, the synth town's true flow, training
it with `drivelog pretrain --flow`, MVF on its features, and its end-point error beside DIS's."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import save_file

from drivelog.config import SynthConfig
from drivelog.errors import DrivelogError
from drivelog.flow import (
    FlowNet,
    correlation,
    end_point_error,
    supervised_loss,
    visible,
    warp,
)
from drivelog.model import DrivingPolicy, ModelConfig
from drivelog.sim import world
from drivelog.sim.render import RIG, CameraRenderer
from drivelog.storage import as_path
from drivelog.synth.log import SyntheticDrive
from drivelog.weights import is_flow_weights, load_flow
from pipelines.config import PretrainConfig
from pipelines.ingest import IngestConfig, run_ingest
from pipelines.pretrain_flow import FramePairs, flow_errors, run_pretrain_flow
from pipelines.synth import run_synth
from pipelines.view import run_view
from tests.conftest import SMALL, entities

QUIET = {"echo": lambda _: None}


def test_correlation_peaks_at_the_displacement_between_the_features() -> None:
    torch.manual_seed(0)
    first = torch.randn(1, 64, 12, 16)
    second = torch.roll(first, shifts=(1, -2), dims=(2, 3))  # second(x) = first(x - (-2, 1))
    cost = correlation(first, second)
    assert cost.shape == (1, 81, 12, 16)
    # Displacement (dx, dy) = (-2, 1) is channel (dy + 4) * 9 + (dx + 4).
    best = cost[0, :, 4:8, 4:12].argmax(0)
    assert bool((best == (1 + 4) * 9 + (-2 + 4)).all())


def test_warping_by_a_constant_flow_shifts_the_image() -> None:
    image = torch.arange(5 * 7, dtype=torch.float32).view(1, 1, 5, 7)
    flow = torch.zeros(1, 2, 5, 7)
    flow[:, 0] = 2.0  # every pixel reads the one two to its right
    out = warp(image, flow)
    assert torch.allclose(out[0, 0, :, :5], image[0, 0, :, 2:])
    assert bool((out[0, 0, :, 5:] == 0).all())  # read from outside the image


def test_forward_backward_consistency_finds_what_both_frames_see() -> None:
    forward = torch.full((1, 2, 6, 6), 1.0)
    backward = torch.full((1, 2, 6, 6), -1.0)
    seen = visible(forward, backward)[0]
    # All but the last row and column, whose pixels move out of the next frame.
    assert bool(seen[:5, :5].all()) and not bool(seen[5].any() or seen[:, 5].any())
    backward[..., 3:] = 3.0  # the right half does not undo the forward flow: occluded
    seen = visible(forward, backward)[0]
    assert bool(seen[:5, :2].all()) and not bool(seen[:, 2:].any())


class _FixedFlow(torch.nn.Module):
    """A level's estimator that adds a known flow (its level's pixels) and records its input."""

    def __init__(self, delta: float, channels: int, seen: list[torch.Tensor]) -> None:
        super().__init__()
        self.delta, self.channels, self.seen = delta, channels, seen

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        self.seen.append(x)
        b, _, h, w = x.shape
        flow = torch.zeros(b, 2, h, w)
        flow[:, 0] = self.delta
        return torch.zeros(b, self.channels, h, w), flow


def test_a_known_shift_is_carried_through_every_level_in_that_levels_pixels(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Coarse to fine, each level's flow is the true motion in its own pixels, so that each
    warp lines the second frame up with the first; the output and the loss read it in the
    input's pixels. (The flows were once scaled by 4 on the way out and again to the input, so
    that a network trained on the loss learned a quarter of the motion and warped short.)"""
    import drivelog.flow as flow_module

    shift = 64  # input pixels: one pixel at the coarsest level (stride 64)
    torch.manual_seed(0)
    first = torch.randint(0, 255, (1, 128, 256, 3), dtype=torch.uint8)
    second = torch.roll(first, shifts=shift, dims=2)  # first(x) = second(x + shift)
    net = FlowNet(ModelConfig(channel_scale=0.125).scaled).eval()
    # Exact pyramids (average pooling is equivariant to a shift its stride divides) and
    # estimators that give the whole shift at the coarsest level and add nothing after.
    monkeypatch.setattr(
        net,
        "_levels",
        lambda image: [
            torch.nn.functional.avg_pool2d(image.permute(0, 3, 1, 2).float(), 2**level)
            for level in range(1, 7)
        ],
    )
    seen: list[torch.Tensor] = []
    channels = net.estimators[-1].out_channels
    net.estimators = torch.nn.ModuleList(
        _FixedFlow(shift / 64 if k == 0 else 0.0, channels, seen) for k in range(5)
    )
    torch.nn.init.zeros_(net.context_flow.weight)
    torch.nn.init.zeros_(net.context_flow.bias)
    warps: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []

    def recorded_warp(image: torch.Tensor, flow: torch.Tensor) -> torch.Tensor:
        out = warp(image, flow)
        warps.append((image, flow, out))
        return out

    monkeypatch.setattr(flow_module, "warp", recorded_warp)
    with torch.no_grad():
        flows = net(first, second)
    assert len(warps) == 4  # levels 5, 4, 3, 2: the coarsest has no flow to warp by yet
    with torch.no_grad():
        predicted = net.predict(first, second)
    for level, flow in zip((2, 2, 3, 4, 5, 6), flows, strict=True):
        assert torch.allclose(flow[:, 0], torch.tensor(shift / 2**level)), level
        assert bool((flow[:, 1] == 0).all())
    pooled = net._levels(first)
    for level, (_, flow, out) in zip((5, 4, 3, 2), warps[:4], strict=True):
        assert torch.allclose(flow[:, 0], torch.tensor(shift / 2**level))
        inside = out.shape[-1] - shift // 2**level  # columns that read inside the frame
        assert torch.allclose(out[..., :inside], pooled[level - 1][..., :inside], atol=1e-3)
    assert torch.allclose(predicted[:, 0], torch.tensor(float(shift)))
    truth = torch.zeros(1, 2, 128, 256)
    truth[:, 0] = shift
    valid = torch.ones(1, 128, 256, dtype=torch.bool)
    assert float(supervised_loss(flows, truth, valid)) < 1e-4
    assert torch.allclose(net.features(first, second)[:, -2], torch.tensor(float(shift)))


def test_the_flow_model_has_pwc_nets_size_and_outputs() -> None:
    net = FlowNet()
    assert sum(p.numel() for p in net.parameters()) == pytest.approx(8.75e6, rel=0.05)
    small = FlowNet(ModelConfig(channel_scale=0.125).scaled)
    frames = torch.randint(0, 255, (2, 36, 64, 3), dtype=torch.uint8)
    flows = small(frames, frames)
    assert [tuple(f.shape[-2:]) for f in flows] == [
        (9, 16),
        (9, 16),
        (5, 8),
        (3, 4),
        (2, 2),
        (1, 1),
    ]
    assert small.features(frames, frames).shape == (2, small.feature_channels, 9, 16)
    assert small.predict(frames, frames).shape == (2, 2, 36, 64)


def _photometric(previous: np.ndarray, current: np.ndarray, flow: np.ndarray, mask: np.ndarray):
    a = torch.from_numpy(previous).permute(2, 0, 1)[None].float()
    b = torch.from_numpy(current).permute(2, 0, 1)[None].float()
    warped = warp(b, torch.from_numpy(np.nan_to_num(flow))[None])
    return float((warped - a).abs().mean(1)[0].numpy()[mask].mean())


def test_the_true_flow_carries_each_pixel_to_where_the_next_frame_shows_it() -> None:
    """At the renderer's own size, while the car moves: warping the next frame back by the
    true flow gives the frame before, on the road, the buildings and the pace car, far better
    than standing still does (what is left is resampling the town's fine texture)."""
    drive = SyntheticDrive(SynthConfig(seed=1, minutes=0.3, camera_size=(320, 180)))
    renderer = CameraRenderer(drive.grid, RIG[0], 320, 180)
    ys, xs = np.mgrid[0:180, 0:320]
    for k, classes in (
        (75, [world.ROAD, world.BUILDING]),
        (125, [world.ROAD, world.BUILDING]),
        (175, [world.VEHICLE]),
    ):
        t0, t1 = float(drive.front_t[k - 1]), float(drive.front_t[k])
        before = drive.render({"front": renderer}, "front", t0)
        after = drive.render({"front": renderer}, "front", t1)
        pose0, pose1 = drive.pose(t0), drive.pose(t1)
        still = renderer.true_flow(before, pose0, pose0, None, None)
        assert np.nanmax(np.abs(still)) == 0.0
        flow = renderer.true_flow(before, pose0, pose1, drive.lead_pose(t0), drive.lead_pose(t1))
        inside = (xs + flow[0] >= 0) & (xs + flow[0] <= 319) & (ys + flow[1] >= 0)
        inside &= ys + flow[1] <= 179
        shown = np.isin(before.segmentation, classes) & inside
        assert shown.sum() > 400, k
        moving = _photometric(before.bgr, after.bgr, np.zeros_like(flow), shown)
        assert _photometric(before.bgr, after.bgr, flow, shown) < 0.5 * moving, k


@pytest.fixture(scope="module")
def flow_data(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A labelled synth drive and a held-out one in another town, ingested; and the first
    drive ingested without its labels (a real log's lot)."""
    root = tmp_path_factory.mktemp("flow")
    out = {}
    for name, seed, labels in (("train", 0, True), ("heldout", 1, True), ("plain", 0, False)):
        cfg = replace(SMALL, seed=seed, minutes=0.2, labels=labels)
        made = run_synth(root / f"{name}.mcap", "mcap", cfg)
        run_ingest([made.log], made.profile, root / name, IngestConfig(workers=1))
        out[name] = root / name
    return out


def test_frame_pairs_are_labelled_only_where_the_dataset_has_true_flow(
    flow_data: dict[str, Path],
) -> None:
    labelled = FramePairs([flow_data["train"]], seed=0)
    plain = FramePairs([flow_data["plain"]], seed=0)
    assert len(labelled.pairs) == len(plain.pairs) > 100
    assert labelled.labelled >= len(labelled.pairs) - 5 and plain.labelled == 0
    sample = labelled.sample(labelled.pairs[10], labelled.readers())
    assert sample["first"].shape == (SMALL.camera_size[1], SMALL.camera_size[0], 3)
    assert sample["flow"].shape == (2, SMALL.camera_size[1], SMALL.camera_size[0])
    assert bool(sample["labelled"]) and sample["valid"].float().mean() > 0.5


def test_pretrain_flow_learns_supervised_and_self_supervised_and_mvf_takes_it(
    flow_data: dict[str, Path], tmp_path: Path
) -> None:
    cfg = PretrainConfig(steps=20, batch_size=4, channel_scale=0.125, lr=3e-4, workers=0)
    weights = tmp_path / "flow.safetensors"
    summary = run_pretrain_flow([flow_data["train"]], weights, cfg, [flow_data["heldout"]], **QUIET)
    losses = summary["losses"]["supervised"]
    assert losses["final"] < losses["first"]
    errors = summary["end_point_error"]
    assert errors["pairs"] > 50 and errors["learned"] < errors["zero"]
    assert is_flow_weights(weights)
    # Without labels the photometric recipe alone trains it.
    unlabelled = run_pretrain_flow(
        [flow_data["plain"]], tmp_path / "plain.safetensors", replace(cfg, steps=4), **QUIET
    )
    assert set(unlabelled["losses"]) == {"photometric"}
    # MVF takes it, frozen beside perception; other widths and models are refused.
    policy = DrivingPolicy(ModelConfig(kind="mvf", channel_scale=0.125))
    assert load_flow(policy, weights) == len(policy.flow_net.state_dict())
    with pytest.raises(DrivelogError, match="with the policy's --channel-scale"):
        load_flow(DrivingPolicy(ModelConfig(kind="mvf", channel_scale=0.25)), weights)
    with pytest.raises(DrivelogError, match="a sv has no flow model"):
        load_flow(DrivingPolicy(ModelConfig(kind="sv", channel_scale=0.125)), weights)
    # Weights from before the flow's scale was mended (no format_version) are refused.
    with safe_open(str(weights), framework="pt") as f:
        old = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 (safe_open has no iterator)
        metadata = {k: v for k, v in (f.metadata() or {}).items() if k != "format_version"}
    save_file(old, str(tmp_path / "old.safetensors"), metadata)
    with pytest.raises(DrivelogError, match="version 1, this drivelog needs 2"):
        load_flow(policy, tmp_path / "old.safetensors")
    with pytest.raises(DrivelogError, match="no true optical flow to score"):
        flow_errors(policy.flow_net, [flow_data["plain"]])


def test_end_point_error_is_zero_for_the_truth_and_the_length_for_zero_flow() -> None:
    truth = np.zeros((2, 4, 4), np.float32)
    truth[0] = 3.0
    truth[1] = 4.0
    valid = np.ones((4, 4), bool)
    assert end_point_error(truth, truth, valid) == 0.0
    assert end_point_error(np.zeros_like(truth), truth, valid) == pytest.approx(5.0)


def test_a_dataset_recording_shows_the_true_flow_beside_dis(
    flow_data: dict[str, Path], tmp_path: Path
) -> None:
    out = run_view(as_path(flow_data["heldout"]), as_path(tmp_path / "flow.rrd"))
    assert {"/flow/true", "/flow/dis", "/cameras/front"} <= entities(Path(str(out)))
    plain = run_view(as_path(flow_data["plain"]), as_path(tmp_path / "plain.rrd"))
    assert not {"/flow/true", "/flow/dis"} & entities(Path(str(plain)))


@pytest.mark.slow
def test_after_the_small_plans_steps_the_learned_flow_is_within_1_5x_of_dis(
    tmp_path: Path,
) -> None:
    """The small plan's data and flow budget (pipelines/plans/small.toml: three 1.5-minute
    drives at 160x90, 300 steps of batch 8 at width 0.25), scored on its held-out town's drive:
    the learned flow's end-point error is no worse than 1.5x DIS's (about 3 minutes)."""
    made = {}
    for name, seed, minutes in (("t0", 0, 1.5), ("t2", 2, 1.5), ("t3", 3, 1.5), ("test", 1, 1.0)):
        cfg = SynthConfig(seed=seed, minutes=minutes, camera_size=(160, 90))
        out = run_synth(tmp_path / f"{name}.mcap", "mcap", replace(cfg, labels=True))
        run_ingest([out.log], out.profile, tmp_path / name, IngestConfig(workers=2))
        made[name] = tmp_path / name
    cfg = PretrainConfig(steps=300, batch_size=8, channel_scale=0.25)
    train = [made["t0"], made["t2"], made["t3"]]
    summary = run_pretrain_flow(train, tmp_path / "f.safetensors", cfg, [made["test"]], **QUIET)
    errors = summary["end_point_error"]
    assert errors["learned"] <= 1.5 * errors["dis"] and errors["learned"] < errors["zero"]
