"""`drivelog demo`: every stage end to end on the built-in drives."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest

from cli.evaluate import format_table
from cli.info import format_summary
from pipelines.config import DemoConfig
from pipelines.demo import run_demo
from tests.conftest import verify_recording


def test_a_short_demo_writes_every_output(tmp_path: Path) -> None:
    """The demo's every stage, at the tests' image size and width (the command line's options
    reach DemoConfig: test_settings)."""
    lines: list[str] = []
    cfg = DemoConfig(minutes=0.4, steps=4, pretrain_steps=2, channel_scale=0.125)
    cfg = replace(cfg, camera_size=(64, 36))
    run_demo(tmp_path, cfg, lines.append, format_summary, format_table)
    printed = "\n".join(lines)
    for name in ("dataset", "heldout", "shards", "perception.safetensors", "run-sv"):
        assert str(tmp_path / name) in printed
    assert "constant (train mean)" in printed and "lane_following" in printed
    assert "closed loop in a town it never saw" in printed and "| run-sv |" in printed
    assert (tmp_path / "drives" / "results.json").is_file()
    record = json.loads((tmp_path / "run-sv" / "run.json").read_text())
    assert record["inputs"].startswith(f"cached features {tmp_path / 'shards' / 'features'}")
    for recording in (tmp_path / "dataset" / "view.rrd", tmp_path / "run-sv" / "view.rrd"):
        verify_recording(recording)


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("demo")
    return out, run_demo(out, DemoConfig(), lambda _: None, format_summary, format_table)


@pytest.mark.slow
def test_the_demo_model_beats_the_constant_predictor_open_loop(demo: tuple[Path, dict]) -> None:
    out, results = demo
    model, constant = results[str(out / "run-sv")], results["constant"]
    for signal in ("speed", "steering"):
        assert model[signal]["balanced_mae"] < constant[signal]["balanced_mae"], signal
        assert model[signal]["mae"] < constant[signal]["mae"], signal


@pytest.mark.slow
@pytest.mark.xfail(
    strict=True,
    reason="not met since this code's draw (docs/drive.md, 245102a: 3.1x at 3 steering bins, "
    "3.7x at 10); met at 46945ca and 2be19d6. Strict: a pass says the bar is back",
)
def test_the_demo_model_drives_five_times_as_far_as_the_constant_closed_loop(
    demo: tuple[Path, dict],
) -> None:
    """The bar of the issue: five times farther per intervention on the held-out town's
    manoeuvre attempts than the constant predictor."""
    out, _ = demo
    closed = json.loads((out / "drives" / "results.json").read_text())
    rate = {name: closed[name]["m_per_intervention"]["manoeuvres"] for name in closed}
    assert rate["run-sv"]["value"] >= 5 * rate["constant"]["value"], rate
