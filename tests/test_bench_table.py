"""The benchmarks' table (benchmarks/table.py): what `make bench` writes into docs/benchmarks.md."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent.parent / "benchmarks"))
from table import BENCHMARKS, report_figure, write_table


def test_a_benchmark_without_figures_gets_a_line_that_is_not_met(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    assert {"bench_ingest", "bench_synth"} <= set(BENCHMARKS)  # the folder's, by default
    rows = tmp_path / "rows.jsonl"
    monkeypatch.setenv("DRIVELOG_BENCH_ROWS", str(rows))
    monkeypatch.setattr(sys, "argv", ["benchmarks/bench_fast.py"])
    assert report_figure("speed-up", 2.5, "the slow way", at_least=2.0)
    assert not report_figure("memory", 1.5, "a third as much", at_most=1.25)
    assert [json.loads(line)["met"] for line in rows.read_text().splitlines()] == [True, False]
    out = tmp_path / "table.md"
    write_table(rows, out, ["bench_fast", "bench_stopped"])
    lines = [line for line in out.read_text().splitlines() if line.startswith("| `")]
    assert lines == [
        "| `bench_fast` | speed-up | the slow way | >= 2 | 2.5 | yes |",
        "| `bench_fast` | memory | a third as much | <= 1.25 | 1.5 | **no** |",
        "| `bench_stopped` | no figure recorded: it failed or was stopped | | | | **no** |",
    ]
