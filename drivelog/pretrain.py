"""Perception pretraining (Section III-B1): the policy's encoder in an encoder-decoder.

The paper pretrains on large vision datasets, which cannot be downloaded here; instead the encoder
learns from the logs' own images by reconstructing them (RGB). The decoder upsamples the
deepest features stage by stage back to the input's resolution. Only the encoder's weights are
kept: they are what `drivelog train --perception-weights` loads.
"""

from __future__ import annotations

import itertools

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
    """The policy's encoder (the same shape as `DrivingPolicy.encoder`) and an RGB decoder."""

    rgb_mean: Tensor
    rgb_std: Tensor

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.encoder = Encoder(3, tuple(cfg.scaled(c) for c in cfg.encoder_channels))
        self.rgb = Decoder(self.encoder.stage_channels, 3)
        self.register_buffer("rgb_mean", torch.tensor(RGB_MEAN).view(1, 3, 1, 1))
        self.register_buffer("rgb_std", torch.tensor(RGB_STD).view(1, 3, 1, 1))

    def forward(self, images: Tensor) -> tuple[Tensor, Tensor]:
        """(B, H, W, 3) uint8 RGB -> (reconstruction in [0, 1], the target in [0, 1])."""
        target = images.permute(0, 3, 1, 2).float().div_(255)
        x = (target - self.rgb_mean) / self.rgb_std
        out = torch.sigmoid(self.rgb(self.encoder(x), tuple(target.shape[-2:])))
        return out, target


def reconstruction_loss(out: Tensor, target: Tensor) -> Tensor:
    """L1 between the reconstruction and the image, both in [0, 1]."""
    return (out - target).abs().mean()
