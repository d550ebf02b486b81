"""The house's rules that a reader can check (issue 35): each on-disk format's file names are
spelled by its owner module alone, and the other modules reach them through its names."""

from __future__ import annotations

import ast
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


#: pipelines/ modules that are no command's stage: what stages share (settings, executors,
#: figures, recordings, the paper's figures), the chain of stages, and the experiment's parts.
HELPERS = {
    "config",
    "executor",
    "figures",
    "paper",
    "open_closed",
    "recording",
    "chain",
    "dagger",
    "experiment_plan",
    "experiment_report",
}


def _pipelines_imported(source: Path) -> set[str]:
    """The pipelines/ modules a source imports, at its top or inside a function."""
    found = set()
    for node in ast.walk(ast.parse(source.read_text())):
        if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("pipelines."):
            found.add(node.module.split(".")[1])  # type: ignore[union-attr]
    return found


def test_no_stage_imports_another_but_the_chain() -> None:
    """A stage reaches another's output through drivelog's formats; the chain alone runs
    stages one after another (pipelines/chain.py)."""
    modules = {p.stem for p in (ROOT / "pipelines").glob("*.py")} - {"__init__"}
    stages = modules - HELPERS
    assert {"ingest", "train", "drive", "demo", "experiment"} <= stages
    crossings = [
        f"{name} imports {other}"
        for name in sorted(modules - {"chain"})
        for other in sorted(_pipelines_imported(ROOT / "pipelines" / f"{name}.py") & stages)
    ]
    assert crossings == []
    assert _pipelines_imported(ROOT / "pipelines" / "chain.py") & stages >= {"ingest", "train"}


def _function_lengths() -> dict[str, int]:
    lengths = {}
    for layer in ("pipelines", "cli"):
        for source in sorted((ROOT / layer).glob("*.py")):
            for node in ast.walk(ast.parse(source.read_text())):
                if isinstance(node, ast.FunctionDef):
                    name = f"{source.relative_to(ROOT).as_posix()}:{node.name}"
                    lengths[name] = max(lengths.get(name, 0), node.end_lineno - node.lineno + 1)  # type: ignore[operator]
    return lengths


def test_no_function_of_pipelines_or_cli_is_over_60_lines() -> None:
    assert {name: n for name, n in _function_lengths().items() if n > 60} == {}


def test_the_experiment_is_orchestration_alone() -> None:
    lines = (ROOT / "pipelines" / "experiment.py").read_text().count("\n")
    assert lines < 300
