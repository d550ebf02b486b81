"""Balancing: the paper's equal count-x-width bins and weights, as properties and by hand."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivelog import open_dataset
from drivelog.balance import (
    BalanceError,
    balance_weights,
    balance_within,
    check_equal_products,
    distinct_count,
    equal_product_bins,
    product_deviation,
)
from pipelines.balance import run_balance
from pipelines.config import BalanceConfig
from pipelines.ingest import IngestConfig, run_ingest
from pipelines.synth import SynthOutputs

finite = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False, width=64)
speeds = st.floats(0.0, 30.0, allow_nan=False, allow_infinity=False, width=64)


@st.composite
def tables(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray, int, int]:
    """Random and adversarial tables: heavy ties, spikes, constants, tiny sizes."""
    n = draw(st.integers(1, 400))
    kind = draw(st.sampled_from(["random", "spike", "few-values", "constant", "clipped"]))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    if kind == "random":
        steering = rng.normal(0, draw(st.floats(0.001, 1.0)), n)
    elif kind == "spike":  # most frames exactly straight
        steering = np.where(rng.random(n) < 0.7, 0.0, rng.uniform(-1, 1, n))
    elif kind == "few-values":
        steering = rng.choice(draw(st.lists(finite, min_size=1, max_size=4)), n)
    elif kind == "constant":
        steering = np.full(n, draw(finite))
    else:  # many frames at full lock
        steering = np.clip(rng.normal(0, 0.8, n), -0.5, 0.5)
    speed = np.where(rng.random(n) < draw(st.floats(0, 0.9)), 0.0, rng.uniform(0, 20, n))
    return steering, speed, draw(st.integers(1, 12)), draw(st.integers(1, 6))


@settings(max_examples=300, deadline=None)
@given(tables())
def test_weights_keep_the_papers_properties(table: tuple[np.ndarray, np.ndarray, int, int]) -> None:
    steering, speed, k, k2 = table
    result = balance_weights(steering, speed, k, k2)
    w = result.weights
    n = len(steering)
    assert np.isfinite(w).all() and (w > 0).all()
    assert w.sum() == pytest.approx(n, rel=1e-9)
    outer = result.steering
    assert check_equal_products(outer)
    assert np.bincount(result.steering_bin, minlength=outer.k).tolist() == outer.counts.tolist()
    totals = np.bincount(result.steering_bin, weights=w, minlength=outer.k)
    span = outer.edges[-1] - outer.edges[0]
    if span > 0:  # each bin's total is proportional to its width: total / width = N / range
        np.testing.assert_allclose(totals / outer.widths, n / span, rtol=1e-9)
    for j, inner in enumerate(result.speed):
        rows = result.steering_bin == j
        assert check_equal_products(inner)
        assert (
            np.bincount(result.speed_bin[rows], minlength=inner.k).tolist() == inner.counts.tolist()
        )
        inner_totals = np.bincount(result.speed_bin[rows], weights=w[rows], minlength=inner.k)
        assert inner_totals.sum() == pytest.approx(totals[j], rel=1e-9)  # the bin keeps its total
        inner_span = inner.edges[-1] - inner.edges[0]
        if inner_span > 0:
            np.testing.assert_allclose(
                inner_totals / inner.widths, totals[j] / inner_span, rtol=1e-9
            )


@settings(max_examples=200, deadline=None)
@given(st.lists(finite, min_size=2, max_size=300, unique=True), st.integers(2, 10))
def test_untied_data_gets_k_bins_within_the_tolerance(values: list[float], k: int) -> None:
    v = np.sort(np.asarray(values))
    bins = equal_product_bins(v, k)
    assert bins.k == min(k, distinct_count(v))
    assert (bins.counts > 0).all() and (bins.widths > 0).all()
    assert check_equal_products(bins)


def test_many_samples_per_bin_give_products_equal_within_two_percent() -> None:
    rng = np.random.default_rng(3)
    spike = np.where(rng.random(50_000) < 0.6, 0.0, rng.normal(0, 0.3, 50_000))
    quantised = np.round(rng.normal(0, 0.2, 50_000), 3)  # like CAN steering: many ties
    for values in (rng.normal(0, 0.1, 50_000), rng.exponential(1.0, 50_000), spike, quantised):
        bins = equal_product_bins(np.sort(values), 10)
        assert bins.counts.min() >= 100
        assert product_deviation(bins) < 0.02


def test_a_hand_worked_example() -> None:
    # Steering 0, 1, 2, 3, 4, 10 in k = 2 bins: with the edge e in (3, 4] the first bin holds
    # four values and the second two, so 4 e = 2 (10 - e): e = 10/3 and both products are 40/3.
    # w_1 = (10/3) / 4 * 6 / 10 = 1/2 and w_2 = (20/3) / 2 * 6 / 10 = 2: totals 2 and 4, in the
    # ratio of the widths, summing to N = 6.
    # Speed inside bin 1: 0, 0, 0, 8 in k2 = 2 bins: 3 f = 1 (8 - f), f = 2; with W = 4,
    # w'_1 = 2 / 3 * 4 / 8 = 1/3 and w'_2 = 6 / 1 * 4 / 8 = 3; times w_1: 1/6 and 3/2.
    # Inside bin 2: 0 and 8, edge 4, w' = 4 / 1 * 2 / 8 = 1 each; times w_2: 2.
    steering = np.array([0.0, 1.0, 2.0, 3.0, 4.0, 10.0])
    speed = np.array([0.0, 0.0, 0.0, 8.0, 0.0, 8.0])
    result = balance_weights(steering, speed, steering_bins=2, speed_bins=2)
    np.testing.assert_allclose(result.steering.edges, [0.0, 10 / 3, 10.0])
    assert result.steering.product == pytest.approx(40 / 3)
    np.testing.assert_allclose(result.speed[0].edges, [0.0, 2.0, 8.0])
    np.testing.assert_allclose(result.speed[1].edges, [0.0, 4.0, 8.0])
    np.testing.assert_allclose(result.weights, [1 / 6, 1 / 6, 1 / 6, 3 / 2, 2.0, 2.0])


def test_a_spike_of_exact_zeros_is_split_between_bins() -> None:
    rng = np.random.default_rng(1)
    steering = np.where(rng.random(10_000) < 0.6, 0.0, rng.normal(0, 0.3, 10_000))
    result = balance_weights(steering, np.ones(10_000), steering_bins=8)
    assert product_deviation(result.steering) < 0.02
    assert result.steering.below.sum() > 0  # some zeros below an edge at 0, the rest above
    zero_bins = set(result.steering_bin[steering == 0].tolist())
    assert len(zero_bins) == 2


def test_a_constant_signal_gets_one_bin_and_equal_weights() -> None:
    result = balance_weights(np.zeros(50), np.full(50, 3.0), 10, 5)
    assert result.steering.k == 1 and result.speed[0].k == 1
    np.testing.assert_allclose(result.weights, 1.0)


def test_fewer_frames_than_bins_gives_one_frame_per_bin() -> None:
    result = balance_weights(np.array([0.1, 0.5, 0.2]), np.array([1.0, 2.0, 3.0]), 10, 5)
    assert result.steering.k == 3
    assert result.weights.sum() == pytest.approx(3.0)


def test_nan_is_an_error_naming_how_many_rows() -> None:
    steering = np.array([0.0, np.nan, 0.3, np.nan])
    with pytest.raises(BalanceError, match="steering is NaN or infinite in 2 of 4 rows"):
        balance_weights(steering, np.ones(4))


@pytest.fixture(scope="module")
def dataset(synth_logs: dict[str, SynthOutputs], tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("balance") / "ds"
    run_ingest([synth_logs["mcap"].log], synth_logs["mcap"].profile, out, IngestConfig(workers=1))
    run_balance(out)
    return out


def test_the_weighted_steering_histogram_of_a_synth_dataset_is_flat(dataset: Path) -> None:
    frames = open_dataset(dataset).frames()
    table = pd.read_parquet(dataset / "balance.parquet")
    record = json.loads((dataset / "balance.json").read_text())
    edges = np.asarray(record["steering_bins"]["edges"])
    k = len(edges) - 1
    # Bins as the stage assigned them (CAN steering is quantised: tied frames at an edge split).
    weighted = np.bincount(table["steering_bin"], weights=table["weight"], minlength=k)
    density = weighted / np.diff(edges)
    # Flat: the weighted density is the same N / range in every bin, to rounding.
    np.testing.assert_allclose(density, len(frames) / (edges[-1] - edges[0]), rtol=1e-9)
    unweighted = np.bincount(table["steering_bin"], minlength=k) / np.diff(edges)
    assert unweighted.max() / unweighted.min() > 3


def test_the_stage_writes_table_report_and_record(dataset: Path) -> None:
    frames = open_dataset(dataset).frames()
    assert frames["weight"].sum() == pytest.approx(len(frames))
    record = json.loads((dataset / "balance.json").read_text())
    assert record["steering_bins"]["within_tolerance"]
    assert 1 <= record["effective_sample_size"] <= len(frames)
    for name in ("steering", "speed_kmh", "hour_utc", "throttle"):
        assert sum(record["distributions"][name]["before"]) == len(frames)
    png = (dataset / "balance.png").read_bytes()
    assert png.startswith(b"\x89PNG")
    import pyarrow.parquet as pq

    arrow = pq.read_table(dataset / "balance.parquet").to_pandas()
    assert arrow["weight"].sum() == pytest.approx(len(frames))


def test_a_rerun_with_the_same_config_skips_the_work(dataset: Path) -> None:
    before = (dataset / "balance.json").read_text()
    run_balance(dataset)
    assert (dataset / "balance.json").read_text() == before
    record = run_balance(dataset, BalanceConfig(steering_bins=4, speed_bins=2))
    assert len(record["steering_bins"]["counts"]) == 4
    run_balance(dataset)


def test_weights_go_stale_when_the_dataset_is_ingested_again(
    synth_logs: dict[str, SynthOutputs], tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    out = tmp_path / "ds"
    run_ingest([synth_logs["mcap"].log], synth_logs["mcap"].profile, out, IngestConfig(workers=1))
    run_balance(out)
    assert "weight" in open_dataset(out).frames()
    profile = tmp_path / "p.toml"
    text = synth_logs["mcap"].profile.read_text().replace("max_gap_s = 1.0", "max_gap_s = 2.0")
    profile.write_text(
        text.replace('dbc = "drivelog-synth.dbc"', f'dbc = "{synth_logs["mcap"].dbc}"')
    )
    run_ingest([synth_logs["mcap"].log], profile, out, IngestConfig(workers=1))
    frames = open_dataset(out).frames()
    assert "weight" not in frames
    assert any(
        "balance.parquet was made from an earlier ingest" in r.message for r in caplog.records
    )


def test_the_cli_balances_and_rejects_zero_bins(
    dataset: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from cli.main import main

    assert main(["balance", str(dataset), "--bins", "6", "--speed-bins", "3"]) == 0
    assert "effective sample size" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["balance", str(dataset), "--bins", "0"])
    assert main(["balance", str(dataset.parent / "missing")]) == 1
    assert "not a drivelog dataset" in capsys.readouterr().err
    main(["balance", str(dataset)])


def test_weights_for_any_table(dataset: Path) -> None:
    frames = open_dataset(dataset).frames()
    again = balance_weights(frames["steering"], frames["speed"]).weights
    np.testing.assert_allclose(again, frames["weight"].to_numpy())
    assert isinstance(frames, pd.DataFrame)


def test_the_report_shows_route_commands_when_they_are_annotated(dataset: Path) -> None:
    from pipelines.routes import run_routes

    run_routes(dataset)
    (dataset / "balance.json").unlink()
    record = run_balance(dataset)
    commands = record["distributions"]["command"]
    assert sum(commands["before"]) == record["frames"]
    assert sum(commands["after"]) == pytest.approx(record["frames"])


def test_values_a_rounding_error_apart_are_one_value() -> None:
    # Found by hypothesis: no edge fits between two floats one unit in the last place apart.
    v = np.array([-1.0, -0.9999999999999999])
    assert distinct_count(v) == 1
    bins = equal_product_bins(v, 2)
    assert bins.k == 1 and (bins.widths > 0).all() and bins.counts.tolist() == [2]
    assert distinct_count(np.array([0.0, 1e-12, 1.0])) == 2  # a billionth of the range
    assert distinct_count(np.array([0.0, 1e-300])) == 2  # tiny values are still distinct
    assert distinct_count(np.array([0.0, 5e-324])) == 1  # but not the smallest subnormal


def test_balancing_within_commands_weighs_a_turns_approach_against_the_turn_not_the_road() -> None:
    """A left turn's frames: half its approach (the command on, the wheel still straight), half
    its arc. Balanced with all straight driving, the approach falls in the densest bins and all
    but vanishes; balanced among the left command's own frames it keeps a real share. Each
    command keeps its frame count and, inside it, the paper's equal count x width bins."""
    rng = np.random.default_rng(0)
    straight = rng.normal(0.0, 0.02, 4000)
    approach = rng.normal(0.0, 0.01, 200)
    arc = rng.uniform(0.05, 0.5, 200)
    steering = np.concatenate([straight, approach, arc])
    speed = rng.uniform(3.0, 10.0, steering.size)
    commands = np.repeat([0, 1, 1], [4000, 200, 200])
    everything = balance_weights(steering, speed).weights
    weights, parts = balance_within(commands, steering, speed)
    left = slice(4000, None)
    assert weights[:4000].sum() == pytest.approx(4000) and weights[left].sum() == pytest.approx(400)
    for part in parts.values():
        assert check_equal_products(part.steering)
    approach_share = {
        "all": everything[4000:4200].sum() / everything[left].sum(),
        "command": weights[4000:4200].sum() / weights[left].sum(),
    }
    assert approach_share["all"] < 0.05 < 0.1 < approach_share["command"], approach_share
    with pytest.raises(BalanceError, match="2 group labels but 3 rows"):
        balance_within(np.array([0, 1]), np.zeros(3), np.zeros(3))


