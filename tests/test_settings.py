"""Settings from tables and from the command line, in one way (drivelog.settings)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from cli.main import build_parser
from drivelog.config import ExportConfig, LeRobotConfig, RouteConfig, SynthConfig, TrainConfig
from drivelog.errors import DrivelogError
from drivelog.settings import COUNT, SEED, Range, build, number
from pipelines.config import BalanceConfig, DemoConfig, PretrainConfig
from pipelines.experiment_plan import load_plan
from pipelines.ingest import IngestConfig


@dataclass(frozen=True)
class Inner:
    seeds: tuple[int, ...] = number((1, 2), SEED)
    name: str | None = None


@dataclass(frozen=True)
class Outer:
    steps: int = number(10, COUNT)
    rate: float = number(0.5, Range(0, 100))
    on: bool = False
    inner: Inner = field(default_factory=Inner)
    extra: Inner | None = None


def test_a_table_becomes_its_dataclass_with_nested_tables() -> None:
    made = build(Outer, {"steps": 3, "rate": 2, "inner": {"seeds": [4]}, "extra": {}}, "", "f")
    assert made == Outer(steps=3, rate=2.0, inner=Inner(seeds=(4,)), extra=Inner())
    assert isinstance(made.rate, float)
    assert build(Outer, {}, "", "f") == Outer()


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ({"stpes": 1}, "f: unknown key 'stpes'; allowed: steps, rate, on, inner, extra"),
        ({"inner": {"seed": 1}}, r"f: \[inner\] unknown key 'seed'; allowed: seeds, name"),
        ({"inner": 3}, r"f: \[inner\] must be a table"),
        ({"steps": 1.5}, "f: steps must be a whole number, got 1.5"),
        ({"steps": True}, "f: steps must be a whole number, got True"),
        ({"steps": 0}, "f: steps must be from 1 to 1,000,000,000, got 0"),
        ({"rate": "fast"}, "f: rate must be a number, got 'fast'"),
        ({"rate": float("nan")}, "f: rate must be a finite number, got nan"),
        ({"on": 1}, "f: on must be true or false, got 1"),
        ({"inner": {"seeds": [1, "2"]}}, r"f: inner.seeds must be a list of whole numbers"),
        ({"inner": {"seeds": 1}}, r"f: inner.seeds must be a list of whole numbers, got 1"),
        ({"extra": {"name": ""}}, "f: extra.name must be a non-empty string, got ''"),
    ],
)
def test_a_bad_key_is_one_error_naming_it(table: dict, message: str) -> None:
    with pytest.raises(DrivelogError, match=f"^{message}"):
        build(Outer, table, "", "f")


# What each command line sets of its stage's settings; the rest keep their defaults. An option
# renamed without its field (or the reverse) would silently fall back to a default: this fails.
FROM_COMMAND_LINE = {
    ("train", "S", "--out", "R"): (
        TrainConfig,
        {"momentum", "weight_decay", "loss_weights", "epoch_size"},
    ),
    ("export", "D", "--out", "S"): (ExportConfig, {"rows_per_group"}),
    ("export", "D", "--out", "S", "--format", "lerobot"): (LeRobotConfig, set()),
    ("pretrain", "D", "--out", "W"): (PretrainConfig, set()),
    ("ingest", "L", "--profile", "P", "--out", "D"): (IngestConfig, {"unit_s"}),
    ("annotate-routes", "D"): (
        RouteConfig,
        {f.name for f in dataclasses.fields(RouteConfig)} - {"lookahead_m", "turn_angle_deg"},
    ),
    ("balance", "D"): (BalanceConfig, set()),
    ("demo",): (DemoConfig, {"channel_scale", "camera_size"}),
    ("synth", "o.mcap"): (
        SynthConfig,
        {f.name for f in dataclasses.fields(SynthConfig)}
        - {
            "minutes",
            "seed",
            "labels",
            "camera_size",
            "parked_cars_per_km",
            "turn_share",
        },
    ),
}


@pytest.mark.parametrize("argv", list(FROM_COMMAND_LINE), ids=lambda a: a[0])
def test_each_command_line_sets_exactly_its_options(argv: tuple[str, ...]) -> None:
    cls, defaults_only = FROM_COMMAND_LINE[argv]
    args = build_parser().parse_args(argv)
    names = {f.name for f in dataclasses.fields(cls)}
    dests = {"horizon_s": "horizon", "steering_bins": "bins", "lookahead_m": "lookahead"}
    dests |= {"turn_angle_deg": "turn_angle", "takeover_window_s": "takeover_window"}
    set_by_line = {n for n in names if hasattr(args, dests.get(n, n))}
    assert names - set_by_line == defaults_only


def test_a_command_line_value_reaches_the_stage(monkeypatch: pytest.MonkeyPatch) -> None:
    import pipelines.train

    seen = {}

    def fake_train(shards: Path, out: Path, cfg: TrainConfig, **_: object) -> dict:
        seen["cfg"] = cfg
        return {"status": "stopped", "steps_done": 0}

    monkeypatch.setattr(pipelines.train, "run_train", fake_train)
    args = build_parser().parse_args(
        ["train", "S", "--out", "R", "--steps", "7", "--e2e", "--data-fraction", "0.5"]
    )
    assert args.run(args) == 0
    assert seen["cfg"] == TrainConfig(steps=7, e2e=True, data_fraction=0.5)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("color = 1\n[data.synth]\n", "unknown key 'color'; allowed: data, routes, balance"),
        ("[training]\nstep = 3\n[data.synth]\n", r"\[training\] unknown key 'step'"),
        (
            "[training]\nwidth = 1\n[data.synth]\n",
            r"\[training\] 'width' is named 'channel_scale' now",
        ),
        ("[training]\nsteps = '3'\n[data.synth]\n", "training.steps must be a whole number"),
        (
            "[training]\nchannel_scale = 0\n[data.synth]\n",
            "training.channel_scale must be above 0 and at most 8, got 0.0",
        ),
        ("[data.synth]\nminute = 1\n", r"\[data.synth\] unknown key 'minute'"),
        ("[data.synth]\ncamera_size = [160]\n", "camera_size must be 2 whole numbers, got"),
        ("[trend]\nseeds = []\n[data.synth]\n", r"\[trend\] seeds is empty"),
        ("[data]\ntrain = ['a']\n", r"\[data\] needs train and test datasets"),
    ],
)
def test_a_bad_plan_is_one_error_naming_the_key(tmp_path: Path, text: str, message: str) -> None:
    plan = tmp_path / "plan.toml"
    plan.write_text(text)
    with pytest.raises(DrivelogError, match=message):
        load_plan(plan)
