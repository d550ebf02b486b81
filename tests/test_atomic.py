"""Atomic outputs: a failed write leaves the old output, and no half-written file."""

from __future__ import annotations

from pathlib import Path

import pytest

from drivelog import atomic


def test_a_failed_write_leaves_no_file(tmp_path: Path) -> None:
    target = tmp_path / "out.bin"
    with pytest.raises(RuntimeError), atomic.atomic_path(target) as tmp:
        tmp.write_bytes(b"half")
        raise RuntimeError("crash")
    assert list(tmp_path.iterdir()) == []


def test_a_failed_write_keeps_the_previous_output(tmp_path: Path) -> None:
    target = tmp_path / "out.bin"
    atomic.write_bytes(target, b"old")
    with pytest.raises(RuntimeError), atomic.atomic_path(target) as tmp:
        tmp.write_bytes(b"new")
        raise RuntimeError("crash")
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["out.bin"]


def test_a_folder_replaces_a_folder(tmp_path: Path) -> None:
    target = tmp_path / "bag"
    target.mkdir()
    (target / "old.db3").write_text("old")
    with atomic.atomic_path(target) as tmp:
        tmp.mkdir()
        (tmp / "new.db3").write_text("new")
    assert [p.name for p in target.iterdir()] == ["new.db3"]
    assert [p.name for p in tmp_path.iterdir()] == ["bag"]


def test_same_name_writes_under_the_targets_own_name_and_leaves_nothing_else(
    tmp_path: Path,
) -> None:
    target = tmp_path / "bag"
    with atomic.atomic_path(target, same_name=True) as tmp:
        assert tmp.name == "bag" and tmp.parent.name.startswith(".bag.partial-")
        tmp.mkdir()
        (tmp / "bag.db3").write_text("rows")
    assert [p.name for p in tmp_path.iterdir()] == ["bag"]
    assert (target / "bag.db3").read_text() == "rows"
