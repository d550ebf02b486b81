"""The benchmarks' table (benchmarks/table.py): what `make bench` writes into docs/benchmarks.md."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent.parent / "benchmarks"))
from table import BENCHMARKS, measured_commit, report_figure, write_table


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


def test_the_table_calls_its_commit_changed_for_any_file_but_itself(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def git(*args: str) -> None:
        subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@t", *args], check=True)

    monkeypatch.chdir(tmp_path)
    table, code = tmp_path / "benchmarks.md", tmp_path / "code.py"
    table.write_text("old table\n")
    code.write_text("x = 1\n")
    git("init", "-q")
    git("add", ".")
    git("commit", "-qm", "first")
    table.write_text("the last make bench's table\n")
    assert not measured_commit(table).endswith("with uncommitted changes")
    code.write_text("x = 2\n")
    assert measured_commit(table).endswith("with uncommitted changes")
