"""The conditional imitation learning policy of Hawke et al. (2020), Section III-B.

Three conceptual groups (Table 2): **perception** (a ResNet-style encoder shared by the cameras,
and for MVF an optical-flow model, PWC-Net, whose intermediate features it takes: drivelog.flow),
**sensor fusion** (per camera: self-attention in the multi-view models, then conv layers; all
cameras concatenated into a fully-connected layer) and **control** (fully-connected layers, the
route command one-hot fed to every one of them). The output is a local linear motion plan, value
and slope, for speed and for steering, in units standardised by the training set's statistics
(stored in the model, so a checkpoint carries them).

Normalisation is GroupNorm throughout: it does not depend on the batch, so a frozen encoder,
a small batch and a batch split across distributed ranks all compute the same thing.
"""

from __future__ import annotations

import itertools
from dataclasses import asdict, dataclass, replace
from typing import Any

import torch
import torch.nn.functional as F  # noqa: N812 (the PyTorch convention)
from torch import Tensor, nn

from drivelog.config import MODELS
from drivelog.flow import FlowNet

GROUPS = ("perception", "fusion", "control")
SIGNALS = ("speed", "steering")
# Where the parameters of each group live, by attribute name (the keys of `parameter_counts`).
GROUP_MODULES = {
    "perception": ("encoder", "flow_net"),
    "fusion": ("attention", "branches", "fuse"),
    "control": ("control",),
}
RGB_MEAN = (0.485, 0.456, 0.406)
RGB_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class ModelConfig:
    """Architecture; the defaults give Table 2's parameter counts for each model."""

    kind: str = "sv"
    channel_scale: float = 1.0  # channel multiplier (a CPU demo uses less: counts shrink)
    encoder_channels: tuple[int, ...] = (64, 128, 256, 480)
    branch_channels: tuple[int, int] = (256, 128)
    pool: tuple[int, int] = (4, 6)  # the fused grid: fusion's size does not depend on the input
    fused_sv: int = 576
    fused_mv: int = 480
    control_sv: tuple[int, int] = (832, 256)
    control_mv: tuple[int, int] = (704, 128)
    noise_drop: float = 0.5  # the probability that a sample's noise is dropped (input kept)
    noise_scale: float = 1.0  # noise std, in units of the feature's own std

    @property
    def cameras(self) -> tuple[str, ...]:
        return ("front",) if self.kind == "sv" else ("front", "left", "right")

    @property
    def flow(self) -> bool:
        return self.kind == "mvf"

    def scaled(self, channels: int) -> int:
        return max(8, round(channels * self.channel_scale / 8) * 8)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> ModelConfig:
        """The config a file recorded. Raises KeyError("width") for one recorded before the
        channel multiplier was named `channel_scale` (its reader names the file and the fix)."""
        if "width" in values:
            raise KeyError("width")
        fields: dict[str, Any] = {
            k: tuple(v) if isinstance(v, list) else v for k, v in values.items()
        }
        return replace(cls(), **fields)


