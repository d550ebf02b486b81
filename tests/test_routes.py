"""Route commands from the trajectory: known turns give known commands."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from drivelog import open_dataset
from drivelog.routes import (
    LEFT,
    RIGHT,
    RouteConfig,
    RouteError,
    commands_for,
    detect_turns,
    heading_from_positions,
    heading_from_yaw,
)
from drivelog.synth.truth import score_routes
from pipelines.ingest import IngestConfig, run_ingest
from pipelines.routes import run_routes
from pipelines.synth import SynthOutputs
from tests.conftest import REPO

CFG = RouteConfig()


def path(*pieces: tuple[str, float, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A path sampled every 0.5 m from pieces: ("line", length, 0) or ("arc", radius, degrees)."""
    x, y, heading = [0.0], [0.0], 0.0
    for kind, a, b in pieces:
        if kind == "line":
            steps = [(heading, 0.5)] * int(a / 0.5)
        else:
            n = int(abs(np.radians(b)) * a / 0.5)
            steps = [
                (heading + np.radians(b) * (k + 0.5) / n, abs(np.radians(b)) * a / n)
                for k in range(n)
            ]
            heading += np.radians(b)
        for h, ds in steps:
            x.append(x[-1] + ds * np.cos(h))
            y.append(y[-1] + ds * np.sin(h))
    xs, ys = np.array(x), np.array(y)
    s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(xs), np.diff(ys)))])
    return s, xs, ys


def test_a_left_and_a_right_junction_turn_are_found_with_their_extent() -> None:
    s, x, y = path(
        ("line", 80, 0), ("arc", 10, 90), ("line", 80, 0), ("arc", 7, -90), ("line", 80, 0)
    )
    turns = detect_turns(heading_from_positions(s, x, y, CFG), CFG)
    assert [t.command for t in turns] == [LEFT, RIGHT]
    assert turns[0].angle_deg == pytest.approx(90, abs=3)
    assert turns[1].angle_deg == pytest.approx(-90, abs=3)
    left_arc = (80.0, 80 + 10 * np.pi / 2)
    assert turns[0].s_start == pytest.approx(left_arc[0], abs=4)
    assert turns[0].s_end == pytest.approx(left_arc[1], abs=4)


def test_gentle_curves_and_lane_changes_are_not_turns() -> None:
    # A 12-degree bend over 60 m, back again; then a lane change (3.5 m sideways over 50 m).
    s, x, y = path(
        ("line", 50, 0),
        ("arc", 150, 12),
        ("arc", 150, -12),
        ("line", 50, 0),
        ("arc", 90, 4.5),
        ("line", 30, 0),
        ("arc", 90, -4.5),
        ("line", 50, 0),
    )
    assert detect_turns(heading_from_positions(s, x, y, CFG), CFG) == []


def test_heading_holds_through_standstill() -> None:
    s, x, y = path(("line", 60, 0), ("arc", 10, 90), ("line", 60, 0))
    stop = np.searchsorted(s, 30.0)
    # Two hundred fixes while stopped at 30 m, scattered by 2 m of GNSS noise.
    rng = np.random.default_rng(0)
    s2 = np.concatenate([s[:stop], np.full(200, s[stop]), s[stop:]])
    x2 = np.concatenate([x[:stop], x[stop] + rng.normal(0, 2, 200), x[stop:]])
    y2 = np.concatenate([y[:stop], y[stop] + rng.normal(0, 2, 200), y[stop:]])
    profile = heading_from_positions(s2, x2, y2, CFG)
    turns = detect_turns(profile, CFG)
    assert [t.command for t in turns] == [LEFT]
    assert np.degrees(np.abs(profile.heading[20:40])).max() < 5


def test_an_outlier_fix_50_m_off_is_rejected() -> None:
    s, x, y = path(("line", 200, 0))
    y = y.copy()
    y[200] += 50.0
    profile = heading_from_positions(s, x, y, CFG)
    assert profile.rejected_fixes == 1
    assert detect_turns(profile, CFG) == []


def test_a_gnss_dropout_inside_a_turn_still_gives_the_turn() -> None:
    s, x, y = path(("line", 80, 0), ("arc", 10, -90), ("line", 80, 0))
    x, y = x.copy(), y.copy()
    inside = (s > 60) & (s < 120)  # 60 m without fixes, covering the whole arc
    x[inside] = y[inside] = np.nan
    profile = heading_from_positions(s, x, y, CFG)
    assert profile.bridged.any()
    turns = detect_turns(profile, CFG)
    assert [t.command for t in turns] == [RIGHT]
    assert turns[0].angle_deg == pytest.approx(-90, abs=5)


def test_dead_reckoning_headings_with_standstill() -> None:
    s = np.concatenate([np.linspace(0, 50, 100), np.full(50, 50.0), np.linspace(50, 120, 140)])
    yaw = np.where(s < 60, 0.0, np.minimum((s - 60) / 15, 1) * np.pi / 2)
    turns = detect_turns(heading_from_yaw(s, yaw, CFG), CFG)
    assert [t.command for t in turns] == [LEFT]


def test_a_command_starts_the_lookahead_before_the_turn_and_ends_with_it() -> None:
    s, x, y = path(("line", 80, 0), ("arc", 10, 90), ("line", 80, 0))
    turns = detect_turns(heading_from_positions(s, x, y, CFG), CFG)
    command, manoeuvre = commands_for(s, turns, CFG, first_id=3)
    inside = (s >= turns[0].s_start - CFG.lookahead_m) & (s <= turns[0].s_end)
    assert (command[inside] == LEFT).all() and (command[~inside] == 0).all()
    assert set(manoeuvre[inside]) == {3} and set(manoeuvre[~inside]) == {-1}


