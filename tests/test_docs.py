"""The docs point only at what exists: every link and every file named in docs/ and the
README is in the repository (issue 36: three docs cited a DESIGN.md that is not in it)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = sorted([ROOT / "README.md", *(ROOT / "docs").glob("*.md")])
PROJECT = {"docs", "drivelog", "pipelines", "cli", "tests", "benchmarks", ".ci"}
LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")
NAMED = re.compile(r"(?<![\w./-])((?:[\w-]+/)*[\w-]+\.(?:md|py|toml))\b")


def _exists(doc: Path, target: str) -> bool:
    return any((base / target).exists() for base in (doc.parent, ROOT, ROOT / "docs"))


@pytest.mark.parametrize("doc", DOCS, ids=lambda d: d.name)
def test_every_link_and_named_file_exists(doc: Path) -> None:
    text = doc.read_text()
    links = [t for t in LINK.findall(text) if "://" not in t]
    missing = [t for t in links if not _exists(doc, t)]
    assert not missing, f"{doc.name} links to {missing}"
    named = set(NAMED.findall(text))
    # The project's own files: under its folders, or its top-level notes (DESIGN.md); output
    # names such as results.md and a user's car.toml are not.
    ours = {n for n in named if n.split("/")[0] in PROJECT or re.fullmatch(r"[A-Z]+\.md", n)}
    placeholders = {n for n in ours if re.fullmatch(r"(?:[\w-]+/)+[A-Z_]+\.\w+", n)}  # ROW.toml
    missing = sorted(n for n in ours - placeholders if not _exists(doc, n))
    assert not missing, f"{doc.name} names files the repository does not have: {missing}"