def group_norm(channels: int) -> nn.GroupNorm:
    return nn.GroupNorm(min(8, channels // 4), channels)


class BasicBlock(nn.Module):
    """ResNet's two 3x3 convolutions with a skip."""

    def __init__(self, cin: int, cout: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.norm1 = group_norm(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.norm2 = group_norm(cout)
        self.skip: nn.Module = nn.Identity()
        if stride != 1 or cin != cout:
            self.skip = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), group_norm(cout))

    def forward(self, x: Tensor) -> Tensor:
        y = F.relu(self.norm1(self.conv1(x)))
        return F.relu(self.norm2(self.conv2(y)) + self.skip(x))


class Encoder(nn.Module):
    """A ResNet-18-style encoder: stride 32, `channels[-1]` features per cell."""

    def __init__(self, in_channels: int, channels: tuple[int, ...]) -> None:
        super().__init__()
        self.stem = nn.Sequential(
            nn.Conv2d(in_channels, channels[0], 7, 2, 3, bias=False),
            group_norm(channels[0]),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(3, 2, 1),
        )
        stages, cin = [], channels[0]
        for i, cout in enumerate(channels):
            stages += [BasicBlock(cin, cout, 1 if i == 0 else 2), BasicBlock(cout, cout, 1)]
            cin = cout
        self.stages = nn.Sequential(*stages)
        self.out_channels = cin
        self.stage_channels = tuple(channels)

    def forward(self, x: Tensor) -> Tensor:
        features: Tensor = self.stages(self.stem(x))
        return features


class SelfAttention(nn.Module):
    """SAGAN self-attention (Zhang et al. 2019): every cell attends to every cell.

    gamma starts at 0, so the block starts as the identity and learns how much to attend.
    """

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.query = nn.Conv2d(channels, max(channels // 8, 1), 1)
        self.key = nn.Conv2d(channels, max(channels // 8, 1), 1)
        self.value = nn.Conv2d(channels, channels, 1)
        self.gamma = nn.Parameter(torch.zeros(1))

    def forward(self, x: Tensor) -> Tensor:
        b, c, h, w = x.shape
        q = self.query(x).flatten(2).transpose(1, 2)  # (b, hw, c/8)
        k = self.key(x).flatten(2)  # (b, c/8, hw)
        attention = torch.softmax(q @ k, dim=-1)  # (b, hw, hw)
        v = self.value(x).flatten(2)  # (b, c, hw)
        out = (v @ attention.transpose(1, 2)).view(b, c, h, w)
        attended: Tensor = x + self.gamma * out
        return attended


def noise_dropout(x: Tensor, p_drop: float, scale: float, training: bool) -> Tensor:
    """The paper's augmentation against causal confusion: x plus Gaussian noise, the noise
    dropped with probability p_drop.

    Per sample, not per element: a sample sees either its true features or wholly corrupted
    ones, so half the time the model can rely on x as it is and the rest of the time it must
    drive from other inputs (per element, nearly every sample would be partly corrupted and
    a true x would never be seen). The noise std is `scale` times the batch's feature std
    (detached), so the corruption is as strong as the signal at any scale of features.
    """
    if not training or p_drop >= 1:
        return x
    keep_noise = (torch.rand(x.shape[0], device=x.device) >= p_drop).to(x.dtype)
    std = x.detach().std() if x.numel() > 1 else x.new_tensor(1.0)
    # Drawn in the tensor's logical order, not its memory's: the same noise for the encoder's
    # channels-last output as for the same features read contiguous from a cache.
    noise = torch.randn(x.shape, dtype=x.dtype, device=x.device) * std * scale
    return x + noise * keep_noise.view(-1, *([1] * (x.dim() - 1)))


class Branch(nn.Module):
    """Sensor fusion for one camera: conv 1x1, conv 3x3, pooled to a fixed grid."""

    def __init__(self, cin: int, channels: tuple[int, int], pool: tuple[int, int]) -> None:
        super().__init__()
        a, b = channels
        self.layers = nn.Sequential(
            nn.Conv2d(cin, a, 1, bias=False),
            group_norm(a),
            nn.ReLU(inplace=True),
            nn.Conv2d(a, b, 3, 1, 1, bias=False),
            group_norm(b),
            nn.ReLU(inplace=True),
            nn.AdaptiveAvgPool2d(pool),
            nn.Flatten(),
        )
        self.out_features = b * pool[0] * pool[1]

    def forward(self, x: Tensor) -> Tensor:
        y: Tensor = self.layers(x)
        return y


class Control(nn.Module):
    """Fully-connected layers, with the command one-hot concatenated to the input of each."""

    def __init__(self, features: int, hidden: tuple[int, int], outputs: int = 4) -> None:
        super().__init__()
        sizes = [features, *hidden]
        self.hidden = nn.ModuleList(nn.Linear(a + 3, b) for a, b in itertools.pairwise(sizes))
        self.out = nn.Linear(sizes[-1] + 3, outputs)

    def forward(self, x: Tensor, command: Tensor) -> Tensor:
        for layer in self.hidden:
            x = F.relu(layer(torch.cat([x, command], dim=1)))
        plan: Tensor = self.out(torch.cat([x, command], dim=1))
        return plan


class DrivingPolicy(nn.Module):
    """SV, MV or MVF. forward(cameras, command, previous) -> plan (B, 2, 2): [signal, (value,
    slope)]
    in standardised units; `denormalise` gives m/s (or the dataset's units) and units per second.
    """

    target_mean: Tensor
    target_std: Tensor
    rgb_mean: Tensor
    rgb_std: Tensor
    attention: nn.ModuleList | None

    def __init__(self, cfg: ModelConfig, stats: dict[str, tuple[float, float]] | None = None):
        super().__init__()
        if cfg.kind not in MODELS:
            raise ValueError(f"model {cfg.kind!r}: choose one of {', '.join(MODELS)}")
        self.cfg = cfg
        widths = tuple(cfg.scaled(c) for c in cfg.encoder_channels)
        self.encoder = Encoder(3, widths)
        c = self.encoder.out_channels
        self.flow_net: FlowNet | None = FlowNet(cfg.scaled) if cfg.flow else None
        multi = len(cfg.cameras) > 1
        self.attention = nn.ModuleList(SelfAttention(c) for _ in cfg.cameras) if multi else None
        a, b = (cfg.scaled(x) for x in cfg.branch_channels)
        flow_c = self.flow_net.feature_channels if self.flow_net is not None else 0
        branches = [
            Branch(c + (flow_c if i == 0 else 0), (a, b), cfg.pool) for i in range(len(cfg.cameras))
        ]
        self.branches = nn.ModuleList(branches)
        fused = cfg.scaled(cfg.fused_mv if multi else cfg.fused_sv)
        self.fuse = nn.Sequential(
            nn.Linear(sum(x.out_features for x in branches), fused), nn.ReLU(inplace=True)
        )
        hidden = cfg.control_mv if multi else cfg.control_sv
        self.control = Control(fused, (cfg.scaled(hidden[0]), cfg.scaled(hidden[1])))
        mean = torch.tensor([stats[s][0] if stats else 0.0 for s in SIGNALS])
        std = torch.tensor([stats[s][1] if stats else 1.0 for s in SIGNALS]).clamp_min(1e-6)
        self.register_buffer("target_mean", mean)
        self.register_buffer("target_std", std)
        self.register_buffer("rgb_mean", torch.tensor(RGB_MEAN).view(1, 3, 1, 1))
        self.register_buffer("rgb_std", torch.tensor(RGB_STD).view(1, 3, 1, 1))

    def group_parameters(self, group: str) -> list[nn.Parameter]:
        params: list[nn.Parameter] = []
        for name in GROUP_MODULES[group]:
            module = getattr(self, name)
            if module is not None:
                params += list(module.parameters())
        return params

    @property
    def device(self) -> torch.device:
        return self.target_mean.device

    def parameter_counts(self) -> dict[str, int]:
        """Parameters per conceptual group (Table 2) and in total."""
        counts = {g: sum(p.numel() for p in self.group_parameters(g)) for g in GROUPS}
        return {**counts, "total": sum(counts.values())}

    def images(self, cameras: Tensor) -> Tensor:
        """(B, C, H, W, 3) uint8 RGB to (B, C, 3, H, W) standardised floats."""
        x = cameras.permute(0, 1, 4, 2, 3).float().div_(255)
        b, c = x.shape[:2]
        x = (x.flatten(0, 1) - self.rgb_mean) / self.rgb_std
        return x.view(b, c, *x.shape[1:])

    def perceive(self, cameras: Tensor) -> Tensor:
        """(B, C, H, W, 3) uint8 RGB to the encoder's features (B, C, channels, h, w): what
        the RGB part of perception hands on, and what `drivelog features` caches."""
        x = self.images(cameras)
        b, c = x.shape[:2]
        features: Tensor = self.encoder(x.flatten(0, 1))
        return features.view(b, c, *features.shape[1:])

    def motion(self, previous: Tensor, front: Tensor, grid: tuple[int, int]) -> Tensor:
        """MVF's motion features from the front frame before and this one ((B, H, W, 3) uint8
        RGB): the flow model's features at a quarter of the image, averaged over the cells of
        the encoder's `grid` (rows, columns); what `drivelog features --flow` caches."""
        assert self.flow_net is not None
        return F.adaptive_avg_pool2d(self.flow_net.features(previous, front), grid)

    def forward(
        self,
        cameras: Tensor | None,
        command: Tensor,
        previous: Tensor | None = None,
        features: Tensor | None = None,
        motion: Tensor | None = None,
    ) -> Tensor:
        """The plan from camera images, or from their cached encoder features (`features`,
        any float dtype: perception is then skipped, everything after it is the same); MVF
        also takes the front frame before, `previous` (B, H, W, 3) uint8 RGB, or the cached
        motion features of the two (`motion`, as `self.motion` gives them)."""
        if features is None:
            if cameras is None:
                raise ValueError("give the cameras or their features")
            features = self.perceive(cameras)
        features = features.float()
        b, c = features.shape[:2]
        if c != len(self.cfg.cameras):
            raise ValueError(f"{self.cfg.kind} takes {len(self.cfg.cameras)} cameras, given {c}")
        parts = []
        for i in range(c):
            f = features[:, i]
            if self.attention is not None:
                f = self.attention[i](f)
            if i > 0:  # the side views: corrupted by noise-dropout against causal confusion
                f = noise_dropout(f, self.cfg.noise_drop, self.cfg.noise_scale, self.training)
            if i == 0 and self.flow_net is not None:
                if motion is not None:
                    g = motion.float()
                elif previous is not None and cameras is not None:
                    g = self.motion(previous, cameras[:, 0], (f.shape[-2], f.shape[-1]))
                else:
                    raise ValueError(
                        "mvf needs the front camera's images, this one and the one before, "
                        "or their cached motion features"
                    )
                g = noise_dropout(g, self.cfg.noise_drop, self.cfg.noise_scale, self.training)
                f = torch.cat([f, g], dim=1)
            parts.append(self.branches[i](f))
        out: Tensor = self.control(self.fuse(torch.cat(parts, dim=1)), command)
        return out.view(b, 2, 2)

    def denormalise(self, plan: Tensor) -> Tensor:
        """A plan in the signals' own units: values as mean + std * y, slopes as std * m."""
        std, mean = self.target_std.view(1, 2), self.target_mean.view(1, 2)
        return torch.stack([plan[..., 0] * std + mean, plan[..., 1] * std], dim=-1)

    def standardise(self, targets: Tensor) -> Tensor:
        """(B, 2, N) targets in the signals' units to the model's standardised units."""
        return (targets - self.target_mean.view(1, 2, 1)) / self.target_std.view(1, 2, 1)


def plan_of(model: nn.Module, batch: dict[str, Tensor], device: torch.device) -> Tensor:
    """A loader batch's plans: from its cached `features` (and MVF's `motion`) where it has
    them, else from its `cameras`; `model` is a DrivingPolicy, or one wrapped in DDP."""
    previous = batch["previous"].to(device, non_blocking=True) if "previous" in batch else None
    command = batch["command"].to(device)
    if "features" in batch:
        features = batch["features"].to(device, non_blocking=True)
        motion = batch["motion"].to(device, non_blocking=True) if "motion" in batch else None
        plan: Tensor = model(None, command, previous, features=features, motion=motion)
    else:
        plan = model(batch["cameras"].to(device, non_blocking=True), command, previous)
    return plan


def motion_plan_loss(plan: Tensor, targets: Tensor, delta: Tensor, gamma: float) -> Tensor:
    """The paper's loss, per signal, averaged over the batch: (2,) for speed and steering.

    sum_n gamma^delta_n (y + m delta_n - a_{t+n})^2, with plan (B, 2, 2) [signal, (y, m)],
    targets (B, 2, N) in the same units as the plan, delta (B, N) in seconds.
    """
    predicted = plan[..., :1] + plan[..., 1:] * delta[:, None, :]
    discount = torch.as_tensor(gamma, dtype=delta.dtype, device=delta.device) ** delta
    return (discount[:, None, :] * (predicted - targets) ** 2).sum(-1).mean(0)