def test_too_few_fixes_is_a_route_error() -> None:
    with pytest.raises(RouteError, match="fewer than three position fixes"):
        heading_from_positions(np.arange(5.0), np.full(5, np.nan), np.full(5, np.nan), CFG)


@pytest.fixture(scope="module")
def dataset(synth_logs: dict[str, SynthOutputs], tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("routes") / "ds"
    run_ingest([synth_logs["mcap"].log], synth_logs["mcap"].profile, out, IngestConfig(workers=1))
    return out


def test_the_stage_annotates_every_frame_of_a_synth_drive(
    dataset: Path, synth_logs: dict[str, SynthOutputs]
) -> None:
    record = run_routes(dataset)
    frames = open_dataset(dataset).frames()
    assert {"command", "manoeuvre"} <= set(frames.columns)
    assert frames["command"].notna().all()
    truth = json.loads(synth_logs["mcap"].truth.read_text())
    score = score_routes(frames, record["events"], truth)
    assert score.recall == 1.0 and score.precision == 1.0 and score.wrong_direction == 0
    assert score.frame_agreement >= 0.95
    assert record["config"]["source"] == "gnss"


def test_dead_reckoning_and_a_rerun(dataset: Path) -> None:
    gnss = run_routes(dataset)
    again = run_routes(dataset)
    assert again == gnss
    reckoned = run_routes(dataset, "dead-reckoning")
    assert reckoned["config"]["source"] == "dead-reckoning"
    assert [e["direction"] for e in reckoned["events"]] == [e["direction"] for e in gnss["events"]]


def test_odometry_on_a_gnss_dataset_fails_naming_the_columns(dataset: Path) -> None:
    with pytest.raises(
        RouteError, match="--source odometry needs the columns x, y; the dataset has"
    ):
        run_routes(dataset, "odometry")


def test_the_cli_prints_the_turns(dataset: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from cli.main import main

    assert main(["annotate-routes", str(dataset)]) == 0
    assert "right turns (gnss)" in capsys.readouterr().out


@pytest.mark.shared_data
def test_the_rav4_highway_segment_has_no_turn(rav4_log: tuple[Path, Path], tmp_path: Path) -> None:
    log, profile = rav4_log
    run_ingest([log], profile, tmp_path / "ds", IngestConfig(workers=1))
    record = run_routes(tmp_path / "ds", "gnss")
    assert record["events"] == []
    frames = open_dataset(tmp_path / "ds").frames()
    assert (frames["command"] == 0).all() and (frames["manoeuvre"] == -1).all()


def _bench_routes() -> object:
    if str(REPO / "benchmarks") not in sys.path:  # its `table`, as when run as a script
        sys.path.insert(0, str(REPO / "benchmarks"))
    spec = importlib.util.spec_from_file_location(
        "bench_routes", REPO / "benchmarks" / "bench_routes.py"
    )
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
@pytest.mark.parametrize(
    "variant", ["gnss", "gnss-noise-3m", "gnss-outage-and-outliers", "dead-reckoning"]
)
def test_twenty_minutes_of_synth_drive_against_truth(
    variant: str, tmp_path_factory: pytest.TempPathFactory
) -> None:
    bench = _bench_routes()
    root = tmp_path_factory.getbasetemp() / "routes-20min"
    root.mkdir(exist_ok=True)
    score = bench.evaluate(5, 20.0, variant, root)  # type: ignore[attr-defined]
    print(variant, score.line())
    assert bench.passes(score), score.line()  # type: ignore[attr-defined]


def test_a_gnss_dropout_on_a_straight_road_is_no_turn() -> None:
    s, x, y = path(("line", 200, 0), ("arc", 150, 8), ("line", 100, 0))
    x, y = x.copy(), y.copy()
    gone = (s > 120) & (s < 190)
    x[gone] = y[gone] = np.nan
    assert detect_turns(heading_from_positions(s, x, y, CFG), CFG) == []


def test_dead_reckoning_sharpens_noisy_gnss_and_a_wrong_one_is_refused() -> None:
    s, x, y = path(("line", 100, 0), ("arc", 8, -90), ("line", 100, 0))
    true_heading = np.unwrap(np.arctan2(np.gradient(y), np.gradient(x)))
    rng = np.random.default_rng(4)
    noisy_x, noisy_y = x + rng.normal(0, 3, len(x)), y + rng.normal(0, 3, len(y))
    fused = heading_from_positions(s, noisy_x, noisy_y, CFG, yaw=true_heading + 0.3)
    assert fused.fused
    (turn,) = detect_turns(fused, CFG)
    arc = (100.0, 100 + 8 * np.pi / 2)
    assert turn.command == RIGHT
    assert turn.s_start == pytest.approx(arc[0], abs=2) and turn.s_end <= arc[1] + 1
    wrong = heading_from_positions(s, noisy_x, noisy_y, CFG, yaw=-5 * true_heading)
    assert not wrong.fused
    assert [t.command for t in detect_turns(wrong, CFG)] == [RIGHT]


def test_two_left_turns_inside_one_long_dropout_are_two_lefts() -> None:
    s, x, y = path(
        ("line", 80, 0), ("arc", 10, 90), ("line", 25, 0), ("arc", 10, 90), ("line", 80, 0)
    )
    heading = np.unwrap(np.arctan2(np.gradient(y), np.gradient(x)))
    x, y = x.copy(), y.copy()
    gone = (s > 70) & (s < 150)  # both turns, and the stretch between, without fixes
    x[gone] = y[gone] = np.nan
    profile = heading_from_positions(s, x, y, CFG, yaw=heading)
    assert [t.command for t in detect_turns(profile, CFG)] == [LEFT, LEFT]
