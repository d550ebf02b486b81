"""Open loop against closed loop (pipelines/open_closed.py): the rank correlation by hand."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from pipelines.open_closed import across, main, open_closed, plot, report


def _open(mae: float) -> dict[str, Any]:
    return {"combined": {"mae": mae, "balanced_mae": mae}}


def _closed(distance: float, interventions: int, turns: tuple[int, int] = (0, 4)) -> dict[str, Any]:
    value = distance / interventions if interventions else None
    taken, n = turns
    rate = taken / n if n else None
    return {
        "distance_m": {"manoeuvres": distance},
        "m_per_intervention": {"manoeuvres": {"value": value, "low": 1.0, "high": None}},
        "success": {
            "left": {"rate": rate, "n": n},
            "right": {"rate": None, "n": 0},
        },
    }


def test_runs_ranked_by_open_loop_as_by_driving_correlate_at_minus_one(tmp_path: Path) -> None:
    """Lower error, farther per intervention and more turns taken, for every pair of runs."""
    open_loop = {"a": _open(0.1), "b": _open(0.2), "c": _open(0.3), "constant": _open(0.8)}
    closed = {
        "a": _closed(1000, 2, (4, 4)),
        "b": _closed(1000, 5, (2, 4)),
        "c": _closed(1000, 10, (1, 4)),
        "constant": _closed(300, 20, (0, 4)),
    }
    result = open_closed(open_loop, closed)
    assert result["spearman"]["m_per_intervention"]["rho"] == pytest.approx(-1.0)
    assert result["spearman"]["turn_success"]["rho"] == pytest.approx(-1.0)
    assert result["spearman"]["m_per_intervention"]["n"] == 4
    lines = "\n".join(report(result, "open_closed.png"))
    assert "against m/int (manoeuvres): rho = -1.00" in lines and "| constant | 0.8000 |" in lines
    plot(result, tmp_path / "open_closed.png")
    assert (tmp_path / "open_closed.png").stat().st_size > 1000


def test_a_run_without_intervention_counts_its_distance_and_too_few_runs_say_so() -> None:
    result = open_closed(
        {"a": _open(0.1), "b": _open(0.2), "undriven": _open(0.3)},
        {"a": _closed(1500, 0), "b": _closed(800, 4, (0, 0))},
    )
    assert set(result["runs"]) == {"a", "b"}  # a run not driven is left out
    assert result["runs"]["a"]["m_per_intervention"] == 1500.0  # a lower bound, as elsewhere
    assert result["runs"]["b"]["turn_success"] is None  # it reached no turn
    assert result["spearman"]["m_per_intervention"] == {"rho": None, "p": None, "n": 2}
    assert "cannot be computed (2 runs with both)" in "\n".join(report(result, "x.png"))


def test_runs_that_all_drive_alike_have_no_rank_correlation() -> None:
    open_loop = {name: _open(mae) for name, mae in (("a", 0.1), ("b", 0.2), ("c", 0.3))}
    closed = {name: _closed(1000, 5) for name in open_loop}
    assert open_closed(open_loop, closed)["spearman"]["m_per_intervention"]["rho"] is None


def test_across_plans_every_model_run_counts_once_and_the_constant_not_at_all(
    tmp_path: Path,
) -> None:
    def plan(maes: list[float], closed: list[dict[str, Any]]) -> dict[str, Any]:
        names = [f"SV-seed{k}" for k in range(len(maes))]
        open_loop = {n: _open(m) for n, m in zip(names, maes, strict=True)}
        return open_closed(
            {**open_loop, "constant": _open(0.8)},
            {**dict(zip(names, closed, strict=True)), "constant": _closed(300, 20, (0, 4))},
        )

    # Within each plan the ranks agree; across the two, the lower errors drive farther too.
    first = plan([0.30, 0.28], [_closed(1000, 10, (1, 4)), _closed(1000, 8, (2, 4))])
    second = plan([0.20, 0.22], [_closed(1000, 2, (4, 4)), _closed(1000, 4, (3, 4))])
    result = across({"one": first, "two": second})
    assert sorted(result["runs"]) == [
        "one/SV-seed0",
        "one/SV-seed1",
        "two/SV-seed0",
        "two/SV-seed1",
    ]
    assert result["spearman"]["m_per_intervention"]["rho"] == pytest.approx(-1.0)
    assert result["spearman"]["m_per_intervention"]["n"] == 4

    for name, made in (("one", first), ("two", second)):
        (tmp_path / name).mkdir()
        (tmp_path / name / "open_closed.json").write_text(json.dumps(made))
    prefix = tmp_path / "study"
    assert main([str(tmp_path / "one"), str(tmp_path / "two"), "--to", str(prefix)]) == 0
    assert json.loads(prefix.with_suffix(".json").read_text()) == result
    assert prefix.with_suffix(".png").stat().st_size > 1000
    # Again over its own files; never over a user's, nor from a folder that is no experiment.
    assert main([str(tmp_path / "one"), "--to", str(prefix)]) == 0
    (tmp_path / "mine.json").write_text("{}")
    assert main([str(tmp_path / "one"), "--to", str(tmp_path / "mine")]) == 1
    assert (tmp_path / "mine.json").read_text() == "{}"
    assert main([str(tmp_path), "--to", str(tmp_path / "other")]) == 1
    assert not (tmp_path / "other.json").exists()
    # Test splits balanced otherwise weigh their balanced MAE otherwise: not pooled.
    for name, within in (("one", "all"), ("two", "command")):
        (tmp_path / name / "data" / "test").mkdir(parents=True)
        record = {"config": {"steering_bins": 10, "speed_bins": 5, "within": within}}
        (tmp_path / name / "data" / "test" / "balance.json").write_text(json.dumps(record))
    assert main([str(tmp_path / "one"), str(tmp_path / "two"), "--to", str(tmp_path / "b")]) == 1
    assert not (tmp_path / "b.json").exists()
