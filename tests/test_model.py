"""The policy (Section III-B), its loss, the noise-dropout augmentation and Table 2's counts."""

from __future__ import annotations

import json
import math

import pytest
import torch

from cli.main import main
from drivelog.model import (
    GROUPS,
    MODELS,
    DrivingPolicy,
    ModelConfig,
    SelfAttention,
    motion_plan_loss,
    noise_dropout,
)

# Table 2 of the paper: trainable parameters per conceptual group.
TABLE_2 = {
    "sv": {"perception": 10.4e6, "fusion": 2.2e6, "control": 705e3},
    "mv": {"perception": 10.4e6, "fusion": 6.5e6, "control": 442e3},
    "mvf": {"perception": 19.1e6, "fusion": 6.5e6, "control": 442e3},
}


@pytest.mark.parametrize("kind", MODELS)
def test_parameter_counts_are_within_ten_percent_of_table_2(kind: str) -> None:
    counts = DrivingPolicy(ModelConfig(kind=kind)).parameter_counts()
    for group in GROUPS:
        assert counts[group] == pytest.approx(TABLE_2[kind][group], rel=0.10), group
    assert counts["total"] == sum(counts[g] for g in GROUPS)


def test_dry_run_prints_the_counts_as_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["train", "--model", "mv", "--dry-run", "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed == DrivingPolicy(ModelConfig(kind="mv")).parameter_counts()
    assert set(printed) == {"perception", "fusion", "control", "total"}


def test_loss_on_a_hand_computed_example() -> None:
    # One sample, N = 3, delta = 0, 0.5, 1 s; gamma = 0.5.
    # speed: y = 1, m = 2 -> predictions 1, 2, 3 against 1, 1, 1 -> errors 0, 1, 2
    #   loss = 0.5^0 * 0 + 0.5^0.5 * 1 + 0.5^1 * 4 = 0.70711 + 2 = 2.70711
    # steering: y = 0, m = -1 -> 0, -0.5, -1 against 0, 0, 0 -> 0 + 0.70711 * 0.25 + 0.5 * 1
    plan = torch.tensor([[[1.0, 2.0], [0.0, -1.0]]])
    targets = torch.tensor([[[1.0, 1.0, 1.0], [0.0, 0.0, 0.0]]])
    delta = torch.tensor([[0.0, 0.5, 1.0]])
    loss = motion_plan_loss(plan, targets, delta, gamma=0.5)
    assert loss[0].item() == pytest.approx(math.sqrt(0.5) + 2.0, abs=1e-6)
    assert loss[1].item() == pytest.approx(math.sqrt(0.5) * 0.25 + 0.5, abs=1e-6)
    # The batch mean: a second sample with zero error halves it.
    two = motion_plan_loss(
        torch.cat([plan, torch.tensor([[[1.0, 0.0], [0.0, 0.0]]])]),
        torch.cat([targets, targets]),
        torch.cat([delta, delta]),
        gamma=0.5,
    )
    assert torch.allclose(two, loss / 2)


def test_a_perfect_plan_has_zero_loss() -> None:
    delta = torch.linspace(0, 1, 15).repeat(4, 1)
    plan = torch.randn(4, 2, 2)
    targets = plan[..., :1] + plan[..., 1:] * delta[:, None, :]
    assert motion_plan_loss(plan, targets, delta, 0.8).abs().max() < 1e-10


def test_noise_dropout_keeps_half_the_samples_and_changes_the_rest() -> None:
    torch.manual_seed(0)
    x = torch.randn(4000, 8, 3, 3)
    y = noise_dropout(x, 0.5, 1.0, training=True)
    untouched = (y == x).flatten(1).all(1)
    changed = (y != x).flatten(1).all(1)
    assert bool((untouched | changed).all())  # per sample: wholly clean or wholly noised
    share = untouched.float().mean().item()
    # Binomial(4000, 0.5): std 0.0079; 4 std either side.
    assert abs(share - 0.5) < 0.032
    noise = (y - x)[changed]
    assert noise.std().item() == pytest.approx(x.std().item(), rel=0.05)
    assert torch.equal(noise_dropout(x, 0.5, 1.0, training=False), x)


def test_side_views_are_corrupted_in_training_only() -> None:
    torch.manual_seed(1)
    policy = DrivingPolicy(ModelConfig(kind="mv", channel_scale=0.125))
    cameras = torch.randint(0, 255, (64, 3, 64, 96, 3), dtype=torch.uint8)
    command = torch.eye(3)[torch.randint(0, 3, (64,))]
    policy.eval()
    a, b = policy(cameras, command), policy(cameras, command)
    assert torch.equal(a, b)
    policy.train()
    c = policy(cameras, command)
    differs = (c - a).abs().flatten(1).amax(1) > 1e-6
    # Each side view keeps its true features with p = 0.5: both clean in a quarter of samples.
    assert 0.5 < differs.float().mean().item() < 0.95


@pytest.mark.parametrize("kind", MODELS)
def test_the_command_reaches_every_stage(kind: str) -> None:
    torch.manual_seed(2)
    policy = DrivingPolicy(ModelConfig(kind=kind, channel_scale=0.125)).eval()
    cams = len(policy.cfg.cameras)
    cameras = torch.randint(0, 255, (2, cams, 64, 96, 3), dtype=torch.uint8)
    previous = torch.randint(0, 255, (2, 64, 96, 3), dtype=torch.uint8) if kind == "mvf" else None
    out = {k: policy(cameras, torch.eye(3)[[k, k]], previous) for k in range(3)}
    assert not torch.allclose(out[0], out[1]) and not torch.allclose(out[1], out[2])
    # Every layer of the control head takes the command: zero the command's columns of any one
    # of them and the output moves.
    for layer in [*policy.control.hidden, policy.control.out]:
        saved = layer.weight.data.clone()
        before = policy(cameras, torch.eye(3)[[1, 1]], previous)
        layer.weight.data[:, -3:] = 0
        after = policy(cameras, torch.eye(3)[[1, 1]], previous)
        layer.weight.data = saved
        assert not torch.allclose(before, after)


def test_self_attention_starts_as_identity_and_sees_the_whole_image() -> None:
    torch.manual_seed(3)
    attention = SelfAttention(16)
    x = torch.randn(1, 16, 4, 6)
    assert torch.equal(attention(x), x)
    attention.gamma.data.fill_(1.0)
    y = attention(x)
    x2 = x.clone()
    x2[0, :, 3, 5] += 1.0  # a far corner
    assert not torch.allclose(attention(x2)[0, :, 0, 0], y[0, :, 0, 0])


def test_outputs_come_back_in_the_signals_units() -> None:
    policy = DrivingPolicy(
        ModelConfig(channel_scale=0.125), {"speed": (5.0, 2.0), "steering": (0.1, 0.5)}
    )
    plan = torch.tensor([[[1.0, 1.0], [-2.0, 4.0]]])
    out = policy.denormalise(plan)
    assert torch.allclose(out, torch.tensor([[[7.0, 2.0], [-0.9, 2.0]]]))
    targets = torch.tensor([[[7.0, 5.0], [-0.9, 0.1]]])
    assert torch.allclose(policy.standardise(targets), torch.tensor([[[1.0, 0.0], [-2.0, 0.0]]]))


def test_the_wrong_camera_count_is_refused() -> None:
    policy = DrivingPolicy(ModelConfig(kind="mv", channel_scale=0.125))
    with pytest.raises(ValueError, match="3 cameras"):
        policy(torch.zeros(1, 1, 64, 64, 3, dtype=torch.uint8), torch.eye(3)[:1])