def test_the_stage_balances_within_commands_once_routes_are_annotated(
    dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import shutil

    from cli.main import main
    from pipelines.routes import run_routes

    plain = tmp_path / "plain"
    shutil.copytree(dataset, plain)
    for name in ("routes.json", "routes.parquet"):
        (plain / name).unlink(missing_ok=True)
    assert main(["balance", str(plain), "--within", "command"]) == 1
    assert "needs the route commands: run drivelog annotate-routes" in capsys.readouterr().err
    run_routes(plain)
    record = run_balance(plain, BalanceConfig(within="command"))
    frames = open_dataset(plain).frames()
    names = ("straight", "left", "right")
    assert set(record["commands"]) == {names[c] for c in frames["command"].unique()}
    for name in record["commands"]:
        rows = frames["command"] == names.index(name)
        assert record["commands"][name]["frames"] == int(rows.sum())
        assert frames.loc[rows, "weight"].sum() == pytest.approx(rows.sum())
    assert main(["balance", str(plain), "--within", "command"]) == 0
    assert "frames of command left weighted into" in capsys.readouterr().out


def test_extreme_weights_are_warned_of_with_the_bins_that_make_them(
    dataset: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """On the real highway segment one frame held 18.6 % of the weight (an effective sample
    size of 14 of 1,199) without a word (issue 36, item 4)."""
    import shutil

    copy = tmp_path / "ds"
    shutil.copytree(dataset, copy)
    (copy / "balance.json").unlink()  # else the default is already done, and skipped
    caplog.set_level(logging.WARNING)
    for cfg in (BalanceConfig(), BalanceConfig(steering_bins=10, speed_bins=10)):
        caplog.clear()
        record = run_balance(copy, cfg)
        frames, ess = record["frames"], record["effective_sample_size"]
        share = record["largest_weight_share"]
        weights = pd.read_parquet(copy / "balance.parquet")["weight"]
        assert share == pytest.approx(weights.max() / weights.sum())
        extreme = ess < 0.1 * frames or share > 0.05
        assert ("extreme weights" in caplog.text) == extreme, (ess, share, frames)
        if extreme:
            assert f"an effective sample size of {ess:.0f} of {frames} frames" in caplog.text
            assert f"one frame holds {100 * share:.1f} % of the weight" in caplog.text
    assert "extreme weights" in caplog.text  # ten speed bins per steering bin: some of one frame
    caplog.clear()
    record = run_balance(copy, BalanceConfig(steering_bins=2, speed_bins=1))
    assert record["effective_sample_size"] > 0.5 * record["frames"]
    assert "extreme weights" not in caplog.text
