"""The optical-flow model whose intermediate features MVF takes (Sun et al. 2018, PWC-Net).

PWC-Net's three ideas, at its published sizes (width 1: about 9 M parameters, so MVF's
perception group stays within 10 % of Table 2's 19.1 M): a six-level feature **pyramid** of
each frame; at every level from the coarsest, the second frame's features **warped** by the
flow so far, a **cost volume** of their correlation with the first frame's within 4 pixels
(81 channels), and a DenseNet-style estimator that refines the flow; a dilated **context**
network on the finest estimate (level 2, a quarter of the image). Flow is in pixels of the
input, from the first frame to the second, on the first frame's grid (so `previous(x) ~
current(x + flow(x))`, OpenCV's convention).

`drivelog pretrain --flow` trains it from the logs: supervised by the true flow where the
dataset carries it (`drivelog synth --labels`), self-supervised elsewhere (the unsupervised
recipe of Meister et al. 2018: a census photometric loss on the pixels that forward-backward
consistency finds visible, and edge-aware smoothness), so real logs without labels teach it too.
"""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812 (the PyTorch convention)
from numpy.typing import NDArray
from torch import Tensor, nn

PYRAMID = (16, 32, 64, 96, 128, 196)  # channels of levels 1..6 (level l: stride 2^l)
ESTIMATOR = (128, 128, 96, 64, 32)  # the dense estimator's convolutions
CONTEXT = ((128, 1), (128, 2), (128, 4), (96, 8), (64, 16), (32, 1))  # (channels, dilation)
SEARCH = 4  # the cost volume's range in pixels: (2 * 4 + 1)^2 = 81 channels
FINEST = 2  # the level the flow is estimated down to (a quarter of the input)
#: Supervised loss weights, the finest level first (PWC-Net's, relative to the finest).
LEVEL_WEIGHTS = (1.0, 0.5, 0.25, 0.125, 0.0625)
#: The weights' version in `drivelog pretrain --flow`'s metadata. 2: every level's flow in its
#: own level's pixels; version 1 (none stored) scaled its flows by 4 twice on the way out, so
#: that its warps undershot the motion fourfold.
WEIGHTS_VERSION = 2
RGB_MEAN = (0.485, 0.456, 0.406)
RGB_STD = (0.229, 0.224, 0.225)


def _conv(cin: int, cout: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride, dilation, dilation), nn.LeakyReLU(0.1, inplace=True)
    )


def correlation(first: Tensor, second: Tensor, search: int = SEARCH) -> Tensor:
    """The cost volume: per pixel, the channel-mean product of `first` with `second` shifted
    by every displacement within `search` pixels, (B, (2s+1)^2, H, W), rows of dy outermost."""
    h, w = first.shape[-2:]
    padded = F.pad(second, (search, search, search, search))
    costs = [
        (first * padded[..., dy : dy + h, dx : dx + w]).mean(1)
        for dy in range(2 * search + 1)
        for dx in range(2 * search + 1)
    ]
    return F.leaky_relu(torch.stack(costs, 1), 0.1)


def warp(image: Tensor, flow: Tensor) -> Tensor:
    """`image` (B, C, H, W) sampled at x + flow(x) (bilinear; zero outside the image)."""
    h, w = image.shape[-2:]
    ys, xs = torch.meshgrid(
        torch.arange(h, device=flow.device, dtype=flow.dtype),
        torch.arange(w, device=flow.device, dtype=flow.dtype),
        indexing="ij",
    )
    x = (xs + flow[:, 0]) * (2 / max(w - 1, 1)) - 1
    y = (ys + flow[:, 1]) * (2 / max(h - 1, 1)) - 1
    grid = torch.stack([x, y], dim=-1)
    return F.grid_sample(image, grid, mode="bilinear", padding_mode="zeros", align_corners=True)


def resize_flow(flow: Tensor, height: int, width: int) -> Tensor:
    """Flow resampled bilinearly to (height, width), its vectors scaled to the new pixels."""
    h, w = flow.shape[-2:]
    out = F.interpolate(flow, size=(height, width), mode="bilinear", align_corners=False)
    scale = torch.tensor([width / w, height / h], dtype=flow.dtype, device=flow.device)
    return out * scale.view(1, 2, 1, 1)


class Estimator(nn.Module):
    """One level's flow estimator: dense convolutions (each sees all earlier outputs)."""

    def __init__(self, cin: int, channels: tuple[int, ...]) -> None:
        super().__init__()
        self.convs = nn.ModuleList()
        for c in channels:
            self.convs.append(_conv(cin, c))
            cin += c
        self.flow = nn.Conv2d(cin, 2, 3, 1, 1)
        self.out_channels = cin

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        for conv in self.convs:
            x = torch.cat([conv(x), x], dim=1)
        return x, self.flow(x)


