"""The house's rules that a reader can check (issue 35): each on-disk format's file names are
spelled by its owner module alone, and the other modules reach them through its names."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).parent.parent
#: A format's file names, and the one module that may spell them.
OWNERS = {
    "drivelog/runs.py": ("run.json", "metrics.jsonl", "model.safetensors"),
    "drivelog/shards.py": ("manifest.json",),
    "drivelog/dataset.py": (
        "dataset.json",
        "frames.parquet",
        "balance.json",
        "balance.parquet",
        "routes.json",
        "routes.parquet",
        "record.json",
    ),
    "drivelog/features.py": ("features.json",),
    "drivelog/drive/results.py": ("drive.json", "results.json", "drive.profile.toml"),
}


def _sources() -> list[Path]:
    return sorted(
        p for layer in ("drivelog", "pipelines", "cli") for p in (ROOT / layer).rglob("*.py")
    )


def test_no_format_file_name_is_spelled_outside_its_owner() -> None:
    spelled = []
    for source in _sources():
        text = source.read_text()
        here = source.relative_to(ROOT).as_posix()
        for owner, names in OWNERS.items():
            if here == owner:
                continue
            spelled += [
                f"{here}: {name}"
                for name in names
                if re.search(rf"[\"']{re.escape(name)}[\"']", text)
            ]
    assert spelled == []


def test_the_owners_spell_their_names_once_so_the_rule_above_can_fail() -> None:
    for owner, names in OWNERS.items():
        text = (ROOT / owner).read_text()
        assert all(text.count(f'"{name}"') == 1 for name in names), owner


def test_the_weights_prefixes_are_parsed_by_their_owner_alone() -> None:
    prefix = re.compile(r"[\"'](?:encoder|flow)\.(?:[\"']|\{)")
    owner = ROOT / "drivelog" / "weights.py"
    assert prefix.search(owner.read_text())
    assert [s.name for s in _sources() if s != owner and prefix.search(s.read_text())] == []
