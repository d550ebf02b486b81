"""Atomic outputs: a failed write leaves the old output, and no half-written file."""

from __future__ import annotations

import os
import subprocess
import sys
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


def _dead_pid() -> int:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def test_a_killed_runs_leftovers_are_cleared_by_the_next_run(tmp_path: Path) -> None:
    """A killed export left an empty OUT and .OUT.partial-PID; the rerun said 'already exists;
    pass --force' and the partial stayed forever (issue 34)."""
    out = tmp_path / "shards"
    out.mkdir()
    dead, live = _dead_pid(), os.getpid()
    (tmp_path / f".shards.partial-{dead}").mkdir()
    (tmp_path / f".shards.partial-{dead}" / "part-0.parquet").write_bytes(b"half")
    (tmp_path / f".shards.partial-{live}").mkdir()  # a writer still running: its own
    (tmp_path / ".shards.partial-x").mkdir()  # not a temporary's name: the user's
    (tmp_path / ".other.partial-1").write_text("another output's")
    atomic.refuse_existing(out, "export", force=False)  # no --force needed
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        ".other.partial-1",
        f".shards.partial-{live}",
        ".shards.partial-x",
        "shards",
    ]


def test_a_folder_moved_aside_by_a_killed_run_is_put_back(tmp_path: Path) -> None:
    """Killed between moving the old output aside and renaming the new one in: the old one is
    the last whole output, restored rather than deleted; once the new one is in, it goes."""
    out = tmp_path / "run"
    old = tmp_path / f".run.old-{_dead_pid()}"
    old.mkdir()
    (old / "run.json").write_text("{}")
    atomic.clear_killed(out)
    assert (out / "run.json").read_text() == "{}" and not old.exists()
    old.mkdir()
    (old / "run.json").write_text('{"older": true}')
    atomic.clear_killed(out)
    assert (out / "run.json").read_text() == "{}" and not old.exists()