class FlowNet(nn.Module):
    """PWC-Net. forward(first, second) -> flows, finest first: [(B, 2, H/4, W/4) refined by
    the context network, then the estimates of levels 2..6], each in pixels of its own level.

    `features` gives what MVF takes: the context network's last hidden features and the
    refined flow, (B, `feature_channels`, H/4, W/4).
    """

    rgb_mean: Tensor
    rgb_std: Tensor

    def __init__(self, size: Callable[[int], int] = int) -> None:
        """size: a layer's channels from its published count (ModelConfig.scaled)."""
        super().__init__()
        pyramid, cin = [], 3
        for c in PYRAMID:
            pyramid.append(nn.Sequential(_conv(cin, size(c), 2), _conv(size(c), size(c))))
            cin = size(c)
        self.pyramid = nn.ModuleList(pyramid)
        cost = (2 * SEARCH + 1) ** 2
        estimators = []
        for level in range(len(PYRAMID), FINEST - 1, -1):
            top = level == len(PYRAMID)
            cin = cost + (0 if top else size(PYRAMID[level - 1]) + 2)
            estimators.append(Estimator(cin, tuple(size(c) for c in ESTIMATOR)))
        self.estimators = nn.ModuleList(estimators)  # coarsest first
        context, cin = [], estimators[-1].out_channels + 2
        for c, dilation in CONTEXT:
            context.append(_conv(cin, size(c), dilation=dilation))
            cin = size(c)
        self.context = nn.Sequential(*context)
        self.context_flow = nn.Conv2d(cin, 2, 3, 1, 1)
        self.feature_channels = cin + 2
        self.register_buffer("rgb_mean", torch.tensor(RGB_MEAN).view(1, 3, 1, 1))
        self.register_buffer("rgb_std", torch.tensor(RGB_STD).view(1, 3, 1, 1))

    def _levels(self, image: Tensor) -> list[Tensor]:
        x = (image.permute(0, 3, 1, 2).float().div(255) - self.rgb_mean) / self.rgb_std
        levels = []
        for stage in self.pyramid:
            x = stage(x)
            levels.append(x)
        return levels

    def _run(self, first: Tensor, second: Tensor) -> tuple[list[Tensor], Tensor]:
        """(B, H, W, 3) uint8 RGB frames -> (flows finest first, the context's features)."""
        one, two = self._levels(first), self._levels(second)
        flows: list[Tensor] = []
        flow: Tensor | None = None
        features = one[0]
        for estimator, level in zip(
            self.estimators, range(len(PYRAMID), FINEST - 1, -1), strict=True
        ):
            f1, f2 = one[level - 1], two[level - 1]
            if flow is None:
                x = correlation(f1, f2)
            else:
                flow = resize_flow(flow, f1.shape[-2], f1.shape[-1])
                x = torch.cat([correlation(f1, warp(f2, flow)), f1, flow], dim=1)
            features, delta = estimator(x)
            flow = delta if flow is None else flow + delta
            flows.insert(0, flow)
        assert flow is not None
        hidden = self.context(torch.cat([features, flow], dim=1))
        # Every level's flow stays in its own level's pixels, the units its warp reads them in;
        # resize_flow scales a flow to the input's pixels where a loss or a caller needs them.
        return [flow + self.context_flow(hidden), *flows], hidden

    def forward(self, first: Tensor, second: Tensor) -> list[Tensor]:
        flows, _ = self._run(first, second)
        return flows

    def features(self, first: Tensor, second: Tensor) -> Tensor:
        """MVF's motion features: the context network's last hidden layer beside the refined
        flow (in pixels of the input), at a quarter of the input's size."""
        flows, hidden = self._run(first, second)
        return torch.cat([hidden, flows[0] * 2**FINEST], dim=1)

    def predict(self, first: Tensor, second: Tensor) -> Tensor:
        """The refined flow at the input's size, (B, 2, H, W) pixels."""
        return resize_flow(self(first, second)[0], first.shape[1], first.shape[2])


def supervised_loss(flows: list[Tensor], truth: Tensor, valid: Tensor) -> Tensor:
    """Multi-scale end-point error against the true flow (B, 2, H, W) where `valid` (B, H, W):
    each level's estimate bilinearly resized to the input, weighted by LEVEL_WEIGHTS."""
    h, w = truth.shape[-2:]
    mask = valid.float()
    total = truth.new_zeros(())
    for weight, flow in zip(LEVEL_WEIGHTS, [flows[0], *flows[2:]], strict=False):
        epe = (resize_flow(flow, h, w) - truth).norm(dim=1)
        total = total + weight * (epe * mask).sum() / mask.sum().clamp_min(1)
    return total


