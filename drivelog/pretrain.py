"""Perception pretraining (Section III-B1): the policy's encoder in an encoder-decoder.

The paper pretrains on large vision datasets, which cannot be downloaded here; instead the encoder
learns from the logs' own images by reconstructing them (RGB), and by predicting depth and
segmentation where a dataset holds them (`drivelog synth --labels`). The decoder upsamples the
deepest features stage by stage back to the input's resolution. Only the encoder's weights are
kept: they are what `drivelog train --perception-weights` loads.
"""

from __future__ import annotations

import itertools

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812 (the PyTorch convention)
from torch import Tensor, nn

from drivelog.model import RGB_MEAN, RGB_STD, Encoder, ModelConfig, group_norm


class Decoder(nn.Module):
    """Deep to shallow: upsample x2 and conv, stage by stage, then a 1x1 head.

    No skip connections: with them, an RGB reconstruction can bypass the deep features, which
    are the ones the policy uses; without them the deepest features must hold the image.
    """

    def __init__(self, stage_channels: tuple[int, ...], outputs: int) -> None:
        super().__init__()
        deep_to_shallow = list(reversed(stage_channels))
        self.ups = nn.Sequential(
            *(
                nn.Sequential(
                    nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False),
                    nn.Conv2d(a, b, 3, 1, 1, bias=False),
                    group_norm(b),
                    nn.ReLU(inplace=True),
                )
                for a, b in itertools.pairwise(deep_to_shallow)
            )
        )
        self.head = nn.Conv2d(deep_to_shallow[-1], outputs, 1)

    def forward(self, features: Tensor, size: tuple[int, int]) -> Tensor:
        x = self.head(self.ups(features))
        return F.interpolate(x, size=size, mode="bilinear", align_corners=False)


class Autoencoder(nn.Module):
    """The policy's encoder (the same shape as `DrivingPolicy.encoder`) and a decoder whose
    heads predict RGB, and depth and segmentation classes where the data has them."""

    rgb_mean: Tensor
    rgb_std: Tensor

    def __init__(self, cfg: ModelConfig, depth: bool = False, classes: int = 0) -> None:
        super().__init__()
        self.encoder = Encoder(3, tuple(cfg.scaled(c) for c in cfg.encoder_channels))
        self.depth, self.classes = depth, classes
        self.decoder = Decoder(self.encoder.stage_channels, 3 + int(depth) + classes)
        self.register_buffer("rgb_mean", torch.tensor(RGB_MEAN).view(1, 3, 1, 1))
        self.register_buffer("rgb_std", torch.tensor(RGB_STD).view(1, 3, 1, 1))

    def forward(self, images: Tensor) -> dict[str, Tensor]:
        """(B, H, W, 3) uint8 RGB -> {"rgb": (B, 3, H, W) in [0, 1], "depth": (B, H, W)
        log-depth, "segmentation": (B, K, H, W) logits} (the heads the model has)."""
        rgb = images.permute(0, 3, 1, 2).float().div_(255)
        x = (rgb - self.rgb_mean) / self.rgb_std
        out = self.decoder(self.encoder(x), tuple(rgb.shape[-2:]))
        heads = {"rgb": torch.sigmoid(out[:, :3])}
        if self.depth:
            heads["depth"] = out[:, 3]
        if self.classes:
            heads["segmentation"] = out[:, 3 + int(self.depth) :]
        return heads


#: The heads' losses, in the order a summary and the progress line give them.
HEADS = ("rgb", "depth", "segmentation")
#: Depth targets are log(1 + metres), scaled so that the far limit of a 16-bit PNG is 1.
DEPTH_SCALE = float(np.log1p(65.535))


def pretrain_losses(heads: dict[str, Tensor], batch: dict[str, Tensor]) -> dict[str, Tensor]:
    """Per head: L1 on RGB in [0, 1]; L1 on scaled log-depth over the pixels that have depth;
    cross-entropy on the classes over the pixels that have one (-1: none)."""
    target = batch["image"].permute(0, 3, 1, 2).float().div_(255)
    losses = {"rgb": (heads["rgb"] - target).abs().mean()}
    if "depth" in heads:
        has = batch["has_depth"]
        if bool(has.any()):
            depth = torch.log1p(batch["depth"][has]) / DEPTH_SCALE
            losses["depth"] = (heads["depth"][has] - depth).abs().mean()
    if "segmentation" in heads:
        classes = batch["segmentation"]
        if bool((classes >= 0).any()):
            losses["segmentation"] = F.cross_entropy(
                heads["segmentation"], classes, ignore_index=-1
            )
    return losses
