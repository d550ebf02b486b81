"""pipelines/paper.py holds the paper's Table 1 as printed: each row read back from its source."""

from __future__ import annotations

import re

import pytest

from pipelines.paper import TABLE1
from tests.conftest import REPO

PAPER = REPO.parent / "shared" / "paper" / "urban-driving-conditional-imitation-learning.tex"


def _numbers(cell: str) -> list[float | None]:
    """The numbers of one cell of the paper's table ('-' is None; '74\\% (N=31)' is 0.74, 31)."""
    cell = cell.strip().rstrip("\\").strip()
    if cell == "-":
        return [None]
    values = [float(v) for v in re.findall(r"\d+(?:\.\d+)?", cell)]
    if "%" in cell:
        values[0] /= 100
    return values


def test_the_rows_are_the_papers_own() -> None:
    if not PAPER.is_file():
        pytest.skip(f"the paper's source is not at {PAPER}")
    rows = {}
    for line in PAPER.read_text().splitlines():
        cells = line.strip().split("&")
        if len(cells) == 12 and cells[0].strip() in TABLE1:
            rows[cells[0].strip()] = [_numbers(c) for c in cells[1:]]
    assert set(rows) == set(TABLE1)
    for name, cells in rows.items():
        ours = TABLE1[name]
        a, b, manoeuvres, follow, m_int, m_follow, left, right, stop, mae, bal = cells
        assert list(ours.attempts) == [*a, *b]
        assert list(ours.distance_m) == [*manoeuvres, *follow]
        assert list(ours.m_per_intervention) == [*m_int, *m_follow]
        success = [list(s) if s is not None else [None] for s in ours.success]
        assert success == [left, right, stop]
        assert list(ours.open_loop) == [*mae, *bal]