def _census(image: Tensor, radius: int = 3) -> Tensor:
    """The soft ternary census transform of (B, 3, H, W) in [0, 1]: (B, (2r+1)^2, H, W)."""
    gray = (image * torch.tensor([0.299, 0.587, 0.114], device=image.device).view(1, 3, 1, 1)).sum(
        1, keepdim=True
    )
    k = 2 * radius + 1
    patches = F.unfold(F.pad(gray, [radius] * 4, mode="replicate"), k)
    patches = patches.view(gray.shape[0], k * k, *gray.shape[-2:])
    diff = patches - gray
    return diff / torch.sqrt(0.81 + diff**2)


def _census_distance(a: Tensor, b: Tensor) -> Tensor:
    d = (a - b) ** 2
    return (d / (0.1 + d)).sum(1)


def _smoothness(flow: Tensor, image: Tensor, edge: float = 150.0) -> Tensor:
    """First-order smoothness, weaker across image edges."""
    dx_f = (flow[..., :, 1:] - flow[..., :, :-1]).abs().sum(1)
    dy_f = (flow[..., 1:, :] - flow[..., :-1, :]).abs().sum(1)
    dx_i = (image[..., :, 1:] - image[..., :, :-1]).abs().mean(1)
    dy_i = (image[..., 1:, :] - image[..., :-1, :]).abs().mean(1)
    return (dx_f * torch.exp(-edge * dx_i)).mean() + (dy_f * torch.exp(-edge * dy_i)).mean()


def visible(forward: Tensor, backward: Tensor) -> Tensor:
    """Forward-backward consistency (UnFlow): where the backward flow, sampled at each pixel's
    forward target, undoes the forward flow, the pixel is taken as visible in both frames."""
    back = warp(backward, forward)
    mismatch = (forward + back).pow(2).sum(1)
    bound = 0.01 * (forward.pow(2).sum(1) + back.pow(2).sum(1)) + 0.5
    return mismatch < bound


def unsupervised_loss(
    model: nn.Module, first: Tensor, second: Tensor, smoothness: float = 3.0
) -> Tensor:
    """The photometric recipe on uint8 (B, H, W, 3) frames: census distance between the first
    frame and the second warped by the flow, over the pixels both frames see, plus edge-aware
    smoothness; in both directions."""
    h, w = first.shape[1:3]
    forward = resize_flow(model(first, second)[0], h, w)
    backward = resize_flow(model(second, first)[0], h, w)
    images = [x.permute(0, 3, 1, 2).float().div(255) for x in (first, second)]
    total = forward.new_zeros(())
    for flow, other_flow, a, b in (
        (forward, backward, images[0], images[1]),
        (backward, forward, images[1], images[0]),
    ):
        mask = visible(flow, other_flow).float().detach()
        photometric = _census_distance(_census(a), _census(warp(b, flow)))
        total = total + (photometric * mask).sum() / mask.sum().clamp_min(1)
        total = total + smoothness * _smoothness(flow, a)
    return total


def end_point_error(
    flow: NDArray[np.float32], truth: NDArray[np.float32], valid: NDArray[np.bool_]
) -> float:
    """Mean end-point error (pixels) over the valid pixels of (2, H, W) flows."""
    return float(np.linalg.norm(flow - truth, axis=0)[valid].mean())


def dis_flow(previous: NDArray[np.uint8], current: NDArray[np.uint8]) -> NDArray[np.float32]:
    """OpenCV's DIS flow (2, H, W) pixels from one RGB frame to the next, at its fast preset
    (what MVF was fed before it had a flow model): the classical baseline that the learned
    model's end-point error is set beside."""
    dis = cv2.DISOpticalFlow.create(cv2.DISOPTICAL_FLOW_PRESET_FAST)
    a, b = (cv2.cvtColor(x, cv2.COLOR_RGB2GRAY) for x in (previous, current))
    flow = dis.calc(a, b, None)  # type: ignore[call-overload]
    return np.ascontiguousarray(flow.transpose(2, 0, 1), dtype=np.float32)


def flow_colours(flow: NDArray[np.float32], max_px: float | None = None) -> NDArray[np.uint8]:
    """(2, H, W) flow as an RGB picture (H, W, 3): hue the direction, saturation the length
    (Middlebury's convention), lengths over `max_px` (default: the 99th percentile) saturated."""
    u, v = flow[0], flow[1]
    length = np.hypot(u, v)
    limit = max_px if max_px is not None else float(np.percentile(length, 99)) or 1.0
    hsv = np.zeros((*u.shape, 3), dtype=np.uint8)
    hsv[..., 0] = ((np.arctan2(-v, -u) / np.pi + 1) * 90).astype(np.uint8)
    hsv[..., 1] = np.clip(length / limit * 255, 0, 255).astype(np.uint8)
    hsv[..., 2] = 255
    return np.asarray(cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB), dtype=np.uint8)
